"""Coordinate conventions of artiseg, written down once.

Everything in artiseg that maps between array indices, world points and ``grid_sample`` coordinates goes
through the functions of this module, and ``tests/test_grid.py`` checks each statement below.

Arrays
    A volume sequence is a tensor ``(T, D, H, W)``: frame, then array axes 0, 1, 2. A single volume is
    ``(D, H, W)``. Where a channel is needed (``conv3d``, ``grid_sample``) it is ``(B, C, D, H, W)``.

Voxel indices and world points
    A voxel index is ``(i, j, k)`` in array-axis order (``i`` along axis 0 / D, ``k`` along axis 2 / W).
    A world point is a ``(..., 3)`` tensor **in the same axis order**, in world units:
    ``world = origin + spacing * (i, j, k)``. ``spacing`` and ``origin`` are ``(3,)``, also in array-axis
    order. Voxel centres sit on integer indices; there is no half-voxel shift.

``grid_sample``
    PyTorch's ``grid_sample`` reads ``grid[..., 0]`` as x along the *last* axis (W), ``grid[..., 1]`` as y
    along H and ``grid[..., 2]`` as z along D, each normalised to ``[-1, 1]``. artiseg always uses
    ``align_corners=True``, so ``-1`` and ``+1`` are the centres of the first and last voxel:
    ``normalised = 2 * index / (size - 1) - 1``, and then the three components are reversed to
    ``(k, j, i)`` order. :func:`grid_from_world` does both.

Transforms
    A rigid transform is a 4x4 matrix named by its frames: ``frame_from_ref`` maps a world point of a part in
    the reference frame (frame 0) to its world point in frame ``t``: ``x_t = R @ x_0 + t``. The paper writes the
    inverse, ``T_in`` (frame n to frame 0). artiseg stores and returns ``frame_from_ref`` everywhere: a fit's
    ``poses[t, i]`` is ``frame_from_ref`` of part ``i`` at frame ``t`` and ``poses[0]`` is the identity.

The fit's internal frame
    Inside a fit (:func:`artiseg.fit` and everything it calls, and :func:`artiseg.kinematics.fit_articulated`)
    points are world points measured from the grid's ``origin``, ``y = x - origin``, so that float32 stays exact
    however far the grid lies from the world's origin; the internal grid has origin 0 and the same spacing. A
    motion ``x' = R x + t`` reads ``y' = R y + (t + R origin - origin)`` there. :func:`recentre` converts a
    translation between the two, and is the only place that does; results are returned in world coordinates.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = [
    "world_from_voxel",
    "voxel_from_world",
    "grid_from_world",
    "grid_affine",
    "unravel",
    "scatter_to_grid",
    "voxel_centres",
    "as_vector3",
    "recentre",
]


def as_vector3(value: Tensor | Sequence[float] | float, *, like: Tensor) -> Tensor:
    """Return ``value`` as a ``(3,)`` tensor on ``like``'s device and dtype (a scalar is repeated)."""
    out = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if out.ndim == 0:
        out = out.expand(3)
    return out.reshape(3)


def world_from_voxel(index: Tensor, spacing: Tensor, origin: Tensor) -> Tensor:
    """Map voxel indices ``(..., 3)`` (array-axis order, may be fractional) to world points ``(..., 3)``."""
    return origin + spacing * index


def voxel_from_world(points: Tensor, spacing: Tensor, origin: Tensor) -> Tensor:
    """Map world points ``(..., 3)`` to fractional voxel indices ``(..., 3)``, the inverse of
    :func:`world_from_voxel`."""
    return (points - origin) / spacing


