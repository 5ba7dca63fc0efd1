"""Accuracy of a segmentation and of the recovered motions against ground truth.

Predicted parts carry arbitrary numbers, so they are first matched one-to-one to the true parts by the
Hungarian algorithm on the overlap counts (``scipy.optimize.linear_sum_assignment``). Scores are computed over
the voxels that either labelling puts in the object (label > 0); a predicted label 0 on an object voxel counts
as an error, and so does a part label on a voxel the truth leaves empty (the phantom volume of a visual hull).
``object_accuracy`` leaves those out: the fraction of the true object's voxels given the right part, which tells
how well the parts were found apart from how much phantom volume label 0 took. EPE is in voxels: the
displacement is divided by the spacing, axis by axis, before its norm.

What the data can decide (:func:`evidence_margin`): a voxel's true part is told from the others only by how much
worse the other parts' motions explain it. A link that turns about its own axis of symmetry (a motor housing
coaxial with its joint, a round base under a yawing shoulder, a flange that rolls) looks the same under its
neighbour's motion, and nothing in the volumes says which of the two it follows. ``decidable_accuracy`` scores
only the voxels whose true motion fits better than every other part's true motion by ``DECIDABLE_MARGIN``; the
rest are left to the prior, and no method that sees only the volumes can be held to them.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from ..checks import check_number, check_poses, check_vector3, check_volumes
from ..core.distance import signed_distance
from ..core.grid import voxel_centres
from ..core.poses import transform_points
from ..core.warp import distance_residuals
from ..errors import InputError, InputTypeError

__all__ = [
    "DECIDABLE_MARGIN",
    "SegmentationScores",
    "match_parts",
    "segmentation_scores",
    "end_point_error",
    "evidence_margin",
    "evaluate",
]

DECIDABLE_MARGIN = 1.0  # voxel^2: a voxel is decidable when every other part's true motion misfits it by this much


@dataclasses.dataclass
class SegmentationScores:
    """Scores of a fit against ground truth.

    Attributes:
        accuracy: fraction of object voxels with the right (matched) label.
        mean_iou: mean over the true parts present of the intersection over union with the matched predicted part.
        rand_index: Rand index of the two labellings over the object voxels (label 0 is a cluster too).
        object_accuracy: fraction of the true object's voxels (true label > 0) with the right (matched) label;
            equal to ``accuracy`` when the prediction puts no part outside the true object.
        epe: mean end-point error in voxels over all true-part voxels and frames 1..T-1 (NaN without poses).
        epe_per_part: ``(R,)`` the same per true part.
        epe_max: largest end-point error of any voxel in any frame.
        matching: ``matching[j]`` is the predicted label matched to true part ``j + 1``, one entry per true part
            (the true labels' largest, or the true poses' part count). Where the fit has fewer parts with voxels,
            a true part it missed is matched to one of its labels without voxels.
        decidable_fraction: fraction of the true object's voxels that the data decide (evidence margin at least
            ``threshold``, :data:`DECIDABLE_MARGIN` by default; NaN unless :func:`evaluate` was given ``margin``,
            or if it decides none).
        decidable_accuracy: fraction of those voxels with the right (matched) label (NaN likewise).
    """

    accuracy: float
    mean_iou: float
    rand_index: float
    object_accuracy: float
    epe: float
    epe_per_part: list[float]
    epe_max: float
    matching: list[int]
    decidable_fraction: float = float("nan")
    decidable_accuracy: float = float("nan")

    def as_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)


def _contingency(pred: np.ndarray, true: np.ndarray, parts: int) -> np.ndarray:
    table = np.zeros((parts + 1, parts + 1), dtype=np.int64)
    np.add.at(table, (true, pred), 1)
    return table


def match_parts(pred: Tensor, true: Tensor, parts: int) -> list[int]:
    """Hungarian matching: ``out[j]`` is the predicted label (1..R) of true part ``j + 1``."""
    table = _contingency(pred.flatten().cpu().numpy(), true.flatten().cpu().numpy(), parts)[1:, 1:]
    rows, cols = linear_sum_assignment(-table)
    out = [0] * parts
    for r, c in zip(rows, cols, strict=True):
        out[r] = int(c) + 1
    return out


def _relabel(matching: list[int], parts: int) -> np.ndarray:
    """``(R + 1,)`` the true part each predicted label is matched to (0 for label 0 and unmatched labels)."""
    relabel = np.zeros(parts + 1, dtype=np.int64)
    for j, m in enumerate(matching):
        relabel[m] = j + 1
    return relabel


def _rand_index(table: np.ndarray) -> float:
    n = table.sum()
    if n < 2:
        return 1.0

    def pairs(x: np.ndarray) -> float:
        return float((x * (x - 1)).sum() / 2)

    total = n * (n - 1) / 2
    same_both = pairs(table)
    same_true = pairs(table.sum(1))
    same_pred = pairs(table.sum(0))
    return float((total + 2 * same_both - same_true - same_pred) / total)


def segmentation_scores(pred: Tensor, true: Tensor, parts: int) -> tuple[float, float, float, float, list[int]]:
    """Accuracy, mean IoU, Rand index, object accuracy and the matching of two ``(D, H, W)`` labellings with
    labels 0..R (see :class:`SegmentationScores`)."""
    if pred.shape != true.shape:
        raise InputError(f"labels of shape {tuple(pred.shape)} and {tuple(true.shape)} do not match")
    p = pred.flatten().cpu().long().numpy()
    t = true.flatten().cpu().long().numpy()
    if p.min() < 0 or t.min() < 0 or p.max() > parts or t.max() > parts:
        raise InputError(f"labels must lie in 0..{parts}")
    matching = match_parts(pred, true, parts)
    p = _relabel(matching, parts)[p]
    obj = t > 0
    object_accuracy = float((p[obj] == t[obj]).mean()) if obj.any() else 1.0
    fg = (p > 0) | obj
    p, t = p[fg], t[fg]
    accuracy = float((p == t).mean()) if len(t) else 1.0
    ious = []
    for j in np.unique(t[t > 0]).tolist():  # the true parts present (more predicted parts, unused ids: no IoU)
        inter = np.sum((p == j) & (t == j))
        union = np.sum((p == j) | (t == j))
        ious.append(inter / union)
    mean_iou = float(np.mean(ious)) if ious else 1.0
    return accuracy, mean_iou, _rand_index(_contingency(p, t, parts)), object_accuracy, matching


def end_point_error(
    pred_poses: Tensor, true_poses: Tensor, true_labels: Tensor, matching: list[int], spacing: Tensor, origin: Tensor
) -> tuple[float, list[float], float]:
    """Mean end-point error in voxels.

    Args:
        pred_poses, true_poses: ``(T, R, 4, 4)`` ``frame_from_ref`` in world units.
        true_labels: ``(D, H, W)``.
        matching: from :func:`match_parts`.
        spacing, origin: ``(3,)``.

    Returns:
        The mean over every true-part voxel and frame ``1..T-1``, the per-part means and the maximum.
    """
    if pred_poses.shape != true_poses.shape:
        raise InputError(f"poses of shape {tuple(pred_poses.shape)} and {tuple(true_poses.shape)} do not match")
    pred_poses, true_poses = pred_poses.double().cpu(), true_poses.double().cpu()
    spacing, origin = spacing.double().cpu(), origin.double().cpu()
    total, count, worst, per_part = 0.0, 0, 0.0, []
    for j, m in enumerate(matching):
        pts, _ = voxel_centres(true_labels.cpu() == j + 1, spacing, origin)
        if len(pts) == 0:
            per_part.append(float("nan"))
            continue
        est = transform_points(pred_poses[1:, m - 1, :3, :3], pred_poses[1:, m - 1, :3, 3], pts)
        ref = transform_points(true_poses[1:, j, :3, :3], true_poses[1:, j, :3, 3], pts)
        err = ((est - ref) / spacing).norm(dim=-1)
        per_part.append(float(err.mean()))
        total += float(err.sum())
        count += err.numel()
        worst = max(worst, float(err.max()))
    return (total / count if count else float("nan")), per_part, worst


def evidence_margin(
    volumes: Tensor,
    true_labels: Tensor,
    true_poses: Tensor,
    *,
    spacing: Tensor | float = 1.0,
    origin: Tensor | float = 0.0,
    smooth: float = 0.6,
    band: float = 6.0,
) -> Tensor:
    r"""How clearly the volumes tell each frame-0 voxel's true part, in voxel\ :sup:`2`.

    Under the true motions, the residual of a part at a voxel is :math:`r_{tj}(y) = S_t(F_{tj} y) - S_0(y)` (the
    data term of :mod:`artiseg.core.likelihood`, in voxels). The margin of a voxel of true part :math:`i` is
    :math:`\min_{j \ne i} \sum_t r_{tj}(y)^2 - \sum_t r_{ti}(y)^2` over frames ``1..T-1``: how much worse the
    best other part's motion explains it. Near 0 (or below) the data cannot say which of the two it follows.

    Args:
        volumes: ``(T, D, H, W)`` the scene's volumes (occupancy or distances), as given to :func:`artiseg.fit`.
        true_labels: ``(D, H, W)`` labels 0..R of frame 0.
        true_poses: ``(T, R, 4, 4)`` ``frame_from_ref``, world units.
        spacing, origin: ``(3,)`` (or scalars) of the grid.
        smooth: Gaussian smoothing of the distance fields, voxels (the fit's ``distance.final_smooth``).
        band: outside distances are clamped at this many voxels (the fit's ``distance.band``).

    Returns:
        ``(D, H, W)`` float64 on the CPU: the margin at every object voxel, NaN where the true label is 0 (all NaN
        for an empty object; ``inf`` on the object of a one-part scene).
    """
    volumes = check_volumes(volumes)
    true_labels = _labels(true_labels, "true_labels").cpu()
    spacing64 = check_vector3(spacing, "spacing", positive=True)
    origin64 = check_vector3(origin, "origin")
    check_number(smooth, "smooth", low=0.0, unit="voxels")
    check_number(band, "band", low=0.0, strict=True, unit="voxels")
    if true_labels.shape != volumes.shape[1:]:
        raise InputError(f"true_labels of shape {tuple(true_labels.shape)} do not match the volumes' grid "
                         f"{tuple(volumes.shape[1:])}: pass the labels of frame 0 of the same scene")  # fmt: skip
    shape = tuple(torch.as_tensor(true_poses).shape)
    if len(shape) != 4:
        raise InputError(f"true_poses must be (T, R, 4, 4) with T = {volumes.shape[0]} frames, got {shape}")
    true_poses = check_poses(true_poses, volumes.shape[0], shape[1], "true_poses")
    parts = shape[1]
    if int(true_labels.min()) < 0 or int(true_labels.max()) > parts:
        raise InputError(f"true_labels must lie in 0..{parts} (the parts of true_poses), got "
                         f"{int(true_labels.min())}..{int(true_labels.max())}: pass the labels and poses of one "
                         "scene")  # fmt: skip
    out = torch.full(true_labels.shape, float("nan"), dtype=torch.float64)
    obj = true_labels > 0
    if not bool(obj.any()):
        return out
    fields = signed_distance(volumes.cpu(), spacing64, band=band, smooth=smooth)  # float32, as the fit samples
    pts, flat = voxel_centres(obj, spacing64, origin64)
    sp32, o32 = spacing64.float(), origin64.float()
    ref = fields[0].flatten()[flat].double()
    sq = torch.zeros(parts, len(pts), dtype=torch.float64)
    voxel = float(spacing64.min())
    for t in range(1, volumes.shape[0]):  # one frame at a time: (R, P) instead of (T, R, P)
        pose = true_poses[t : t + 1]  # (1, R, 4, 4): the points moved in float64, sampled in float32
        res = distance_residuals(fields[t : t + 1], pose[..., :3, :3], pose[..., :3, 3], pts, ref, sp32, o32)[0]
        sq += (res / voxel) ** 2
    own = true_labels.flatten()[flat] - 1
    mine = sq.gather(0, own[None])[0]
    others = sq.scatter(0, own[None], float("inf")).amin(0)
    out.view(-1)[flat] = others - mine
    return out


def _labels(labels: Tensor, name: str) -> Tensor:
    """A label grid as an integer tensor (numpy arrays welcome)."""
    t = torch.as_tensor(labels)
    if t.is_floating_point() or t.is_complex():
        raise InputTypeError(f"{name} must hold integer part labels, got {t.dtype}")
    return t.long()  # bool and unsigned integers too (torch reduces few of those)


def evaluate(
    labels: Tensor,
    true_labels: Tensor,
    *,
    poses: Tensor | None = None,
    true_poses: Tensor | None = None,
    spacing: Tensor | None = None,
    origin: Tensor | None = None,
    margin: Tensor | None = None,
    threshold: float = DECIDABLE_MARGIN,
) -> SegmentationScores:
    """All scores of a fit (see :class:`SegmentationScores`).

    ``margin`` ``(D, H, W)`` (:func:`evidence_margin` of the scene) adds the scores over the voxels the data
    decide: those whose margin reaches ``threshold`` voxel^2 (both scores stay NaN if none does).

    The EPE needs both pose sets and the grid they are in: ``spacing`` and ``origin`` ``(3,)`` (a fit's
    ``result.spacing`` and ``result.origin``), since it is in voxels and the poses in world units. Labels may be
    tensors or numpy arrays.
    """
    labels, true_labels = _labels(labels, "labels"), _labels(true_labels, "true_labels")
    if (poses is None) != (true_poses is None):
        raise InputError("the EPE needs both poses and true_poses (or neither, to score the labels only)")
    if poses is not None and (spacing is None or origin is None):
        raise InputError("the EPE is in voxels and the poses in world units: pass spacing= and origin= too (a fit's "
                         "result.spacing and result.origin)")  # fmt: skip
    if poses is not None:
        poses, true_poses = _poses(poses, "poses"), _poses(true_poses, "true_poses")
        spacing, origin = check_vector3(spacing, "spacing", positive=True), check_vector3(origin, "origin")
    true_parts = int(max(int(true_labels.max()), 1 if true_poses is None else int(true_poses.shape[1]), 1))
    parts = max(true_parts, int(labels.max()))
    acc, miou, ri, obj, matching = segmentation_scores(labels, true_labels, parts)
    decidable_fraction = decidable_accuracy = float("nan")
    if margin is not None:
        margin = torch.as_tensor(margin).cpu()
        if margin.shape != true_labels.shape:
            raise InputError(f"margin of shape {tuple(margin.shape)} does not match the labels "
                             f"{tuple(true_labels.shape)}: pass evidence_margin() of the same scene")  # fmt: skip
        t = true_labels.cpu()
        if not bool((torch.isnan(margin) == (t == 0)).all()):
            raise InputError("margin is NaN off the true object and a number on it: pass evidence_margin() of the "
                             "same scene and true labels")  # fmt: skip
        decided = (t > 0) & (margin >= threshold)
        relabel = torch.from_numpy(_relabel(matching, parts))
        if bool(decided.any()):
            decidable_fraction = float(decided.sum().double() / (t > 0).sum())
            decidable_accuracy = float((relabel[labels.cpu()][decided] == t[decided]).double().mean())
    epe, per_part, worst = float("nan"), [], float("nan")
    if poses is not None and true_poses is not None and spacing is not None and origin is not None:
        if poses.shape[1] < parts:
            raise InputError(f"the fit has {poses.shape[1]} parts but the ground truth has {parts}")
        epe, per_part, worst = end_point_error(poses, true_poses, true_labels, matching[:true_parts], spacing, origin)
    return SegmentationScores(acc, miou, ri, obj, epe, per_part, worst, matching[:true_parts], decidable_fraction,
                              decidable_accuracy)  # fmt: skip


def _poses(poses: object, name: str) -> Tensor:
    """Poses ``(T, R, 4, 4)`` checked: finite rigid motions, the identity in frame 0 (float64, CPU). The rotations
    may be 1e-3 off, as :meth:`~artiseg.core.result.FitResult.load` takes them (another writer's float32)."""
    poses = torch.as_tensor(poses)
    if poses.ndim != 4:
        raise InputError(f"{name} must be (T, R, 4, 4), got shape {tuple(poses.shape)}")
    return check_poses(poses, poses.shape[0], poses.shape[1], name, tol=1e-3, row_tol=1e-6)
