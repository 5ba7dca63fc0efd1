"""Rigid motions of the parts: SE(3) as rotation matrices and translations.

A pose batch is a pair ``rotation (..., 3, 3)``, ``translation (..., 3)`` for ``frame_from_ref``
(see :mod:`artiseg.core.grid`): ``x_t = rotation @ x_0 + translation``. Updates are small twists applied on the
left about a pivot ``c`` (the centre of the moving points), which keeps rotation and translation well
conditioned: ``x' = exp(omega) (x - c) + c + v``. The exponential map is :func:`rotation_from_axis_angle`
(Rodrigues' formula, the same rotations as kornia's ``axis_angle_to_rotation_matrix`` in a tenth of its operations:
the pose solvers apply it once per step to batches as small as one part of one frame).

:class:`PoseField` is the one ``nn.Module`` that owns pose parameters (for the Adam / LBFGS M-step).
"""

from __future__ import annotations

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from torch import Tensor, nn

__all__ = [
    "identity_poses",
    "transform_points",
    "apply_twist",
    "rotation_from_axis_angle",
    "reorthonormalize",
    "nearest_rotations",
    "to_matrix",
    "from_matrix",
    "interpolate_poses",
    "neighbour_poses",
    "unwrap_angles",
    "PoseField",
]


def identity_poses(frames: int, parts: int, *, like: Tensor) -> tuple[Tensor, Tensor]:
    """Identity poses: rotation ``(T, R, 3, 3)`` and translation ``(T, R, 3)`` on ``like``'s device/dtype."""
    rot = torch.eye(3, dtype=like.dtype, device=like.device).expand(frames, parts, 3, 3).clone()
    return rot, like.new_zeros(frames, parts, 3)


def transform_points(rotation: Tensor, translation: Tensor, points: Tensor) -> Tensor:
    """Apply poses to points.

    Args:
        rotation: ``(..., 3, 3)``.
        translation: ``(..., 3)``.
        points: ``(..., P, 3)``, broadcast against the pose batch.

    Returns:
        ``(..., P, 3)``: ``rotation @ p + translation`` for every point.
    """
    return torch.matmul(points, rotation.transpose(-1, -2)) + translation.unsqueeze(-2)


def apply_twist(rotation: Tensor, translation: Tensor, twist: Tensor, pivot: Tensor) -> tuple[Tensor, Tensor]:
    """Left-multiply poses by a small motion about ``pivot``.

    Args:
        rotation: ``(..., 3, 3)``; translation: ``(..., 3)``.
        twist: ``(..., 6)``: axis-angle ``omega`` then translation ``v``.
        pivot: ``(..., 3)`` world point the rotation turns about.

    Returns:
        The new ``rotation``, ``translation`` so that ``x' = exp(omega) (x - c) + c + v`` for ``x`` the old image.
    """
    rot = rotation_from_axis_angle(twist[..., :3])
    new_rot = rot @ rotation
    new_trans = (rot @ (translation - pivot).unsqueeze(-1)).squeeze(-1) + pivot + twist[..., 3:]
    return new_rot, new_trans