def grid_from_world(
    points: Tensor, shape: Sequence[int], spacing: Tensor, origin: Tensor, *,
    affine: tuple[Tensor, Tensor] | None = None,
) -> Tensor:  # fmt: skip
    """Map world points ``(..., 3)`` to ``grid_sample`` coordinates ``(..., 3)`` in ``(x, y, z)`` order.

    Args:
        points: world points, ``(..., 3)`` in array-axis order.
        shape: the grid size ``(D, H, W)``.
        spacing: ``(3,)`` voxel size.
        origin: ``(3,)`` world point of voxel ``(0, 0, 0)``.
        affine: ``grid_affine(shape, spacing, origin)``, for a caller that maps points to the same grid many times
            (computed here when not given).

    Returns:
        ``(..., 3)`` normalised coordinates for ``grid_sample(..., align_corners=True)``.
    """
    if affine is None:
        affine = grid_affine(shape, spacing.to(points.dtype), origin.to(points.dtype))
    matrix, offset = affine
    # One fused multiply-add (and one product in the backward); the subtraction, division, scaling and flip written
    # out took the pose solver's sampling of the fit's points as long as the trilinear sampling itself
    out = torch.addmm(offset.to(points.dtype), points.reshape(-1, 3), matrix.to(points.dtype))
    return out.reshape(points.shape)


def grid_affine(shape: Sequence[int], spacing: Tensor, origin: Tensor) -> tuple[Tensor, Tensor]:
    """The affine map of :func:`grid_from_world`: ``grid = points @ matrix + offset``, ``matrix`` ``(3, 3)`` (a
    scaling with its columns reversed) and ``offset`` ``(3,)``, in ``spacing``'s dtype and device.

    Along axis ``a``: ``grid[2 - a] = 2 (x_a - origin_a) / (spacing_a (size_a - 1)) - 1``; a grid axis of size 1
    has one voxel, mapped to 0 rather than divided by zero."""
    size = torch.as_tensor(list(shape), dtype=spacing.dtype, device=spacing.device)
    scale = torch.where(size > 1, 2.0 / ((size - 1).clamp(min=1) * spacing), torch.zeros_like(spacing))
    offset = torch.where(size > 1, -origin * scale - 1.0, torch.zeros_like(origin))
    return torch.diag(scale).flip(-1), offset.flip(-1)


def unravel(flat: Tensor, shape: Sequence[int]) -> Tensor:
    """``(n, 3)`` voxel indices (C order) of flat indices ``(n,)`` into a ``(D, H, W)`` grid (as
    ``torch.unravel_index``, whose first call imports torch's symbolic shapes: a second in every process)."""
    _, h, w = shape
    return torch.stack([flat // (h * w), flat // w % h, flat % w], dim=-1)


def scatter_to_grid(values: Tensor, flat: Tensor, shape: Sequence[int]) -> Tensor:
    """The ``(D, H, W)`` grid holding ``values`` ``(P,)`` at the flat indices ``flat`` ``(P,)`` (C order, as
    :func:`voxel_centres` gives them) and 0 elsewhere, in ``values``' dtype: the object voxels' labels as a label
    grid."""
    grid = values.new_zeros(int(shape[0]) * int(shape[1]) * int(shape[2]))
    grid[flat] = values
    return grid.reshape(tuple(int(n) for n in shape))


def voxel_centres(mask: Tensor, spacing: Tensor, origin: Tensor) -> tuple[Tensor, Tensor]:
    """World points of the voxels set in ``mask``.

    Args:
        mask: ``(D, H, W)`` bool.
        spacing: ``(3,)``.
        origin: ``(3,)``.

    Returns:
        ``points`` ``(P, 3)`` in ``spacing``'s dtype, and ``flat`` ``(P,)`` long indices into ``mask.flatten()``,
        both in C order.
    """
    flat = torch.nonzero(mask.flatten(), as_tuple=False).squeeze(1)
    index = unravel(flat, mask.shape).to(spacing.dtype)
    return world_from_voxel(index, spacing, origin), flat


def recentre(rotation: Tensor, translation: Tensor, centre: Tensor) -> Tensor:
    """The translation of the motion ``x' = R x + t`` for points measured from ``centre`` (``y = x - centre``):
    ``y' = R y + (t - centre + R centre)``.

    ``recentre(R, t, origin)`` takes a world pose into the fit's internal frame, ``recentre(R, tau, -origin)`` back.

    Args:
        rotation: ``(..., 3, 3)``; translation: ``(..., 3)``; centre: ``(3,)``.

    Returns:
        ``(..., 3)`` the translation; the rotation is the same in both frames.
    """
    return translation - centre + rotation @ centre
