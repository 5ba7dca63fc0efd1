r"""The kinematic structure of a fit: which parts touch, how they are joined, and forward kinematics.

For two parts ``i`` (parent) and ``j`` (child) with poses :math:`F_i(t), F_j(t)` (``frame_from_ref``), the child's
motion relative to the parent, written in the reference frame (frame 0), is
:math:`X_t = F_i(t)^{-1} F_j(t)`, :math:`X_0 = I`: it maps a frame-0 point of the child to where the parent's
frame-0 coordinates see it at frame ``t``. Joint models, fitted to :math:`X_t = (R_t, \tau_t)` over all frames:

* **rigid** -- :math:`X_t = I` (the two are probably one part);
* **slider** -- :math:`X_t = (I, s_t d)`: translation along one axis ``d``; least squares on the child's points:
  ``d`` is the principal direction of their mean displacements :math:`m_t` and :math:`s_t = d \cdot m_t`;
* **hinge** -- rotations about one axis ``a`` through a point ``p``: :math:`X_t x = p + \mathrm{Rot}(a, \theta_t)(x - p)`;
  ``a`` is the principal direction of the rotation vectors, ``p`` the least-squares fixed point closest to the
  contact between the parts;
* **ball** -- the measured rotations about one fixed point ``p``:
  :math:`\min_p \sum_t \|(R_t - I) p + \tau_t\|^2` (the functional joint centre of biomechanics). The
  rotations are kept, not refitted: the test is whether they turn about one point. Refitting them too (three free
  rotations a frame) would fit every noisy or mixed pair best and take real hinges for balls (measured on the
  robot scenes: carved panda 5 -> 3 of 9 types right); so a hinge, which refits its angles about one axis, can
  fit better than a ball.

Each model's residual is the RMS distance, in voxels of the smallest spacing, between the child's frame-0 voxels
moved by :math:`X_t` and by the model, over frames. The chosen type is the one with the fewest degrees of freedom (rigid 0, slider 1,
hinge 1, ball 3) whose residual is within ``tolerance`` voxels of the best model's, the better fitting of equals
(slider or hinge): what segmentation errors add to the residuals, they add to every model alike, so the
comparison is relative.
"""

from __future__ import annotations

import dataclasses
import enum
import logging

import torch
import trimesh
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_axis_angle
from scipy import ndimage
from torch import Tensor

from ..checks import check_number, check_rigid
from ..core.grid import voxel_centres
from ..core.mrf import grid_neighbour_counts
from ..core.poses import to_matrix, transform_points, unwrap_angles
from ..core.robust import lbfgs_minimise
from ..core.warp import move_labels
from ..errors import InputError

log = logging.getLogger("artiseg")

__all__ = [
    "JointType",
    "joint_motion",
    "Joint",
    "KinematicTree",
    "contacts",
    "relative_motion",
    "fit_joint",
    "check_tree_options",
    "default_root",
    "kinematic_tree",
    "pose_parts",
    "PosedModel",
    "repose",
]


class JointType(str, enum.Enum):
    """How two touching parts are joined."""

    RIGID = "rigid"
    SLIDER = "slider"
    HINGE = "hinge"
    BALL = "ball"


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


@dataclasses.dataclass
class KinematicTree:
    """The parts as a tree: ``root`` (a part label) and one :class:`Joint` per edge, parents before children."""

    root: int
    joints: list[Joint]
    root_poses: Tensor  #: ``(T, 4, 4)`` the root part's poses

    def parent_of(self, part: int) -> int | None:
        for j in self.joints:
            if j.child == part:
                return j.parent
        return None


def contacts(labels: Tensor) -> dict[tuple[int, int], int]:
    """Touching part pairs ``(i, j)``, ``i < j``, with the number of 26-neighbour voxel pairs between them."""
    labels = labels.cpu()
    parts = int(labels.max())
    onehot = torch.stack([(labels == i + 1) for i in range(parts)])
    counts = grid_neighbour_counts(onehot)
    out = {}
    for i in range(parts):
        for j in range(i + 1, parts):
            n = int((counts[j] * onehot[i]).sum())
            if n:
                out[(i + 1, j + 1)] = n
    return out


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