def rotation_from_axis_angle(axis_angle: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` of axis-angle vectors ``(..., 3)`` (the unit axis times the angle in
    radians): Rodrigues' formula ``R = (1 - b theta^2) I + a [w]x + b w w^T``, ``a = sin(theta) / theta``,
    ``b = (1 - cos(theta)) / theta^2``.

    Both coefficients are taken from the half angle, ``a = sinc(h) cos(h)`` and ``b = sinc(h)^2 / 2`` with
    ``h = theta / 2``, which float32 rounds to a few eps where ``1 - cos(theta)`` would lose most of its digits, and
    below ``theta = 1e-3`` from their series to ``theta^2`` (error ``theta^4 / 120``). Differentiable, at 0 too."""
    theta2 = (axis_angle * axis_angle).sum(-1)
    small = theta2 < 1e-6
    half = 0.5 * theta2.clamp(min=1e-6).sqrt()  # the series branch reads none of it: no sqrt at 0 in the backward
    sinc = torch.sin(half) / half
    a = torch.where(small, 1.0 - theta2 / 6.0, sinc * torch.cos(half))[..., None, None]
    b = torch.where(small, 0.5 - theta2 / 24.0, 0.5 * sinc * sinc)[..., None, None]
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    cross = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).unflatten(-1, (3, 3))
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    return (
        (1.0 - b * theta2[..., None, None]) * eye
        + a * cross
        + b * (axis_angle.unsqueeze(-1) * axis_angle.unsqueeze(-2))
    )


def reorthonormalize(rotation: Tensor) -> Tensor:
    """``(..., 3, 3)``: one Newton step towards the nearest rotations, ``R (3 I - R^T R) / 2``, which squares the
    error of a nearly orthonormal ``R`` (cheap and differentiable; the SVD projection is exact but costlier).

    A fit composes thousands of small float32 updates: left alone (with kornia's exponential map, whose small-angle
    branch was first order then), the 64^3 arm's hand drifted 4e-4 off orthonormal over 201 frames; the M-step applies this step to its
    start, which holds the drift at float32 rounding."""
    gram = rotation.transpose(-1, -2) @ rotation
    eye = torch.eye(3, dtype=rotation.dtype, device=rotation.device)
    return rotation @ (1.5 * eye - 0.5 * gram)


def nearest_rotations(rotation: Tensor) -> Tensor:
    """``(..., 3, 3)``: the rotations nearest the matrices (SVD, Frobenius norm), exact to their dtype; a fit uses
    it in float64 on its float32 rotations (which :func:`reorthonormalize` keeps at float32 rounding), so a
    result file holds exact rotations."""
    u, _, vh = torch.linalg.svd(rotation)
    fix = torch.ones_like(rotation[..., 0])
    fix[..., 2] = torch.linalg.det(u @ vh)
    return (u * fix[..., None, :]) @ vh


def to_matrix(rotation: Tensor, translation: Tensor) -> Tensor:
    """Pack ``(..., 3, 3)`` and ``(..., 3)`` into homogeneous ``(..., 4, 4)``."""
    out = torch.zeros(rotation.shape[:-2] + (4, 4), dtype=rotation.dtype, device=rotation.device)
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1
    return out


def from_matrix(matrix: Tensor) -> tuple[Tensor, Tensor]:
    """Split homogeneous ``(..., 4, 4)`` into rotation ``(..., 3, 3)`` and translation ``(..., 3)``."""
    return matrix[..., :3, :3].clone(), matrix[..., :3, 3].clone()


def interpolate_poses(
    known: Tensor, rotation: Tensor, translation: Tensor, frames: int, *, centre: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Fill in poses between known frames (used to warm-start frames that were not tracked).

    Args:
        known: ``(N,)`` increasing frame indices, the first 0 and the last ``frames - 1``.
        rotation: ``(N, R, 3, 3)`` and translation ``(N, R, 3)`` at those frames.
        frames: T.
        centre: optional ``(R, 3)`` frame-0 point of each part (its centroid) that moves on a straight line
            between known frames; default the world origin (the translations interpolated linearly). A part far
            from the origin that turns by a large angle between known frames strays from its path about the origin.

    Returns:
        ``(T, R, 3, 3)`` and ``(T, R, 3)``: rotations interpolated along the geodesic (axis-angle of the
        relative rotation), ``R c + t`` linearly.
    """
    from kornia.geometry.conversions import rotation_matrix_to_axis_angle

    t = torch.arange(frames, device=known.device)
    hi = torch.searchsorted(known, t, right=False).clamp(1, len(known) - 1)
    lo = hi - 1
    w = ((t - known[lo]).to(rotation.dtype) / (known[hi] - known[lo]).to(rotation.dtype)).clamp(0, 1)
    r0, r1 = rotation[lo], rotation[hi]
    rel = r1 @ r0.transpose(-1, -2)
    aa = rotation_matrix_to_axis_angle(rel.reshape(-1, 3, 3)).reshape(rel.shape[:-2] + (3,))
    step = axis_angle_to_rotation_matrix((aa * w[:, None, None]).reshape(-1, 3)).reshape(rel.shape)
    rot = step @ r0
    c = rotation.new_zeros(rotation.shape[1], 3) if centre is None else centre.to(rotation)
    x0 = (r0 @ c.unsqueeze(-1)).squeeze(-1) + translation[lo]  # (T, R, 3): where the centre is at each end
    x1 = (r1 @ c.unsqueeze(-1)).squeeze(-1) + translation[hi]
    x = x0 + (x1 - x0) * w[:, None, None]
    return rot, x - (rot @ c.unsqueeze(-1)).squeeze(-1)


def neighbour_poses(known: Tensor, rotation: Tensor, translation: Tensor, frames: int) -> tuple[Tensor, Tensor]:
    """The poses of the known frames on either side of every frame: ``(2, T, R, 3, 3)`` and ``(2, T, R, 3)``,
    the one before (at or before) first, then the one after (at or after). Arguments as :func:`interpolate_poses`."""
    t = torch.arange(frames, device=known.device)
    after = torch.searchsorted(known, t, right=False).clamp(0, len(known) - 1)
    before = torch.searchsorted(known, t, right=True).clamp(1, len(known)) - 1
    return torch.stack([rotation[before], rotation[after]]), torch.stack([translation[before], translation[after]])


def unwrap_angles(angles: Tensor) -> Tensor:
    """Angles ``(T, ...)`` in radians made continuous over the frames (dim 0): a step of more than pi is taken the
    short way round, so a turn past half a circle keeps counting instead of jumping by 2 pi."""
    if angles.shape[0] < 2:
        return angles.clone()
    step = torch.diff(angles, dim=0)
    wrapped = torch.remainder(step + torch.pi, 2 * torch.pi) - torch.pi
    return torch.cat([angles[:1], angles[:1] + torch.cumsum(wrapped, dim=0)])


class PoseField(nn.Module):
    """Poses ``(T, R)`` as a fixed base times learnable twists, for gradient-based M-steps.

    The twist ``xi = (omega, v / scale)`` of each (frame, part) is an ``nn.Parameter`` ``(T, R, 6)`` initialised
    at zero; :meth:`forward` returns the current rotation and translation. Dividing translations by ``scale``
    (the object's radius) gives rotation and translation steps the same effect on points.

    Shape:
        - rotation: ``(T, R, 3, 3)``, translation: ``(T, R, 3)``, pivot: ``(T, R, 3)``.
    """

    def __init__(self, rotation: Tensor, translation: Tensor, pivot: Tensor, scale: float) -> None:
        super().__init__()
        self.register_buffer("base_rotation", rotation.detach().clone())
        self.register_buffer("base_translation", translation.detach().clone())
        self.register_buffer("pivot", pivot.detach().clone())
        self.scale = float(scale)
        self.twist = nn.Parameter(rotation.new_zeros(rotation.shape[:-2] + (6,)))

    def forward(self) -> tuple[Tensor, Tensor]:
        twist = torch.cat([self.twist[..., :3], self.twist[..., 3:] * self.scale], dim=-1)
        return apply_twist(self.base_rotation, self.base_translation, twist, self.pivot)
