import math

import pytest
import torch

from artiseg.errors import InputError, InputTypeError
from artiseg.metrics import evaluate, segmentation_scores


def test_permuted_labels_score_perfectly():
    true = torch.zeros(4, 4, 4, dtype=torch.long)
    true[0:2] = 1
    true[2:3] = 2
    true[3, :2] = 3
    pred = torch.tensor([0, 3, 1, 2])[true]  # parts renumbered
    acc, miou, ri, obj, matching = segmentation_scores(pred, true, 3)
    assert acc == 1.0 and miou == 1.0 and ri == 1.0 and obj == 1.0
    assert matching == [3, 1, 2]


def test_known_errors_and_rand_index():
    true = torch.tensor([1, 1, 2, 2]).reshape(1, 1, 4)
    pred = torch.tensor([1, 1, 1, 2]).reshape(1, 1, 4)
    acc, miou, ri, obj, _ = segmentation_scores(pred, true, 2)
    assert acc == 0.75 and obj == 0.75
    assert miou == pytest.approx((2 / 3 + 1 / 2) / 2)
    assert ri == pytest.approx(3 / 6)  # pairs: 6; agreements: (0,1) same/same, (0,3),(1,3) diff/diff


def test_object_accuracy_leaves_out_parts_put_outside_the_object():
    true = torch.tensor([0, 0, 1, 1, 2, 2]).reshape(1, 1, 6)
    pred = torch.tensor([1, 0, 1, 1, 2, 0]).reshape(1, 1, 6)  # a phantom voxel kept as part 1, an object voxel lost
    acc, _, _, obj, _ = segmentation_scores(pred, true, 2)
    assert acc == pytest.approx(3 / 5)  # over the 5 voxels either labelling puts in the object
    assert obj == pytest.approx(3 / 4)  # over the 4 true object voxels
    assert evaluate(pred, true).object_accuracy == pytest.approx(3 / 4)


def test_mean_iou_is_over_the_true_parts():
    true = torch.tensor([1, 1, 1, 1, 2, 2, 3, 3]).reshape(1, 1, 8)
    pred = torch.tensor([1, 1, 4, 4, 2, 2, 3, 3]).reshape(1, 1, 8)  # part 1 split in two
    _, miou, _, _, _ = segmentation_scores(pred, true, 4)
    assert miou == pytest.approx((0.5 + 1 + 1) / 3)


def test_unused_true_ids_and_extra_parts_are_not_true_parts():
    # true parts 1, 3, 5 (ids 2 and 4 unused): their IoU is not counted as a perfect 1, nor matched
    true = torch.tensor([1, 1, 1, 1, 3, 3, 5, 5]).reshape(1, 1, 8)
    pred = torch.tensor([1, 1, 2, 2, 3, 3, 4, 4]).reshape(1, 1, 8)
    scores = evaluate(pred, true)
    assert scores.mean_iou == pytest.approx((0.5 + 1 + 1) / 3)
    assert scores.matching[0] in (1, 2) and scores.matching[2] == 3 and scores.matching[4] == 4
    assert len(scores.matching) == 5  # one entry per true id up to the largest
    four = evaluate(torch.tensor([1, 1, 4, 4, 2, 2, 3, 3]).reshape(1, 1, 8), torch.tensor([1, 1, 1, 1, 2, 2, 3, 3])
                    .reshape(1, 1, 8))  # fmt: skip
    assert len(four.matching) == 3  # 4 predicted parts, 3 true: no entry for a true part 4


def test_poses_that_are_not_rigid_motions_are_refused():
    labels = torch.zeros(3, 3, 3, dtype=torch.long)
    labels[1, 1, 1] = 1
    good = torch.eye(4, dtype=torch.float64).expand(3, 1, 4, 4).clone()
    for damage, match in ((lambda p: p[2, 0, 0].mul_(2.0), r"true_poses\[2, 0\] is not a rigid motion"),
                          (lambda p: p[1, 0, 0].fill_(float("nan")), "true_poses holds NaN")):  # fmt: skip
        bad = good.clone()
        damage(bad)
        with pytest.raises(InputError, match=match):
            evaluate(labels, labels, poses=good, true_poses=bad, spacing=torch.ones(3), origin=torch.zeros(3))
    with pytest.raises(InputError, match=r"poses must be \(T, R, 4, 4\)"):
        evaluate(labels, labels, poses=good[0], true_poses=good, spacing=torch.ones(3), origin=torch.zeros(3))
    rounded = good.clone()
    rounded[1:, :, :3, :3] *= 1 + 4e-4  # another writer's float32: result files load it, and so it is scored
    s = evaluate(labels, labels, poses=rounded, true_poses=good, spacing=torch.ones(3), origin=torch.zeros(3))
    assert 0 < s.epe < 1e-3


