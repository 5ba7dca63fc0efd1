"""Split-and-merge moves (artiseg.core.moves): a part the motion cannot tell from its neighbour is spent on a part
that holds two links."""

import dataclasses

import pytest
import torch

import artiseg
from artiseg.core.engine import EMEngine
from artiseg.core.fit import _initial_guess, _inputs, _problems
from artiseg.core.moves import best_split, cheapest_merge, merged, respend
from artiseg.core.starts import Starts
from artiseg.core.state import EMState


@pytest.fixture(scope="module")
def arm():
    """The paper's arm, 31 frames of 40^3 (its motion decides most voxels), as EM's engine and the true labels of
    its object voxels (1 upper arm, 2 forearm, 3 hand) and poses in the fit's frame. At 32^3 the hand's 61 voxels
    kept their part after the move on one thread and fell to the forearm's on two: an outcome float32 rounding
    decides, no test of the moves; its 127 voxels at 40^3 keep their part on 1 and 2 threads and either kernel set."""
    arm = artiseg.make_arm(frames=31, grid=40)
    volumes, spacing64, origin64 = _inputs(arm.volumes, arm.spacing, None)
    config = artiseg.FitConfig()
    problem, final, flat = _problems(volumes, volumes[0] != 0, spacing64, config)
    engine = EMEngine(problem, flat, tuple(volumes.shape[1:]), 3, config, float(spacing64.min()), None, final)
    truth = _initial_guess(arm.labels, arm.poses, flat, origin64)
    return engine, truth


def _state(labels, rotation, translation):
    parts = rotation.shape[1]
    lam = torch.nn.functional.one_hot(labels, parts + 1).T.to(rotation.dtype)
    frames = rotation.shape[0]
    return EMState(rotation, translation, torch.ones(frames, parts), torch.zeros(parts + 1), torch.zeros(()), lam)


def _wrong(engine, truth):
    """The upper arm cut in two (parts 1 and 3, its motion), the forearm and the hand under one part (2, the
    forearm's motion): the local optimum moves are for."""
    pts = engine.problem.points
    upper = truth.labels == 1
    along = pts[:, 0]  # the arm lies along the first axis
    far = upper & (along > along[upper].median())
    labels = torch.where(truth.labels == 3, 2, truth.labels)
    labels[far] = 3
    pick = torch.tensor([0, 1, 0])
    return _state(labels, truth.rotation[:, pick], truth.translation[:, pick]), far


def test_the_cut_pair_merges_and_the_part_with_two_links_splits(arm):
    engine, truth = arm
    wrong, far = _wrong(engine, truth)
    kept, dropped, cost = cheapest_merge(engine, wrong)
    assert {kept, dropped} == {0, 2}, (kept, dropped)  # the two pieces of the upper arm
    assert cost < engine.config.parts.merge_cost
    fewer = merged(wrong, kept, dropped)
    assert fewer.rotation.shape[1] == 2 and bool((fewer.posterior.argmax(0)[truth.labels == 1] == kept + 1).all())
    piece, part, gain = best_split(engine, fewer)
    assert part == 1 and gain > max(cost, engine.config.parts.merge_cost), (part, gain)  # forearm and hand's part
    hand = float((truth.labels[piece] == 3).double().mean())
    assert hand >= 0.8, hand  # the piece split off is the hand (the smaller of the two links)


def test_a_move_recovers_the_arm_from_a_cut_link_and_two_links_under_one_part(arm):
    engine, truth = arm
    wrong, _ = _wrong(engine, truth)
    state, moves = respend(engine, Starts(engine), engine.converge(wrong), 4)
    assert moves and moves[0].accepted and moves[0].after > moves[0].before, moves
    # Each link's voxels mostly in a part of their own: 0.964 of the voxels (the hand 101 of 127, the rest to the
    # forearm); EM from the truth keeps 0.973 (the hand 111 of 127), the cut start 0.768 (no part for the hand).
    own = state.posterior.argmax(0)
    majority = [int(torch.bincount(own[truth.labels == link], minlength=4).argmax()) for link in (1, 2, 3)]
    assert len(set(majority)) == 3, majority
    right = sum(int((own[truth.labels == link] == p).sum()) for link, p in zip((1, 2, 3), majority, strict=True))
    assert right / int((truth.labels > 0).sum()) >= 0.9


def test_no_move_where_the_parts_are_the_links(arm):
    engine, truth = arm
    right = engine.converge(_state(truth.labels, truth.rotation, truth.translation))
    state, moves = respend(engine, Starts(engine), right, 4)
    assert state is right and all(not m.accepted for m in moves), moves


def test_a_move_that_raises_no_share_is_undone_after_the_stage_iterations(arm):
    """``_judged_run``: the wrong state run from a converged right one decides far less; it stops after
    ``em.stage_iterations`` iterations, and with 0 runs to convergence (or ``em.iterations``)."""
    from artiseg.core.moves import _judged_run

    engine, truth = arm
    right = engine.converge(_state(truth.labels, truth.rotation, truth.translation))
    score = engine.decided_share(right)
    wrong, _ = _wrong(engine, truth)
    ran, share = _judged_run(engine, wrong, score)
    assert share < score - 0.02 and len(ran.history) == engine.config.em.stage_iterations == 4
    assert share == engine.decided_share(ran)
    full = dataclasses.replace(engine.config, em=dataclasses.replace(engine.config.em, stage_iterations=0))
    whole = EMEngine(engine.problem, engine.flat, engine.shape, 3, full, engine.voxel, None, engine.final_problem)
    ran, share = _judged_run(whole, wrong, 2.0)  # a score no fit reaches: judged only at the end
    assert len(ran.history) > 4 and (ran.converged or len(ran.history) == full.em.iterations)


def test_a_move_judged_early_and_kept_is_one_uninterrupted_run(arm):
    from artiseg.core.moves import _judged_run

    engine, truth = arm
    wrong, _ = _wrong(engine, truth)
    ran, share = _judged_run(engine, wrong, -1.0)  # every share beats it: the run goes on past the early verdict
    whole = engine.converge(wrong)
    assert len(ran.history) == len(whole.history) > 0
    assert torch.equal(ran.posterior, whole.posterior) and torch.equal(ran.rotation, whole.rotation)
    assert share == engine.decided_share(whole)
