r"""Split-and-merge moves on a converged EM state: a part the motion cannot tell from its neighbour is spent on a
part that holds two links.

EM converges to the local optimum its start leads to. On trees of many links the typical one cuts one rigid link
into two parts that move alike while another part keeps two or three links under one compromise motion: the 8-link
chain's fit (``scripts/bench_starts.py``, chain8) gave links 6, 7 and 8 one part and cut links 3 and 4 in two each.
EM does not leave it: carrying the spare part across the object passes through states of lower likelihood. A
*move* (the split-and-merge EM of Ueda et al., 2000) jumps:

1. **merge** the touching pair of parts that one rigid motion explains best: the cheapest merge test of
   :mod:`artiseg.core.confidence` on (at most 32 of) EM's frames, if it is under ``parts.merge_cost`` -- a pair
   the fit itself cannot tell apart; the larger part keeps its motion and takes the smaller one's voxels
   (:func:`cheapest_merge`, :func:`merged`);
2. **split** the part that two rigid motions explain best against its one (:func:`best_split`): every part's voxels
   cut into compact pieces, each piece's motion fitted from its part's, the pieces of each part merged by motion
   down to two (the cluster start's rule); the gain is what one motion for the two costs, per voxel of the smaller
   and per frame, the merge cost's unit. The move goes on only if the gain exceeds both the merge's cost and
   ``parts.merge_cost`` (the two would be told apart): a rigid part gains nothing by a split, so a fit whose parts
   are whole links makes no move. The smaller piece seeds the freed part, tracked from its part's motion
   (:meth:`~artiseg.core.starts.Starts.add_part`);
3. run EM to convergence from there, and **keep the move only if the fit then decides a larger share of the
   object's voxels** (:meth:`~artiseg.core.engine.EMEngine.decided_share`, the judge between the starts). A move
   whose share after ``em.stage_iterations`` (4) iterations is more than 0.02 below the fit's before it is undone
   there, without the rest of its EM. A move undone, which ends every search that proposes one, ran all 12 of
   ``em.iterations`` in 15 of 29 cases on the 38 scenes; 11 of the 29 are cut short so, and no move that EM to the
   end would keep (10.3 of the 77 s the moves' EM took there). Cutting every move whose share has not risen after
   4 iterations cut 27 and saved 41 s, but undid two moves kept at the end: their shares rose by 0.002 and 0.003
   over the last 8 iterations, and one of them took the carved a1 from 0.662 to 0.726 of its decided voxels.

The first move not kept (or not proposed) ends the search; ``parts.moves`` (4) moves at most, 0 turns them off.
They run after the choice of start, on the winner, for every automatic start (not from ``init_labels``), with three
parts or more: with two, a move merges them into one and splits it again, a new start rather than a re-spent part
(on the 2-link chains of 4 frames of ``tests/test_properties.py`` it mended one fit of six, 0.838 -> 0.937, and
marred another, 0.928 -> 0.899).

Measured on the 38 scenes of ``scripts/bench_starts.py`` (one thread a process; robots with motion seeds 0-2,
trees of 3 to 31 links, arms and chains, exact and carved), the accuracy on the voxels the true motions decide, mean
over the scenes: 0.896 without moves, 0.905 with them (each one rounding draw: with the other CPU kernel set,
``ATEN_CPU_CAPABILITY=default``, the same code with moves gave 0.891; README, **How much rounding alone moves these
figures**). Moves were kept on 10 scenes: chain8 0.781 -> 0.937, panda
0.855 -> 0.927, a1 0.808 -> 0.838, the carved 20-link creature 0.779 -> 0.816, the carved mini cheetah 0.688 ->
0.716, the carved a1 0.656 -> 0.677, the quadruped of 7 0.972 -> 0.982, panda (motion seed 1) 0.928 -> 0.936; they
cost panda (seed 2) 0.965 -> 0.952 and the hand of 16 0.903 -> 0.901. Two earlier designs, measured and left: the
freed part seeded as the staged start seeds (the worst-fitting part cut at its far end), judged by the decided
share (0.900: on the 4-link chain three moves each raised the share and lowered the accuracy, 0.989 -> 0.927); the
same judged by the identified parts (about as good: it misses where a move's split is wrong). The cost: each move
is a pose fit of the pieces, a tracked part and an EM run; a fit whose parts are all told apart pays one merge test
of its touching pairs (the arm at 64^3 x 201: under a second).

Shape:
    T frames, F EM frames, R parts, P frame-0 object voxels.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import torch
from torch import Tensor

from .confidence import _MERGE_FRAMES, _frame_sample, accumulate_squares, merge_tests, neighbour_parts
from .engine import _EM_SAMPLES, EMEngine
from .grid import scatter_to_grid
from .mstep import optimize_poses, pack_points
from .starts import Starts, kmeans, merge_clusters
from .state import EMState

__all__ = ["Move", "cheapest_merge", "merged", "respend"]

log = logging.getLogger("artiseg")


@dataclasses.dataclass(frozen=True)
class Move:
    """One split-and-merge move tried.

    Attributes:
        kept: the part (1..R) that took the merged voxels; dropped: the part merged into it (1..R, before the move).
        cost: the pair's merge cost, voxel^2 per voxel and frame.
        split: the part split (1..R - 1, numbered after the merge); gain: the split's gain, voxel^2 per voxel and
            frame.
        before, after: the decided share before the move and after its EM.
        accepted: whether the move was kept.
    """

    kept: int
    dropped: int
    cost: float
    split: int
    gain: float
    before: float
    after: float
    accepted: bool


def cheapest_merge(engine: EMEngine, state: EMState) -> tuple[int, int, float] | None:
    """The touching pair of parts that one rigid motion explains best, on (at most 32 of) EM's frames, if its merge
    cost is under ``parts.merge_cost``: ``(kept, dropped, cost)`` with 0-based parts, the larger one kept; None if
    every pair is told apart."""
    own = state.posterior.argmax(0)
    parts = state.posterior.shape[0] - 1
    pairs = torch.nonzero(torch.triu(neighbour_parts(scatter_to_grid(own, engine.flat, engine.shape), parts), 1))
    if pairs.shape[0] == 0:
        return None
    sample = _frame_sample(len(engine.em_frames), _MERGE_FRAMES, own.device)  # a cost per frame: a sample
    fr = engine.em_frames[sample]
    costs, _ = merge_tests(
        engine.em_problem.frames(sample), state.rotation[fr], state.translation[fr], own, state.posterior[1:], pairs,
        engine.voxel,
        iterations=engine.config.pose.final_iterations, damping=engine.config.pose.damping, tol=engine.config.pose.tol,
    )  # fmt: skip
    k = int(costs.argmin())
    cost = float(costs[k])
    if not cost < engine.config.parts.merge_cost:
        return None
    i, j = pairs[k].tolist()
    sizes = torch.bincount(own, minlength=parts + 1)[1:]
    return (i, j, cost) if int(sizes[i]) >= int(sizes[j]) else (j, i, cost)


def merged(state: EMState, kept: int, dropped: int) -> EMState:
    """``state`` with part ``dropped`` (0-based) folded into part ``kept``: its posterior added to ``kept``'s, its
    poses, noise levels and prior weight removed (R - 1 parts)."""
    post = state.posterior.clone()
    post[kept + 1] += post[dropped + 1]
    stay = [k for k in range(state.rotation.shape[1]) if k != dropped]
    idx = torch.tensor(stay, device=state.rotation.device)
    return dataclasses.replace(
        state, rotation=state.rotation[:, idx], translation=state.translation[:, idx], sigma=state.sigma[:, idx],
        alpha=torch.cat([state.alpha[:1], state.alpha[1:][idx]]),
        posterior=torch.cat([post[:1], post[1:][idx]]), inlier=None, converged=False,
    )  # fmt: skip


_SUB_VOXELS = 16  # a part is cut into a piece per this many voxels for the split test, 2 to _SUB_MOST pieces
_SUB_MOST = 6


def best_split(engine: EMEngine, state: EMState) -> tuple[Tensor, int, float] | None:
    """The part whose voxels two rigid motions explain best against its one: ``(piece, part, gain)`` with the
    voxels ``(P,)`` bool of the smaller of its two pieces, the part (0-based) and the gain in voxel^2 per voxel of
    the smaller piece and per EM frame (the merge cost of the two pieces, the unit of ``parts.merge_cost``); None if
    no part holds two pieces of 8 voxels or more.

    Each part's voxels are cut into compact k-means pieces (one per 16 voxels, 2 to 6); every piece's motion is
    fitted on EM's frames from its part's (one Gauss-Newton batch for all pieces); the pieces of each part are merged
    by motion down to two (:func:`~artiseg.core.starts.merge_clusters`, the cluster start's rule), and the gain is
    what one motion for both of them costs over their own."""
    own = state.posterior.argmax(0)
    parts = state.rotation.shape[1]
    pts = engine.problem.points
    piece = torch.full_like(own, -1)
    owner: list[int] = []
    for k in range(parts):
        mine = torch.nonzero(own == k + 1).squeeze(1)
        count = min(_SUB_MOST, len(mine) // _SUB_VOXELS)
        if count < 2:
            continue
        piece[mine] = kmeans(pts[mine], count) + len(owner)
        owner += [k] * count
    if not owner:
        return None
    pieces = len(owner)
    onehot = torch.nn.functional.one_hot(piece.clamp(min=0), pieces).T.to(pts.dtype) * (piece >= 0).to(pts.dtype)
    of = torch.tensor(owner, device=pts.device)
    fr = engine.em_frames
    cfg = engine.config.pose
    rot, trans, _ = optimize_poses(
        engine.em_problem, state.rotation[fr][:, of], state.translation[fr][:, of], onehot,
        iterations=cfg.final_iterations, min_weight=cfg.min_weight, damping=cfg.damping, tol=cfg.tol * engine.voxel,
    )  # fmt: skip
    # each piece's motion on every voxel of its part: (pieces, P') sums of squares over the EM frames
    index, w = pack_points((own[None] == (of + 1)[:, None]).to(pts.dtype), 0.5)
    sq = torch.zeros(index.shape, dtype=torch.float64, device=pts.device)
    for span in engine.em_problem.chunks(index.numel(), _EM_SAMPLES):
        res = engine.em_problem.frames(span).residuals(rot[span], trans[span], index)
        sq += accumulate_squares(res, engine.voxel)
    sq = sq * w.double()
    member = piece[index]  # (pieces, P') the piece of each voxel of the part
    cost = torch.zeros(pieces, pieces + 1, dtype=torch.float64, device=pts.device)
    cost.scatter_add_(1, member + 1, sq)  # column c + 1: piece c's voxels
    cost = cost[:, 1:]  # (motion, piece): the piece's voxels under the motion
    touch = engine.counts.touching(piece, pieces)  # voxels of no piece (-1) touch nothing
    sizes = onehot.sum(1).double()
    best: tuple[np.ndarray, int, float] | None = None
    frames = len(fr)
    # the pieces' merges run on the host (merge_clusters): every table read back once, not once a part
    cost_np, touch_np, sizes_np = cost.cpu().numpy(), touch.cpu().numpy(), sizes.cpu().numpy()
    for k in sorted(set(owner)):
        ids = np.flatnonzero(np.asarray(owner) == k)
        block = cost_np[np.ix_(ids, ids)]
        label, pick = merge_clusters(block, touch_np[np.ix_(ids, ids)], 2, sizes_np[ids])
        size_a, size_b = float(sizes_np[ids][label == 0].sum()), float(sizes_np[ids][label == 1].sum())
        if min(size_a, size_b) < 8:
            continue
        # the two groups under their own motions, and both under the better of the two
        pa, pb = int(pick[0]), int(pick[1])
        apart = float(block[pa][label == 0].sum() + block[pb][label == 1].sum())
        joint = min(float(block[pa].sum()), float(block[pb].sum()))
        gain = (joint - apart) / (frames * min(size_a, size_b))
        if best is None or gain > best[2]:
            best = (ids[label == (0 if size_a <= size_b else 1)], k, gain)
    if best is None:
        return None
    small = torch.as_tensor(best[0], device=piece.device)
    return (piece[:, None] == small[None]).any(1), best[1], best[2]


def _misfit(starts: Starts, state: EMState, own: Tensor, part: int) -> Tensor:
    """``(P,)`` how badly part ``part``'s (0-based) motion explains each voxel (:meth:`Starts.zscore`), as
    :meth:`Starts.add_part` compares a new part against; ``inf`` for a part without voxels (it explains none)."""
    mine = own == part + 1
    if not bool(mine.any()):
        return torch.full_like(state.posterior[0], float("inf"))
    return starts.zscore(state.rotation[:, part], state.translation[:, part], mine.to(state.posterior.dtype))


_EARLY_MARGIN = 0.02  # a move's decided share this far below the fit's after em.stage_iterations: undone there


def _judged_run(engine: EMEngine, state: EMState, score: float) -> tuple[EMState, float]:
    """EM from a moved ``state`` and its decided share; a run whose share is more than :data:`_EARLY_MARGIN` below
    ``score`` (the fit's before the move) after ``em.stage_iterations`` iterations is given up there (module
    docstring)."""
    early, total = engine.config.em.stage_iterations, engine.config.em.iterations
    if 0 < early < total:
        state = engine.converge(state, early)
        share = engine.decided_share(state)
        if share < score - _EARLY_MARGIN or state.converged:
            return state, share
        # the rest of the iteration budget, from where the early run stopped: the same fit as one uninterrupted run
        state = engine.converge(state, total - early)
    else:
        state = engine.converge(state)
    return state, engine.decided_share(state)


def respend(engine: EMEngine, starts: Starts, state: EMState, moves: int) -> tuple[EMState, list[Move]]:
    """Split-and-merge moves from the converged ``state`` (module docstring), at most ``moves``; returns the state
    kept and every move tried."""
    tried: list[Move] = []
    if moves <= 0 or state.posterior.shape[0] <= 3:  # see the module docstring: three parts at least
        return state, tried
    score = None  # the decided share, taken once a move is proposed: a fit whose parts are all told apart pays nothing
    for _ in range(moves):
        with torch.no_grad():
            pair = cheapest_merge(engine, state)
            if pair is None:
                break
            kept, dropped, cost = pair
            fewer = merged(state, kept, dropped)
            split = best_split(engine, fewer)
            if split is None or split[2] <= max(cost, engine.config.parts.merge_cost):
                log.info("move: part %d would merge into %d (merge cost %.3f), but no part splits by more (%s)",
                         dropped + 1, kept + 1, cost, "none" if split is None else f"{split[2]:.3f}")  # fmt: skip
                break
            seed, parent, gain = split
            own = fewer.posterior.argmax(0)
            zscores = [_misfit(starts, fewer, own, k) for k in range(fewer.rotation.shape[1])]
            grown = starts.add_part(fewer, zscores, seed, parent)
            score = engine.decided_share(state) if score is None else score
        candidate, after = _judged_run(engine, dataclasses.replace(grown, inlier=None), score)
        accept = after > score
        tried.append(Move(kept + 1, dropped + 1, cost, parent + 1, gain, score, after, accept))
        log.info("move: part %d merged into %d (merge cost %.3f), part %d of the rest split (gain %.3f): %.3f -> %.3f of the "
                 "voxels decided, %s", dropped + 1, kept + 1, cost, parent + 1, gain, score, after,
                 "kept" if accept else "undone")  # fmt: skip
        if not accept:
            break
        state, score = dataclasses.replace(candidate, inlier=None), after
    return state, tried