def _check_motions(poses: Tensor) -> None:
    check_rigid(poses, "poses", tol=1e-3, row_tol=1e-6, hint=": there is no relative motion to fit a joint to; check "
                "the fit (result.diagnostics) or the file they came from")  # fmt: skip


def _check_tolerance(tolerance: float) -> None:
    check_number(tolerance, "the joint tolerance", low=0.0, unit="voxels")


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
    _check_tolerance(tolerance)
    _check_motions(poses)
    spacing, origin = spacing.double().cpu(), origin.double().cpu()
    pts, _ = voxel_centres(labels.cpu() == child, spacing, origin)
    if len(pts) == 0:
        raise InputError(f"part {child} has no voxels in frame 0; there is no joint to fit")
    if int((labels == parent).sum()) == 0:
        raise InputError(f"part {parent} has no voxels in frame 0; there is no joint to fit")
    x = relative_motion(poses.cpu(), parent, child)  # (T, 4, 4)
    rot, tau = x[:, :3, :3], x[:, :3, 3]
    moved = transform_points(rot, tau, pts)  # (T, P, 3)
    both = _contact_points(labels.cpu(), parent, child, spacing, origin)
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


def _contact_points(labels: Tensor, a: int, b: int, spacing: Tensor, origin: Tensor) -> Tensor:
    """World points ``(N, 3)`` of the voxels of ``a`` and ``b`` that touch the other part."""
    out = []
    for me, other in ((a, b), (b, a)):
        near = grid_neighbour_counts((labels == other)[None])[0] > 0
        pts, _ = voxel_centres((labels == me) & near, spacing, origin)
        out.append(pts)
    return torch.cat(out)


def _nearest_pair(labels: Tensor, inside: set[int], parts: int, spacing: Tensor) -> tuple[int, int, float]:
    """The part in ``inside`` and the part outside it whose voxels come closest: ``(parent, child, gap in voxels)``
    (one distance transform per part of ``inside``)."""
    lab = labels.cpu().numpy()
    sp = spacing.double().cpu().numpy()
    outside = sorted(set(range(1, parts + 1)) - inside)
    for i in [*outside, *inside]:
        if not (lab == i).any():
            raise InputError(f"part {i} has no voxels in frame 0; there is no joint to fit")
    best = (0, 0, float("inf"))
    for par in sorted(inside):
        dist = ndimage.distance_transform_edt(lab != par, sampling=sp) / float(sp.min())
        for chi in outside:
            d = float(dist[lab == chi].min())
            if d < best[2]:
                best = (par, chi, d)
    return best


def check_tree_options(parts: int, root: int, prefer: dict[int, JointType | str] | None) -> None:
    """Refuse a root or forced joint types that name no part of a model of ``parts`` parts, or the root.

    Raises:
        InputError: saying which part and what the parts are.
    """
    bad = sorted(k for k in (prefer or {}) if not 1 <= int(k) <= parts)
    if bad:
        raise InputError(f"joint type requested for part(s) {bad}, but the parts are 1..{parts}")
    if not 1 <= root <= parts:
        raise InputError(f"root part {root} does not exist: the parts are 1..{parts}")
    if root in (prefer or {}):
        raise InputError(f"part {root} is the root: it has no joint to a parent to give a type; choose another root")


def default_root(labels: Tensor, parts: int) -> int:
    """The root :func:`kinematic_tree` takes when given none: the part with the most voxels."""
    return int(torch.bincount(labels.flatten().long().cpu(), minlength=parts + 1)[1 : parts + 1].argmax()) + 1


_TIE = 0.05  # kinematic_tree: joints whose residuals differ by less than this (voxels RMS) fit alike