def test_epe_of_a_known_translation():
    labels = torch.zeros(3, 3, 3, dtype=torch.long)
    labels[1, 1, 1] = 1
    true_poses = torch.eye(4, dtype=torch.float64).expand(3, 1, 4, 4).clone()
    pred = true_poses.clone()
    pred[1:, 0, 0, 3] = 2.0  # 2 world units along axis 0 = 1 voxel at spacing 2
    zero = torch.zeros(3)
    s = evaluate(labels, labels, poses=pred, true_poses=true_poses, spacing=torch.tensor([2.0, 1.0, 1.0]), origin=zero)
    assert s.epe == pytest.approx(1.0) and s.epe_max == pytest.approx(1.0)
    s0 = evaluate(labels, labels, poses=true_poses, true_poses=true_poses, spacing=torch.ones(3), origin=zero)
    assert s0.epe == 0.0
    # numpy labels score the same; an EPE without the grid it is measured in is refused, not guessed
    assert evaluate(labels.numpy(), labels.numpy().astype("uint16")).accuracy == 1.0
    with pytest.raises(InputError, match="spacing= and origin="):
        evaluate(labels, labels, poses=pred, true_poses=true_poses)
    with pytest.raises(InputError, match="both poses and true_poses"):
        evaluate(labels, labels, poses=pred, spacing=torch.ones(3), origin=zero)
    with pytest.raises(InputTypeError, match="integer part labels"):
        evaluate(labels.float(), labels)


def _ball_and_block(frames=4, spin=0.4):
    """A ball (part 2) spinning about its own centre beside a block (part 1) that stays put, 20^3, unit voxels; the
    spin's axis misses the block."""
    idx = torch.stack(torch.meshgrid(*[torch.arange(20.0)] * 3, indexing="ij"), -1)
    ball = (idx - torch.tensor([13.0, 10.0, 10.0])).norm(dim=-1) <= 4.5
    block = (idx[..., 0] >= 2) & (idx[..., 0] <= 6) & (idx[..., 1] >= 6) & (idx[..., 1] <= 14)
    block &= (idx[..., 2] >= 6) & (idx[..., 2] <= 14)
    labels = torch.zeros(20, 20, 20, dtype=torch.long)
    labels[block], labels[ball] = 1, 2
    volumes = (ball | block).expand(frames, -1, -1, -1).clone()  # the spinning ball looks the same in every frame
    poses = torch.eye(4, dtype=torch.float64).repeat(frames, 2, 1, 1)
    centre = torch.tensor([13.0, 10.0, 10.0], dtype=torch.float64)
    for t in range(frames):
        a = spin * t
        rot = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]],
                           dtype=torch.float64)  # fmt: skip
        poses[t, 1, :3, :3] = rot
        poses[t, 1, :3, 3] = centre - rot @ centre
    return volumes, labels, poses


def test_evidence_margin_finds_what_a_symmetric_part_hides():
    from artiseg.metrics import DECIDABLE_MARGIN, evidence_margin

    volumes, labels, poses = _ball_and_block()
    margin = evidence_margin(volumes, labels, poses)
    assert margin.shape == labels.shape and margin.dtype == torch.float64
    assert bool(torch.isnan(margin[labels == 0]).all())
    # The block would move under the ball's spin: decided. The ball looks the same under the block's (no) motion.
    assert bool((margin[labels == 1] >= DECIDABLE_MARGIN).float().mean() > 0.9)
    assert float(margin[labels == 2].abs().max()) < DECIDABLE_MARGIN
    # scoring over the decided voxels: a labelling that gives the whole ball to the block (renumbered) is right
    # on all of them
    pred = torch.where(labels > 0, 2, 0)
    scores = evaluate(pred, labels, margin=margin)
    assert scores.decidable_accuracy == 1.0 and scores.accuracy < 0.8
    assert 0 < scores.decidable_fraction < float((labels == 1).sum() / (labels > 0).sum()) + 1e-9
    assert math.isnan(evaluate(pred, labels).decidable_accuracy)  # no margin, no such score


def test_evidence_margin_grows_with_the_relative_motion():
    from artiseg.metrics import evidence_margin

    medians = []
    for spin in (0.05, 0.2, 0.4):
        volumes, labels, poses = _ball_and_block(spin=spin)
        block = labels == 1
        medians.append(float(evidence_margin(volumes, labels, poses)[block].median()))
    assert medians[0] < medians[1] < medians[2]


