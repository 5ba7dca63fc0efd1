"""Ground-truth files, and a fit scored against one (``artiseg eval``).

A truth file is an ``.npz`` with ``gt_labels`` ``(D, H, W)`` (0 no part, 1..R the parts) and optionally
``gt_poses`` ``(T, R, 4, 4)`` (``frame_from_ref``, world units), ``volumes`` (the scene, for the margin of what the
data decide) and ``spacing`` / ``origin``: what ``artiseg synth`` writes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..checks import check_poses, check_vector3
from ..core.result import FitResult
from ..errors import InputError
from ..io.readers import read_npz
from .scores import evaluate, evidence_margin

__all__ = ["GroundTruth", "load_truth", "score_result"]


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    """A truth file's content, checked.

    Attributes:
        path: the file.
        labels: ``(D, H, W)`` long.
        poses: ``(T, R, 4, 4)`` float64 as stored (shape and rigidity are checked against a result in
            :func:`score_result`), or None.
        volumes: the scene's volumes ``(T, D, H, W)``, or None.
        spacing, origin: ``(3,)`` float64, or None where the file has none.
    """

    path: str
    labels: Tensor
    poses: Tensor | None = None
    volumes: Tensor | None = None
    spacing: Tensor | None = None
    origin: Tensor | None = None


def load_truth(path: str | Path) -> GroundTruth:
    """Read a ground-truth ``.npz``; raises :class:`~artiseg.errors.InputError` naming the file and what is wrong."""
    path = str(path)
    truth = read_npz(path)
    if "gt_labels" not in truth:
        raise InputError(f"{path} has no key 'gt_labels' (found: {', '.join(sorted(truth))})")
    raw = truth["gt_labels"]
    if raw.dtype.kind not in "iub":
        raise InputError(f"{path}: gt_labels must be integer part labels, got {raw.dtype}")
    labels = torch.from_numpy(raw.astype(np.int64))
    if labels.numel() and int(labels.min()) < 0:
        raise InputError(f"{path}: gt_labels holds negative labels (down to {int(labels.min())}); "
                         "0 is no part, 1..R the parts")  # fmt: skip
    poses = None
    if "gt_poses" in truth:
        if truth["gt_poses"].dtype.kind not in "iuf":
            raise InputError(f"{path}: gt_poses must hold numbers, got dtype {truth['gt_poses'].dtype}")
        poses = torch.from_numpy(truth["gt_poses"]).double()
    grid = {}
    for key in ("spacing", "origin"):
        if key in truth:
            grid[key] = check_vector3(truth[key], f"{path}: {key}", positive=key == "spacing")  # as load_volumes
    volumes = torch.from_numpy(truth["volumes"]) if "volumes" in truth else None
    return GroundTruth(path, labels, poses, volumes, **grid)


def score_result(result: FitResult, truth: GroundTruth) -> dict[str, Any]:
    """Every score of ``result`` against ``truth`` (:func:`~artiseg.metrics.evaluate`'s, as a dict), on the voxels
    the scene's volumes decide too where the file holds them. What could not be scored is said, not guessed:
    ``epe_not_computed`` and ``decidable_not_computed`` give the reason.

    Raises:
        InputError: the truth is on another grid than the result (shape, spacing or origin), or its poses are not
            rigid motions.
    """
    path = truth.path
    if truth.labels.shape != result.labels.shape:
        raise InputError(
            f"ground truth grid {tuple(truth.labels.shape)} differs from the result's {tuple(result.labels.shape)}"
        )
    for key, theirs, mine in (("spacing", truth.spacing, result.spacing), ("origin", truth.origin, result.origin)):
        # the same voxels must be the same places, or the scores compare different worlds
        if theirs is not None and not torch.allclose(theirs, mine.double().cpu(), rtol=1e-6, atol=1e-9):
            raise InputError(f"{path} has {key} {theirs.tolist()} but the result {mine.tolist()}: "
                             "they are not on the same grid (was the result fitted from this file?)")  # fmt: skip
    gt_poses, note = _comparable_poses(result, truth)
    margin, why = None, note if gt_poses is None else f"{path} has no volumes"
    if gt_poses is not None and truth.volumes is not None:  # a scene file (artiseg synth): what its volumes decide
        try:
            margin = evidence_margin(truth.volumes, truth.labels, gt_poses, spacing=result.spacing,
                                     origin=result.origin)  # fmt: skip
        except InputError as err:
            why = f"{path}: {err}"
    epe = note is None
    scores = evaluate(result.labels, truth.labels, poses=result.poses if epe else None,
                      true_poses=gt_poses if epe else None, spacing=result.spacing, origin=result.origin,
                      margin=margin).as_dict()  # fmt: skip
    if note:
        scores["epe_not_computed"] = note
    if margin is None:
        scores["decidable_not_computed"] = why
    return scores


def _comparable_poses(result: FitResult, truth: GroundTruth) -> tuple[Tensor | None, str | None]:
    """The truth's poses, checked as rigid motions (or None), and why the EPE cannot be computed (None if it can):
    poses missing, of the wrong shape, or of other part or frame counts than the result's (the labels can still be
    scored then, and the margin is the truth's alone)."""
    path, gt_poses = truth.path, truth.poses
    (t, r) = result.poses.shape[:2]
    if gt_poses is None:
        return None, f"{path} has no gt_poses"
    g = tuple(gt_poses.shape)
    if len(g) != 4 or g[2:] != (4, 4):
        return None, f"the ground truth's gt_poses has shape {g}, not (frames, parts, 4, 4)"
    # NaN or non-rigid truth would give an EPE (and a margin) of nothing
    gt_poses = check_poses(gt_poses, g[0], g[1], f"{path}: gt_poses", tol=1e-3, row_tol=1e-6)
    if g[:2] != (t, r):
        return gt_poses, f"the result has {r} parts and {t} frames, the ground truth {g[1]} parts and {g[0]} frames"
    return gt_poses, None