@torch.inference_mode(False)  # the hinge refinement differentiates
def kinematic_tree(
    poses: Tensor, labels: Tensor, spacing: Tensor, origin: Tensor, *, root: int | None = None, tolerance: float = 0.5,
    prefer: dict[int, JointType | str] | None = None, misfit: float = 1.0,
) -> KinematicTree:  # fmt: skip
    """A spanning tree over the touching parts, best-fitting joints first (Prim's algorithm).

    The root is ``root`` or the part with the most voxels. Each part outside the tree that touches it picks its
    parent among the tree's parts it touches: the best-fitting joint (the chosen model's residual), where joints
    within 0.05 voxel of that part's best one count as fitting alike, and of those the one with less relative
    motion wins (the child's rigid residual), then the larger contact. A motion relative to a sibling or a
    grandparent composes several joints: a gripper's finger slides 4 cm against the hand and 8 cm against the
    other finger, which it touches over a wider face. Each step adds the part whose picked joint fits best. A
    part that touches none of the tree is joined to the part whose voxels come nearest, with a warning.
    ``prefer`` forces the type of the joint that ends in a part (``{child: "hinge"}``); a forced type that does
    not fit within ``tolerance`` is kept, with a warning. A joint whose best model still misfits by more than
    ``misfit`` voxels RMS is kept too, with a warning: its two parts do not move as two rigid links joined by one
    of the models (a part that mixes links, most often).
    """
    poses, labels, spacing, origin = poses.cpu(), labels.cpu(), spacing.cpu(), origin.cpu()
    _check_motions(poses)
    _check_tolerance(tolerance)
    check_number(misfit, "misfit", low=0.0, unit="voxels")
    parts = int(poses.shape[1])
    if labels.numel() and int(labels.max()) > parts:
        raise InputError(f"labels hold part {int(labels.max())} but the poses only {parts} parts; give the poses "
                         "and labels of one fit")  # fmt: skip
    prefer = dict(prefer or {})
    root = default_root(labels, parts) if root is None else root
    check_tree_options(parts, root, prefer)
    touch = contacts(labels)
    fitted: dict[tuple[int, int], Joint] = {}
    tree: list[Joint] = []
    inside = {root}
    while len(inside) < parts:
        candidates = []
        for (i, j), n in touch.items():
            if (i in inside) == (j in inside):
                continue
            par, chi = (i, j) if i in inside else (j, i)
            if (par, chi) not in fitted:
                fitted[(par, chi)] = fit_joint(
                    poses, labels, par, chi, spacing, origin, tolerance=tolerance, prefer=prefer.get(chi)
                )
            candidates.append((fitted[(par, chi)], n))
        best = None
        for child in sorted({j.child for j, _ in candidates}):
            own = [(j, n) for j, n in candidates if j.child == child]
            low = min(j.residuals[j.type.value] for j, _ in own) + _TIE
            joint = min(((j, n) for j, n in own if j.residuals[j.type.value] <= low),
                        key=lambda c: (c[0].residuals[JointType.RIGID.value], -c[1]))[0]  # fmt: skip
            if best is None or joint.residuals[joint.type.value] < best.residuals[best.type.value]:
                best = joint
        if best is None:  # the rest touches nothing in the tree: join the nearest part to it, and say so
            par, chi, gap = _nearest_pair(labels, inside, parts, spacing)
            log.warning("part %d touches none of parts %s in frame 0 (nearest voxels %.1f voxel apart); joined to part %d",
                        chi, sorted(inside), gap, par)  # fmt: skip
            best = fit_joint(poses, labels, par, chi, spacing, origin, tolerance=tolerance, prefer=prefer.get(chi))
        tree.append(best)
        inside.add(best.child)
    if poses.shape[0] < 2:
        if tree:
            log.warning("one frame: there is no motion to tell the joints by, so every joint not forced is rigid")
    else:
        _warn_misfits(tree, misfit, prefer)
    return KinematicTree(root=root, joints=tree, root_poses=poses[:, root - 1].double().cpu())


def _warn_misfits(tree: list[Joint], misfit: float, prefer: dict[int, JointType | str]) -> None:
    """Warn of the joints no model fits within ``misfit`` voxels, and of rigid ones that were not forced."""
    for j in tree:
        low = min(j.residuals.values())
        if low > misfit:
            log.warning("joint %d-%d: no joint model fits within %.2f voxel (best %.2f voxel RMS, taken: %s): the "
                        "parts probably do not move as two rigid links; check the segmentation",
                        j.parent, j.child, misfit, low, j.type.value)  # fmt: skip
        elif j.type is JointType.RIGID and prefer.get(j.child) is None:
            log.warning("joint %d-%d is rigid (residual %.2f voxel): the two parts move as one and are probably one "
                        "part; fit with one part fewer", j.parent, j.child, j.residuals["rigid"])  # fmt: skip