def test_evidence_margin_refuses_mismatched_input():
    from artiseg.metrics import evidence_margin

    volumes, labels, poses = _ball_and_block()
    with pytest.raises(InputError, match="do not match the volumes"):
        evidence_margin(volumes, labels[:10], poses)
    with pytest.raises(InputError, match="true_poses must be"):
        evidence_margin(volumes, labels, poses[:2])
    with pytest.raises(InputError, match=r"true_labels must lie in 0..1 \(the parts of true_poses\)"):
        evidence_margin(volumes, labels, poses[:, :1])
    bad = poses.clone()
    bad[2, 1, 0, 3] = float("nan")
    with pytest.raises(InputError, match="true_poses holds NaN"):
        evidence_margin(volumes, labels, bad)
    with pytest.raises(InputError, match=r"true_poses\[0\] must be the identity"):
        evidence_margin(volumes, labels, poses @ poses[1:2].inverse())
    with pytest.raises(InputError, match="smooth must be"):
        evidence_margin(volumes, labels, poses, smooth=-1.0)
    with pytest.raises(InputError, match="margin of shape"):
        evaluate(labels, labels, margin=torch.zeros(3, 3, 3))
    with pytest.raises(InputError, match="same scene and true labels"):
        evaluate(labels, labels, margin=torch.zeros(labels.shape, dtype=torch.float64))


def test_evidence_margin_in_world_units_on_a_skewed_grid():
    # Part 2 really slides one voxel along the second axis each frame; the grid has unequal spacing and an
    # origin off zero. Its true motion fits it (margin > 0); the inverse motion, a convention mix-up, does not.
    from artiseg.metrics import evidence_margin

    spacing, origin = torch.tensor([2.0, 1.0, 1.5]), torch.tensor([5.0, -3.0, 1.0])
    frames = 4
    labels = torch.zeros(12, 20, 12, dtype=torch.long)
    labels[3:9, 2:7, 3:9] = 1
    labels[3:9, 8:12, 3:9] = 2
    volumes = torch.zeros(frames, 12, 20, 12, dtype=torch.bool)
    poses = torch.eye(4, dtype=torch.float64).repeat(frames, 2, 1, 1)
    for t in range(frames):
        volumes[t][labels == 1] = True
        volumes[t][torch.roll(labels == 2, t, 1)] = True
        poses[t, 1, 1, 3] = t * float(spacing[1])
    margin = evidence_margin(volumes, labels, poses, spacing=spacing, origin=origin)
    assert float(margin[labels == 2].median()) > 0.5
    inverse = poses.clone()
    inverse[:, 1, 1, 3] *= -1
    assert float(evidence_margin(volumes, labels, inverse, spacing=spacing, origin=origin)[labels == 2].median()) < 0


def test_evidence_margin_of_one_part_and_of_an_empty_object():
    from artiseg.metrics import evidence_margin

    volumes, labels, poses = _ball_and_block()
    one = evidence_margin(volumes, (labels > 0).long(), poses[:, :1])
    assert bool(torch.isinf(one[labels > 0]).all()) and bool(torch.isnan(one[labels == 0]).all())
    empty = evidence_margin(volumes, torch.zeros_like(labels), poses)
    assert bool(torch.isnan(empty).all())
    scores = evaluate(torch.zeros_like(labels), torch.zeros_like(labels), margin=empty)
    assert math.isnan(scores.decidable_fraction) and math.isnan(scores.decidable_accuracy)


def test_decidable_scores_follow_the_matching():
    # Predicted labels renumbered, plus a predicted part that matches nothing: the decided voxels are scored
    # after the Hungarian matching, and the unmatched part counts as wrong.
    true = torch.tensor([1, 1, 1, 1, 2, 2, 2, 2, 0]).reshape(1, 1, 9)
    pred = torch.tensor([2, 2, 2, 3, 1, 1, 1, 1, 0]).reshape(1, 1, 9)
    margin = torch.tensor([5.0, 5.0, 0.0, 5.0, 5.0, 0.0, 0.0, 5.0, float("nan")], dtype=torch.float64).reshape(1, 1, 9)
    scores = evaluate(pred, true, margin=margin)
    assert scores.decidable_fraction == pytest.approx(5 / 8)
    assert scores.decidable_accuracy == pytest.approx(4 / 5)  # the decided voxel labelled 3 is wrong
    assert math.isnan(evaluate(pred, true, margin=margin, threshold=10.0).decidable_accuracy)  # none decided


def test_epe_follows_the_matching_of_renumbered_parts():
    # the fit calls the truth's part 1 "2" and part 2 "1", poses renumbered alike: a perfect fit, EPE 0
    labels = torch.zeros(4, 4, 4, dtype=torch.long)
    labels[:2] = 1
    labels[2:] = 2
    true_poses = torch.eye(4, dtype=torch.float64).repeat(3, 2, 1, 1)
    true_poses[1:, 1, 0, 3] = 3.0  # part 2 moves, part 1 stays
    pred_labels = torch.tensor([0, 2, 1])[labels]
    pred_poses = true_poses.flip(1)
    s = evaluate(pred_labels, labels, poses=pred_poses, true_poses=true_poses, spacing=torch.ones(3),
                 origin=torch.zeros(3))  # fmt: skip
    assert s.matching == [2, 1] and s.accuracy == 1.0
    assert s.epe == 0.0 and s.epe_max == 0.0
