"""The kinematic structure of a fit: which parts touch, how they are joined, and forward kinematics.

For two parts ``i`` (parent) and ``j`` (child) with poses :math:`F_i(t), F_j(t)` (``frame_from_ref``), the child's
motion relative to the parent, written in the reference frame (frame 0), is
:math:`X_t = F_i(t)^{-1} F_j(t)`, :math:`X_0 = I`: it maps a frame-0 point of the child to where the parent's
frame-0 coordinates see it at frame ``t``. Joint models, fitted to :math:`X_t = (R_t, \tau_t)` over all frames:

* **rigid** -- :math:`X_t = I` (the two are probably one part);
* **slider** -- :math:`X_t = (I, s_t d)`: translation along one axis ``d``; least squares on the child's points:
  ``d`` is the principal direction of their mean displacements :math:`m_t` and :math:`s_t = d \\cdot m_t`;
* **hinge** -- rotations about one axis ``a`` through a point ``p``: :math:`X_t x = p + \\mathrm{Rot}(a, \theta_t)(x - p)`;
  ``a`` is the principal direction of the rotation vectors, ``p`` the least-squares fixed point closest to the
  contact between the parts;
* **ball** -- the measured rotations about one fixed point ``p``:
  :math:`\\min_p \\sum_t \\|(R_t - I) p + \tau_t\\|^2` (the functional joint centre of biomechanics). The
  rotations are kept, not refitted: the test is whether they turn about one point. Refitting them too (three free
  rotations a frame) would fit every noisy or mixed pair best and take real hinges for balls (measured on the
  robot scenes: carved panda 5 -> 3 of 9 types right); so a hinge, which refits its angles about one axis, can
  fit better than a ball.

Each model's residual is the RMS distance, in voxels of the smallest spacing, between the child's frame-0 voxels
moved by :math:`X_t` and by the model, over frames. The chosen type is the one with the fewest degrees of freedom (rigid 0, slider 1,
hinge 1, ball 3) whose residual is within ``tolerance`` voxels of the best model's, the better fitting of equals
(slider or hinge): what segmentation errors add to the residuals, they add to every model alike, so the
comparison is relative.

The tree these joints form, and forward kinematics on it: :mod:`artiseg.kinematics.tree`.
"""

from __future__ import annotations

import dataclasses
import logging

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_axis_angle
from torch import Tensor

from ..checks import check_number, check_rigid
from ..config.export import JointType
from ..core.grid import voxel_centres
from ..core.mrf import grid_neighbour_counts
from ..core.poses import to_matrix, transform_points, unwrap_angles
from ..core.robust import lbfgs_minimise
from ..errors import InputError

log = logging.getLogger("artiseg")

__all__ = [
    "check_motions",
    "check_tolerance",
    "contact_points",
    "JointType",
    "joint_motion",
    "Joint",
    "relative_motion",
    "fit_joint",
]


_DOF = {JointType.RIGID: 0, JointType.SLIDER: 1, JointType.HINGE: 1, JointType.BALL: 3}