def pose_parts(tree: KinematicTree, values: dict[int, Tensor], root_pose: Tensor | None = None) -> Tensor:
    """Forward kinematics on the recovered model.

    Args:
        tree: from :func:`kinematic_tree`.
        values: joint value of each child part, by child label (scalar; ``(3,)`` for a ball joint). Joints not
            given keep the value of frame 0 (the rest pose).
        root_pose: ``(4, 4)`` pose of the root (default: identity).

    Returns:
        ``(R, 4, 4)`` ``frame_from_ref`` of every part (label ``i`` at index ``i - 1``).
    """
    parts = len(tree.joints) + 1
    by_child = {j.child: j for j in tree.joints}
    unknown = sorted(set(values) - set(by_child))
    if unknown:
        raise InputError(f"joint values given for part(s) {unknown}, which end no joint: the joints end in parts "
                         f"{sorted(by_child)} (the root, part {tree.root}, has none)")  # fmt: skip
    given: dict[int, Tensor] = {}
    for child, value in values.items():
        joint = by_child[child]
        v = torch.as_tensor(value, dtype=torch.float64)
        want = (3,) if joint.type is JointType.BALL else ()
        if tuple(v.shape) != want:
            what = "a rotation vector (3,)" if want else "one number"
            raise InputError(f"the {joint.type.value} joint of part {child} takes {what}, got shape {tuple(v.shape)}")
        if not bool(torch.isfinite(v).all()):
            raise InputError(f"the joint value of part {child} must be finite, got {v.tolist()}")
        given[child] = v
    out = torch.zeros(parts, 4, 4, dtype=torch.float64)
    out[tree.root - 1] = torch.eye(4, dtype=torch.float64) if root_pose is None else root_pose.double()
    for joint in tree.joints:
        value = given.get(joint.child, joint.values[0].double())
        out[joint.child - 1] = out[joint.parent - 1] @ joint.transform(value)
    return out


@dataclasses.dataclass
class PosedModel:
    """The recovered model re-posed by joint values (:func:`repose`).

    Attributes:
        poses: ``(R, 4, 4)`` ``frame_from_ref`` of every part, world units (label ``i`` at index ``i - 1``).
        labels: ``(D, H, W)`` the frame-0 labels moved by them onto the same grid (0 where no part lands).
        meshes: the part meshes moved by them (None for a part without one); None when no meshes were given.
    """

    poses: Tensor
    labels: Tensor
    meshes: list[trimesh.Trimesh | None] | None


def repose(
    tree: KinematicTree, values: dict[int, Tensor], labels: Tensor, spacing: Tensor, origin: Tensor, *,
    meshes: list[trimesh.Trimesh | None] | None = None, root_pose: Tensor | None = None,
) -> PosedModel:  # fmt: skip
    """Forward kinematics on the recovered model, applied to its parts: the volume and, if given, the meshes.

    Args:
        tree: from :func:`kinematic_tree`; values, root_pose: as for :func:`pose_parts`.
        labels: ``(D, H, W)`` frame-0 labels 0..R (a fit's ``labels``); spacing, origin: ``(3,)`` of their grid.
        meshes: one mesh per part in frame-0 world coordinates (:func:`artiseg.export.meshes.part_meshes`), or None.

    Returns:
        A :class:`PosedModel`.

    Example:
        >>> from artiseg.scenes.arm import make_arm
        >>> arm = make_arm(frames=9, grid=24)
        >>> tree = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin)
        >>> bent = repose(tree, {j.child: j.values[-1] for j in tree.joints}, arm.labels, arm.spacing, arm.origin)
        >>> bent.poses.shape, bent.labels.shape
        (torch.Size([3, 4, 4]), torch.Size([24, 24, 24]))
    """
    parts = len(tree.joints) + 1
    if labels.ndim != 3 or (labels.numel() and int(labels.max()) > parts) or (labels.numel() and int(labels.min()) < 0):
        raise InputError(f"labels must be a (D, H, W) labelling of 0..{parts} (the tree's {parts} parts)")
    if meshes is not None and len(meshes) != parts:
        raise InputError(f"meshes must hold one mesh (or None) per part: {parts}, got {len(meshes)}")
    poses = pose_parts(tree, values, root_pose)
    moved = move_labels(labels, poses, spacing, origin)
    posed = None
    if meshes is not None:
        posed = [None if m is None else m.copy().apply_transform(poses[i].numpy()) for i, m in enumerate(meshes)]
    return PosedModel(poses, moved, posed)
