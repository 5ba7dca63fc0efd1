"""Warping: sample distance fields at moved points with ``grid_sample``.

artiseg warps only the points it needs (the object's voxels of frame 0, moved by each part's motion): at
64^3 the arm fills about 2% of the grid, so this is ~50 times less work than resampling the whole grid.
:func:`warp_volume` resamples a whole grid, for pictures and checks; :func:`move_labels` moves a labelling by
per-part poses with it. Both use trilinear interpolation with
``align_corners=True`` and ``padding_mode="border"`` (a point beyond the grid reads the nearest border voxel,
which is outside the object for any valid input). Conventions: :mod:`artiseg.core.grid`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from .grid import grid_from_world, voxel_from_world, world_from_voxel
from .poses import transform_points

__all__ = ["sample_points", "distance_residuals", "warp_volume", "move_labels"]


def sample_points(
    fields: Tensor, points: Tensor, spacing: Tensor, origin: Tensor, *, affine: tuple[Tensor, Tensor] | None = None
) -> Tensor:
    """Trilinear samples of one field per batch element at world points.

    Args:
        fields: ``(B, D, H, W)`` (or ``(B, C, D, H, W)``).
        points: ``(B, ..., 3)`` world points.
        spacing, origin: ``(3,)``.
        affine: ``grid_affine(fields.shape[-3:], spacing, origin)`` (:func:`~artiseg.core.grid.grid_affine`), for a
            caller that samples the same grid many times (computed here when not given).

    Returns:
        ``(B, ...)`` (or ``(B, C, ...)``) sampled values; differentiable in ``points`` and ``fields``.
    """
    vol = fields if fields.ndim == 5 else fields.unsqueeze(1)
    batch = points.shape[0]
    rest = points.shape[1:-1]
    grid = grid_from_world(points.reshape(batch, 1, 1, -1, 3), vol.shape[-3:], spacing, origin, affine=affine)
    out = F.grid_sample(vol, grid.to(vol.dtype), mode="bilinear", padding_mode="border", align_corners=True)
    out = out.reshape(batch, vol.shape[1], *rest)
    return out if fields.ndim == 5 else out.squeeze(1)


def distance_residuals(
    fields: Tensor, rotation: Tensor, translation: Tensor, points: Tensor, ref_values: Tensor, spacing: Tensor,
    origin: Tensor,
) -> Tensor:  # fmt: skip
    """The data term's residual ``r = S_t(R y + t) - S_0(y)``: each frame's distance field at the frame-0 points
    moved by each part's motion, less their frame-0 distance (:mod:`artiseg.core.likelihood`).

    Args:
        fields: ``(T, D, H, W)`` distance fields of the frames compared.
        rotation: ``(T, R, 3, 3)``; translation: ``(T, R, 3)``: ``frame_from_ref`` of every part.
        points: ``(R, P, 3)`` or ``(P, 3)`` frame-0 world points; ref_values: their frame-0 distance, broadcast
            against the result.
        spacing, origin: ``(3,)`` of the fields' grid.

    Returns:
        ``(T, R, P)``; differentiable in the poses.
    """
    return sample_points(fields, transform_points(rotation, translation, points), spacing, origin) - ref_values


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

    Backward warping (every output voxel looks up its frame-0 point under each part's inverse motion, trilinear,
    kept above 0.5) leaves no holes; where two parts land on one voxel the higher label wins. Each part samples
    only the box its voxels can reach (its frame-0 box, one voxel wider, moved), not the whole grid: a picture of
    the 7-part xarm6 at 64^3 moves 4 times quicker (the same labels).
    """
    out = torch.zeros_like(labels)
    device, f64 = labels.device, torch.float64
    spacing, origin = spacing.to(device, f64), origin.to(device, f64)
    poses = poses.to(device, f64)
    inv = torch.linalg.inv(poses)
    top = torch.tensor(labels.shape, device=device) - 1
    cube = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], device=device)
    for i in range(poses.shape[0]):
        mask = labels == i + 1
        index = torch.nonzero(mask)
        if len(index) == 0:
            continue
        # a trilinear sample above 0.5 lies within one voxel of a part voxel: in this box, zero on its faces
        lo, hi = (index.amin(0) - 1).clamp(min=0), torch.minimum(index.amax(0) + 1, top)
        crop = mask[lo[0] : hi[0] + 1, lo[1] : hi[1] + 1, lo[2] : hi[2] + 1].to(f64)
        corners = world_from_voxel((lo + (hi - lo) * cube).to(f64), spacing, origin)
        reach = voxel_from_world(transform_points(poses[i, :3, :3], poses[i, :3, 3], corners), spacing, origin)
        a = reach.amin(0).floor().long().clamp(min=0)
        b = torch.minimum(reach.amax(0).ceil().long(), top)
        if bool((a > b).any()):  # moved off the grid
            continue
        axes = [torch.arange(int(u), int(v) + 1, device=device, dtype=f64) for u, v in zip(a, b, strict=True)]
        box = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)
        back = transform_points(inv[i, :3, :3], inv[i, :3, 3], world_from_voxel(box, spacing, origin).reshape(-1, 3))
        inside = sample_points(crop[None], back[None], spacing, world_from_voxel(lo.to(f64), spacing, origin))[0]
        region = out[a[0] : b[0] + 1, a[1] : b[1] + 1, a[2] : b[2] + 1]
        region[(inside > 0.5).reshape(box.shape[:3])] = i + 1
    return out
