"""Warping: sample distance fields at moved points with ``grid_sample``.

artiseg warps only the points it needs (the object's voxels of frame 0, moved by each part's motion): at
64^3 the arm fills about 2% of the grid, so this is ~50 times less work than resampling the whole grid.
:func:`warp_volume` resamples a whole grid, for pictures and checks; :func:`move_labels` moves a labelling by
per-part poses with it. Both use trilinear interpolation with
``align_corners=True`` and ``padding_mode="border"`` (a point beyond the grid reads the nearest border voxel,
which is outside the object for any valid input). Conventions: :mod:`artiseg.grid`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from .grid import grid_from_world, world_from_voxel
from .poses import transform_points

__all__ = ["sample_points", "warp_volume", "move_labels"]


def sample_points(fields: Tensor, points: Tensor, spacing: Tensor, origin: Tensor) -> Tensor:
    """Trilinear samples of one field per batch element at world points.

    Args:
        fields: ``(B, D, H, W)`` (or ``(B, C, D, H, W)``).
        points: ``(B, ..., 3)`` world points.
        spacing, origin: ``(3,)``.

    Returns:
        ``(B, ...)`` (or ``(B, C, ...)``) sampled values; differentiable in ``points`` and ``fields``.
    """
    vol = fields if fields.ndim == 5 else fields.unsqueeze(1)
    batch = points.shape[0]
    rest = points.shape[1:-1]
    grid = grid_from_world(points.reshape(batch, 1, 1, -1, 3), vol.shape[-3:], spacing, origin)
    out = F.grid_sample(vol, grid.to(vol.dtype), mode="bilinear", padding_mode="border", align_corners=True)
    out = out.reshape(batch, vol.shape[1], *rest)
    return out if fields.ndim == 5 else out.squeeze(1)


def warp_volume(
    volume: Tensor,
    rotation: Tensor,
    translation: Tensor,
    spacing: Tensor,
    origin: Tensor,
    *,
    shape: Sequence[int] | None = None,
    mode: str = "bilinear",
) -> Tensor:
    """Resample a whole grid: ``out(x) = volume(rotation @ x + translation)``.

    To move a frame-0 field into frame ``t`` by ``frame_from_ref`` (``x_t = R x_0 + t``), pass the inverse,
    ``ref_from_frame``: ``out(x_t) = volume(R^T (x_t - t))``.

    Args:
        volume: ``(B, D, H, W)``.
        rotation: ``(B, 3, 3)``; translation: ``(B, 3)``: the map from output world points to input world points.
        spacing, origin: ``(3,)`` of both grids.
        shape: output grid ``(D, H, W)`` (default: the input's).
        mode: ``"bilinear"`` (trilinear) or ``"nearest"``.

    Returns:
        ``(B, D', H', W')``.
    """
    shape = tuple(shape or volume.shape[-3:])
    dtype = torch.promote_types(rotation.dtype, spacing.dtype)  # float32 rotations may meet float64 spacing
    rotation, translation = rotation.to(dtype), translation.to(dtype)
    spacing, origin = spacing.to(device=volume.device, dtype=dtype), origin.to(device=volume.device, dtype=dtype)
    axes = [torch.arange(n, dtype=dtype, device=volume.device) for n in shape]
    index = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
    points = world_from_voxel(index, spacing, origin)
    moved = transform_points(rotation, translation, points.expand(volume.shape[0], -1, -1))
    grid = grid_from_world(moved, volume.shape[-3:], spacing, origin).reshape(volume.shape[0], *shape, 3)
    out = F.grid_sample(
        volume.unsqueeze(1), grid.to(volume.dtype), mode=mode, padding_mode="border", align_corners=True
    )
    return out.squeeze(1)


def move_labels(labels: Tensor, poses: Tensor, spacing: Tensor, origin: Tensor) -> Tensor:
    """Labels ``(D, H, W)`` of frame 0 moved by ``poses`` ``(R, 4, 4)`` (``frame_from_ref``) onto the same grid.

    Backward warping (every output voxel looks up its frame-0 point under each part's inverse motion) leaves no
    holes; where two parts land on one voxel the higher label wins.
    """
    out = torch.zeros_like(labels)
    inv = torch.linalg.inv(poses.double().to(labels.device))
    for i in range(poses.shape[0]):
        mask = (labels == i + 1).double()[None]
        moved = warp_volume(mask, inv[i : i + 1, :3, :3], inv[i : i + 1, :3, 3], spacing.double(), origin.double())
        out[moved[0] > 0.5] = i + 1
    return out