def joint_motion(
    kind: JointType, value: Tensor, axis: Tensor | None = None, point: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """The relative motion ``X(q) = (R, t)`` of a joint for joint values ``q``.

    - rigid: ``R = I``, ``t = 0``;
    - slider: ``R = I``, ``t = q a`` (``q`` a length along the unit ``axis`` ``a``);
    - hinge: ``R = exp(q [a]_x)`` (``q`` an angle about the unit ``axis``), ``t = p - R p`` (it fixes ``point`` p);
    - ball: ``R = exp([q]_x)`` (``q`` ``(..., 3)`` an axis-angle vector), ``t = p - R p``.

    Args:
        kind: the joint's type.
        value: ``(...,)`` joint values (``(..., 3)`` for a ball joint).
        axis: ``(3,)`` unit axis (slider, hinge); point: ``(3,)`` fixed point (hinge, ball).

    Returns:
        Rotations ``(..., 3, 3)`` and translations ``(..., 3)``, in ``value``'s dtype and device.
    """
    batch = value.shape[:-1] if kind is JointType.BALL else value.shape
    if kind in (JointType.RIGID, JointType.SLIDER):
        eye = torch.eye(3, dtype=value.dtype, device=value.device).expand(*batch, 3, 3)
        if kind is JointType.RIGID:
            return eye, value.new_zeros(*batch, 3)
        return eye, value[..., None] * axis
    vec = value[..., None] * axis if kind is JointType.HINGE else value
    rot = axis_angle_to_rotation_matrix(vec.reshape(-1, 3)).reshape(*batch, 3, 3)
    return rot, point - rot @ point


@dataclasses.dataclass
class Joint:
    """A fitted joint between a parent and a child part (1-based part labels).

    Attributes:
        parent, child: part labels.
        type: the chosen :class:`JointType`.
        residuals: RMS misfit in voxels of every model, by type name.
        point: ``(3,)`` world point of the joint in frame 0 (hinge: on the axis; ball: the centre; others: the
            contact centroid).
        axis: ``(3,)`` unit axis (hinge: rotation axis; slider: direction), zeros otherwise.
        values: ``(T,)`` joint value per frame (hinge: angle in radians about ``axis``; slider: displacement in
            world units), or ``(T, 3)`` rotation vectors for a ball joint, zeros for rigid.
        contact: number of voxels of either part that touch the other part in frame 0 (26-neighbours).
    """

    parent: int
    child: int
    type: JointType
    residuals: dict[str, float]
    point: Tensor
    axis: Tensor
    values: Tensor
    contact: int

    def transform(self, value: Tensor) -> Tensor:
        """The relative motion ``X`` ``(..., 4, 4)`` of the child in the parent's frame-0 coordinates for joint
        values ``(...,)`` (``(..., 3)`` for a ball joint)."""
        value = torch.as_tensor(value, dtype=torch.float64)
        return to_matrix(*joint_motion(self.type, value, self.axis.double(), self.point.double()))


def relative_motion(poses: Tensor, parent: int, child: int) -> Tensor:
    """``(T, 4, 4)``: :math:`X_t = F_{parent}(t)^{-1} F_{child}(t)` for 1-based part labels."""
    p = poses[:, parent - 1].double()
    c = poses[:, child - 1].double()
    return torch.linalg.inv(p) @ c


def _principal(vectors: Tensor) -> Tensor:
    """Unit principal direction ``(3,)`` of ``(N, 3)`` vectors (sign: along their sum)."""
    _, _, vh = torch.linalg.svd(vectors, full_matrices=False)
    d = vh[0]
    return d if float(d @ vectors.sum(0)) >= 0 else -d


def _rms(a: Tensor, b: Tensor, spacing: Tensor) -> float:
    """RMS distance of two point sets in voxels of the smallest spacing (the unit of every length in artiseg): the
    models are least squares in world units, so each is optimal in the measure it is judged by."""
    if a.shape != b.shape:  # pragma: no cover - a broadcast here would mix frames
        raise ValueError(f"internal: point sets {tuple(a.shape)} and {tuple(b.shape)} differ")
    return float((a - b).pow(2).sum(-1).mean().sqrt()) / float(spacing.min())


def check_motions(poses: Tensor) -> None:
    check_rigid(poses, "poses", tol=1e-3, row_tol=1e-6, hint=": there is no relative motion to fit a joint to; check "
                "the fit (result.diagnostics) or the file they came from")  # fmt: skip


def check_tolerance(tolerance: float) -> None:
    check_number(tolerance, "the joint tolerance", low=0.0, unit="voxels")


def contact_points(labels: Tensor, a: int, b: int, spacing: Tensor, origin: Tensor) -> Tensor:
    """World points ``(N, 3)`` of the voxels of ``a`` and ``b`` that touch the other part."""
    out = []
    for me, other in ((a, b), (b, a)):
        near = grid_neighbour_counts((labels == other)[None])[0] > 0
        pts, _ = voxel_centres((labels == me) & near, spacing, origin)
        out.append(pts)
    return torch.cat(out)


def fit_joint(
    poses: Tensor,
    labels: Tensor,
    parent: int,
    child: int,
    spacing: Tensor,
    origin: Tensor,
    *,
    tolerance: float = 0.5,
    prefer: JointType | str | None = None,
) -> Joint:
    """Fit every joint model between two parts and choose one (see the module docstring).

    Args:
        poses: ``(T, R, 4, 4)``; labels: ``(D, H, W)`` of frame 0; parent, child: part labels.
        spacing, origin: ``(3,)`` of the grid.
        tolerance: voxels by which a simpler model may fit worse than the best one and still be chosen.
        prefer: force this joint type (its residual is still reported; a warning is logged if it fits badly).

    Raises:
        InputError: a part without voxels, or labels out of range.
    """
    check_tolerance(tolerance)
    check_motions(poses)
    spacing, origin = spacing.double().cpu(), origin.double().cpu()
    pts, _ = voxel_centres(labels.cpu() == child, spacing, origin)
    if len(pts) == 0:
        raise InputError(f"part {child} has no voxels in frame 0; there is no joint to fit")
    if int((labels == parent).sum()) == 0:
        raise InputError(f"part {parent} has no voxels in frame 0; there is no joint to fit")
    x = relative_motion(poses.cpu(), parent, child)  # (T, 4, 4)
    rot, tau = x[:, :3, :3], x[:, :3, 3]
    moved = transform_points(rot, tau, pts)  # (T, P, 3)
    both = contact_points(labels.cpu(), parent, child, spacing, origin)
    centre = both.mean(0) if len(both) else pts.mean(0)
    t = x.shape[0]
    zeros = torch.zeros(3, dtype=torch.float64)
    res: dict[JointType, tuple[float, Tensor, Tensor, Tensor]] = {}
    # rigid
    res[JointType.RIGID] = (
        _rms(moved, pts.expand_as(moved), spacing),
        centre,
        zeros,
        torch.zeros(t, dtype=torch.float64),
    )
    # slider: least squares on the child's points, whose mean displacement m_t is what a translation can match:
    # s_t = d . m_t, and d the principal direction of the m_t
    shift = (moved - pts).mean(1)  # (T, 3)
    d = _principal(shift) if float(shift.norm()) > 0 else torch.tensor([1.0, 0, 0], dtype=torch.float64)
    s = shift @ d
    res[JointType.SLIDER] = (_rms(moved, pts + s[:, None, None] * d, spacing), centre, d, s)
    # ball: least-squares fixed point (R_t - I) p = -tau_t, regularised towards the contact centre
    a_mat = (rot - torch.eye(3, dtype=torch.float64)).reshape(-1, 3)
    b_vec = -tau.reshape(-1)
    lam = 1e-6 * max(float((a_mat**2).sum()), 1e-12)
    p_ball = torch.linalg.solve(
        a_mat.T @ a_mat + lam * torch.eye(3, dtype=torch.float64), a_mat.T @ b_vec + lam * centre
    )
    ball_model = transform_points(rot, p_ball - rot @ p_ball, pts)
    vec = rotation_matrix_to_axis_angle(rot)
    res[JointType.BALL] = (_rms(moved, ball_model, spacing), p_ball, zeros, vec)
    # hinge: one axis for all rotations, angles about it, point on the axis nearest the contact
    axis = _principal(vec) if float(vec.norm()) > 0 else torch.tensor([1.0, 0, 0], dtype=torch.float64)
    theta = unwrap_angles(vec @ axis)  # continuous through +-pi: a turn past half a circle keeps counting
    r_h = axis_angle_to_rotation_matrix(theta[:, None] * axis)
    a_h = (r_h - torch.eye(3, dtype=torch.float64)).reshape(-1, 3)
    # The fixed point is defined up to the axis: solve with a strong pull of its axial coordinate to the contact.
    proj = torch.outer(axis, axis)
    scale = max(float((a_h**2).sum()), 1e-12)
    p_h = torch.linalg.solve(a_h.T @ a_h + scale * proj + 1e-9 * scale * torch.eye(3, dtype=torch.float64),
                             a_h.T @ b_vec + scale * proj @ centre)  # fmt: skip
    axis, p_h, theta = _refine_hinge(moved, pts, axis, p_h, theta, centre)
    r_h = axis_angle_to_rotation_matrix(theta[:, None] * axis)
    hinge_model = transform_points(r_h, p_h - r_h @ p_h, pts)
    res[JointType.HINGE] = (_rms(moved, hinge_model, spacing), p_h, axis, theta)

    if prefer is not None:
        try:
            chosen = JointType(prefer)
        except ValueError:
            valid = ", ".join(repr(k.value) for k in JointType)
            raise InputError(f"unknown joint type {prefer!r}; choose one of {valid}") from None
        best = min(res, key=lambda k: (res[k][0], _DOF[k]))
        if res[chosen][0] > res[best][0] + tolerance:
            log.warning(
                "a %s joint between parts %d and %d does not fit: residual %.2f voxel, more than %.2f above the best, %s (%.2f)",
                chosen.value, parent, child, res[chosen][0], tolerance, best.value, res[best][0],
            )  # fmt: skip
    else:
        floor = min(v[0] for v in res.values()) + tolerance
        chosen = min((k for k in res if res[k][0] <= floor), key=lambda k: (_DOF[k], res[k][0]))
    _, point, direction, values = res[chosen]
    return Joint(
        parent=parent, child=child, type=chosen, residuals={k.value: v[0] for k, v in res.items()},
        point=point, axis=direction, values=values, contact=len(both),
    )  # fmt: skip


def _refine_hinge(
    moved: Tensor, pts: Tensor, axis: Tensor, point: Tensor, theta: Tensor, centre: Tensor, iterations: int = 30
) -> tuple[Tensor, Tensor, Tensor]:
    """Least squares of the hinge model on the child's points (LBFGS from the closed-form start): axis ``(3,)``
    (unit), a point ``(3,)`` on it (the one nearest ``centre``) and the angles ``(T,)``."""
    a = axis.clone().requires_grad_(True)
    p = point.clone().requires_grad_(True)
    th = theta.clone().requires_grad_(True)
    idx = torch.randperm(len(pts), generator=torch.Generator().manual_seed(0))[:2000]
    goal = moved[:, idx]
    src = pts[idx]

    def misfit() -> Tensor:
        model = transform_points(*joint_motion(JointType.HINGE, th, a / a.norm(), p), src)
        return ((model - goal) ** 2).sum(-1).mean()

    lbfgs_minimise([a, p, th], misfit, iterations=iterations)
    with torch.no_grad():
        unit = a / a.norm()
        if float(unit @ axis) < 0:
            unit, th = -unit, -th
        off = p - centre
        p = centre + off - (off @ unit) * unit  # the point on the axis nearest the contact
    return unit.detach(), p.detach(), th.detach()
