r"""The kinematic model fitted to the volumes: one axis and point per joint, shared by every frame.

:func:`~artiseg.kinematics.tree.kinematic_tree` fits each joint to the relative motion of two part poses that EM
estimated freely, frame by frame. Where a link is nearly symmetric about some line (a cylinder turning about its
own axis changes no voxel), its free pose is poorly determined about that line, and the joint fit inherits the
error as a tilted axis. Here the tree's model is fitted to the volumes themselves. Its parameters are

* the root's pose in every frame (a small motion on top of the given one),
* per joint, the constants of its type (hinge: axis :math:`a` and a point :math:`p` on it; slider: direction
  :math:`a`; ball: centre :math:`p`; rigid: none), shared by all frames,
* per joint and frame, its value :math:`q_t` (hinge angle, slider displacement, ball rotation vector),

and the part poses follow by forward kinematics, parents before children:
:math:`F_{\mathrm{child}}(t) = F_{\mathrm{parent}}(t)\, X_j(q_t)` (``frame_from_ref``, world units; frame 0 is the
identity, :math:`q_0 = 0`). They minimise the robust data term of the likelihood over frames :math:`1..T-1`:

.. math:: L = \frac{1}{(T - 1) \sum w} \sum_{t \ge 1} \sum_i \sum_{y \in \Omega_i} w_i(y)\,
          \rho\big(S_t(F_{ti}\, y) - S_0(y)\big), \qquad \rho(r) = \tfrac{c^2}{2} \log\big(1 + (r / c)^2\big)

with :math:`S_t` the signed distance fields (as the final EM step smooths them), :math:`\Omega_i` the frame-0
voxels labelled :math:`i` (the posterior's argmax), :math:`w_i` their posterior, and the Cauchy scale :math:`c`
(voxels), so that voxels the segmentation gave the wrong part pull little. LBFGS starts from the tree's own
values. One axis for all frames is what a free pose cannot give: a tilt about a link's symmetry line that no single
frame sees, the sequence does. :math:`L` is reported in voxels squared, for the given free poses, the tree as
given, and the refit.

Measured (``scripts/bench_kinematics.py --refine``, README "Refitting the tree to the volumes"): where the
segmentation finds the links, the median hinge axis error and the motion's error fall; where a part mixes links,
one joint model cannot follow the mixture and the refit moves the axes further off. Hence it is not part of
:func:`~artiseg.core.fit.fit`; ``artiseg export --refine`` runs it.
"""

from __future__ import annotations

import dataclasses
import numbers

import torch
from torch import Tensor

from ..checks import check_number, check_poses, check_vector3, check_volumes
from ..config.fit import DistanceOptions
from ..core.distance import signed_distance
from ..core.grid import recentre, voxel_centres
from ..core.poses import apply_twist, nearest_rotations, to_matrix
from ..core.robust import cauchy_rho, lbfgs_minimise
from ..core.warp import distance_residuals
from ..errors import InputError
from .joints import Joint, JointType, joint_motion
from .tree import KinematicTree, pose_parts

__all__ = ["ArticulatedFit", "fit_articulated"]


@dataclasses.dataclass
class ArticulatedFit:
    """The kinematic model refitted to the volumes (:func:`fit_articulated`).

    Attributes:
        tree: the given tree with the root's poses and every joint's values refitted, and its constants: a hinge's
            axis and point (the point on the new axis level with the given one along it), a slider's axis, a ball
            joint's centre (types, residuals, contacts and the other points as given: the residuals are still
            those of the joint fits to the free poses).
        poses: ``(T, R, 4, 4)`` float64 ``frame_from_ref`` of every part by forward kinematics on ``tree``.
        loss_free: the data term :math:`L` (voxel^2) of the given free poses; NaN if none were given.
        loss_start: :math:`L` of the tree as given.
        loss: :math:`L` of the refit (at most ``loss_start``).
    """

    tree: KinematicTree
    poses: Tensor
    loss_free: float
    loss_start: float
    loss: float


def _part_points(posterior: Tensor, spacing: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Each part's frame-0 voxels (the labels: the posterior's argmax), padded to one length: points ``(R, n, 3)``
    relative to the grid origin (float32 stays exact far from the world's origin), weights ``(R, n)`` (the part's
    posterior; 0 on padding) and flat voxel indices ``(R, n)``."""
    parts = posterior.shape[0] - 1
    labels = posterior.argmax(0)
    zero = torch.zeros(3, dtype=torch.float64)
    own = [voxel_centres((labels == i + 1).cpu(), spacing, zero) for i in range(parts)]
    empty = [i + 1 for i, (pts, _) in enumerate(own) if len(pts) == 0]
    if empty:
        raise InputError(f"part(s) {empty} have no voxels in the posterior's labels; there is nothing to fit them to")
    n = max(len(pts) for pts, _ in own)
    points = torch.stack([torch.cat([pts, pts.new_zeros(n - len(pts), 3)]) for pts, _ in own])
    index = torch.stack([torch.cat([idx, idx.new_zeros(n - len(idx))]) for _, idx in own]).to(posterior.device)
    flat = posterior.reshape(parts + 1, -1)
    weight = torch.stack([flat[i + 1, index[i]] for i in range(parts)])
    for i, (pts, _) in enumerate(own):
        weight[i, len(pts) :] = 0.0
    return points.to(posterior.device), weight, index


class _Model:
    r"""The tree's parameters as tensors that LBFGS moves, and forward kinematics on them (frames 1..T-1).

    Everything is held relative to the grid's ``origin`` :math:`o` (float32 stays exact far from the world's
    origin): a pose :math:`(R, \tau)` is held as :math:`(R, R o + \tau - o)` and a joint point :math:`p` as
    :math:`p - o`; axes and joint values do not change.
    """

    def __init__(
        self, tree: KinematicTree, centroid: Tensor, voxel: float, origin: Tensor, *, device: torch.device
    ) -> None:
        self.tree, self.voxel, self.origin = tree, voxel, origin.double().cpu()
        kw = {"dtype": torch.float32, "device": device}
        root = tree.root_poses[1:].double().cpu()
        self.root_rot = root[:, :3, :3].to(**kw)
        self.root_trans = recentre(root[:, :3, :3], root[:, :3, 3], self.origin).to(**kw)
        self.pivot = centroid.to(**kw)
        frames = self.root_rot.shape[0]
        self.twist = torch.zeros(frames, 6, **kw, requires_grad=True)
        self.params: dict[int, dict[str, Tensor]] = {}
        for j in tree.joints:
            q: dict[str, Tensor] = {}
            if j.type in (JointType.HINGE, JointType.SLIDER):
                q["axis"] = j.axis.double().cpu().to(**kw)
            if j.type in (JointType.HINGE, JointType.BALL):
                q["point"] = ((j.point.double().cpu() - self.origin) / voxel).to(**kw)
            if j.type is JointType.SLIDER:
                q["value"] = (j.values[1:].double().cpu() / voxel).to(**kw)
            elif j.type is not JointType.RIGID:
                q["value"] = j.values[1:].double().cpu().to(**kw)
            self.params[j.child] = {k: v.clone().requires_grad_(True) for k, v in q.items()}

    def tensors(self) -> list[Tensor]:
        return [self.twist] + [v for q in self.params.values() for v in q.values()]

    def relative(self, joint: Joint) -> tuple[Tensor, Tensor]:
        """``X_j(q_t)``: rotation ``(T-1, 3, 3)`` and translation ``(T-1, 3)``."""
        q = self.params[joint.child]
        if joint.type is JointType.RIGID:
            return joint_motion(joint.type, self.twist.new_zeros(self.twist.shape[0]))
        unit = q["axis"] / q["axis"].norm() if "axis" in q else None
        if joint.type is JointType.SLIDER:
            return joint_motion(joint.type, q["value"] * self.voxel, unit)
        return joint_motion(joint.type, q["value"], unit, q["point"] * self.voxel)

    def poses(self) -> tuple[Tensor, Tensor]:
        """Rotations ``(T-1, R, 3, 3)`` and translations ``(T-1, R, 3)`` of every part (relative to the origin)."""
        parts = len(self.tree.joints) + 1
        rot: list[Tensor | None] = [None] * parts
        trans: list[Tensor | None] = [None] * parts
        centre = (self.root_rot @ self.pivot) + self.root_trans  # the root's centroid where frame t sees it
        one = self.twist.new_ones(3)
        step = self.twist * torch.cat([one, one * self.voxel])  # radians and voxels: one scale of step for LBFGS
        r, t = apply_twist(self.root_rot, self.root_trans, step, centre)
        rot[self.tree.root - 1], trans[self.tree.root - 1] = r, t
        for joint in self.tree.joints:
            xr, xt = self.relative(joint)
            pr, pt = rot[joint.parent - 1], trans[joint.parent - 1]
            rot[joint.child - 1] = pr @ xr  # type: ignore[operator]
            trans[joint.child - 1] = (pr @ xt[..., None]).squeeze(-1) + pt  # type: ignore[operator]
        return torch.stack(rot, 1), torch.stack(trans, 1)  # type: ignore[arg-type]

    def root_poses(self) -> Tensor:
        """``(T, 4, 4)`` float64 world poses of the root: the identity in frame 0, then the refitted ones (their
        rotations projected onto the nearest rotations, so that they are exact)."""
        rot, trans = self.poses()
        r = nearest_rotations(rot[:, self.tree.root - 1].detach().double().cpu())
        t = recentre(r, trans[:, self.tree.root - 1].detach().double().cpu(), -self.origin)
        return torch.cat([torch.eye(4, dtype=torch.float64)[None], to_matrix(r, t)])

    def joints(self) -> list[Joint]:
        """The tree's joints with the refitted constants and values (float64, CPU; frame 0's value 0)."""
        out = []
        for j in self.tree.joints:
            q = {k: v.detach().double().cpu() for k, v in self.params[j.child].items()}
            point, axis = j.point.double().cpu(), j.axis.double().cpu()
            values = j.values.double().cpu().clone()
            if "value" in q:
                values[0] = 0.0
                values[1:] = q["value"] * (self.voxel if j.type is JointType.SLIDER else 1.0)
            if "axis" in q:
                unit = q["axis"] / q["axis"].norm()
                if float(unit @ axis) < 0:  # keep the given direction: flip the axis and the values with it
                    unit, values = -unit, -values
                axis = unit
            if "point" in q:
                p = q["point"] * self.voxel + self.origin
                if j.type is JointType.HINGE:  # the point of the new axis level with the given one along it
                    p = p + ((point - p) @ axis) * axis
                point = p
            out.append(dataclasses.replace(j, point=point, axis=axis, values=values))
        return out


def _check_tree(tree: KinematicTree, frames: int) -> KinematicTree:
    """The tree's structure and numbers: a root among the parts, each part the child of one joint whose parent came
    before, known joint types, a point and an axis of 3 numbers, values of the right shape for the volumes' frames,
    finite numbers. Returns the tree with its types as :class:`JointType` and its tensors float64 on the CPU."""
    parts = len(tree.joints) + 1

    def part(value: object) -> int | None:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            return None
        return int(value)

    root = part(tree.root)
    if root is None or not 1 <= root <= parts:
        raise InputError(f"the tree's root must be one of its parts 1..{parts}, got {tree.root!r}")
    placed, joints = {root}, []
    for j in tree.joints:
        parent, child = part(j.parent), part(j.child)
        name = f"the tree's joint {j.parent}-{j.child}"
        if child is None or child in placed or not 1 <= child <= parts:
            raise InputError(f"{name} ends in part {j.child!r}, which is the root, not one of 1..{parts} or the child "
                             "of another joint: each part but the root ends one joint")  # fmt: skip
        if parent is None or parent not in placed:
            raise InputError(f"{name} comes before a joint that places part {j.parent!r}: list parents before "
                             "children, as kinematic_tree does")  # fmt: skip
        placed.add(child)
        try:
            kind = JointType(j.type)
        except ValueError:
            valid = ", ".join(t.value for t in JointType)
            raise InputError(f"{name} has an unknown type {j.type!r}; choose one of {valid}") from None
        values, point, axis = (torch.as_tensor(v).double().cpu() for v in (j.values, j.point, j.axis))
        if tuple(point.shape) != (3,) or tuple(axis.shape) != (3,):
            raise InputError(f"{name}'s point and axis must be 3 numbers each, got shapes {tuple(point.shape)} and "
                             f"{tuple(axis.shape)}")  # fmt: skip
        want = (frames, 3) if kind is JointType.BALL else (frames,)
        if tuple(values.shape) != want:
            raise InputError(f"the {kind.value} joint {j.parent}-{j.child} must hold values {want} for the "
                             f"volumes' {frames} frames, got {tuple(values.shape)}; give the tree of a fit of these "
                             "volumes")  # fmt: skip
        for what, v in (("values", values), ("point", point), ("axis", axis)):
            if not bool(torch.isfinite(v).all()):
                raise InputError(f"{name}'s {what} must be finite")
        if kind in (JointType.HINGE, JointType.SLIDER) and float(axis.norm()) < 1e-9:
            raise InputError(f"the {kind.value} joint {j.parent}-{j.child} has no axis (zero vector)")
        joints.append(dataclasses.replace(j, parent=parent, child=child, type=kind, values=values, point=point,
                                          axis=axis))  # fmt: skip
    root_poses = torch.as_tensor(tree.root_poses)
    if root_poses.ndim != 3 or root_poses.shape[0] != frames:
        raise InputError(f"the tree holds root poses of shape {tuple(root_poses.shape)} but the volumes have {frames} "
                         "frames; give the tree of a fit of these volumes")  # fmt: skip
    poses = check_poses(root_poses[:, None], frames, 1, "the tree's root poses")[:, 0]
    return KinematicTree(root, joints, poses)


@torch.inference_mode(False)  # LBFGS differentiates: a caller's inference mode must not reach it
def fit_articulated(
    tree: KinematicTree,
    volumes: Tensor,
    posterior: Tensor,
    spacing: Tensor,
    origin: Tensor,
    *,
    free_poses: Tensor | None = None,
    smooth: float = DistanceOptions.final_smooth,
    band: float = DistanceOptions.band,
    scale: float = 0.25,
    iterations: int = 100,
) -> ArticulatedFit:
    """Refit a kinematic tree's joints and root motion to the volumes (see the module docstring).

    Args:
        tree: from :func:`~artiseg.kinematics.tree.kinematic_tree` on the same fit.
        volumes: ``(T, D, H, W)`` the fit's input (occupancy or distances), on the device to run on.
        posterior: ``(R + 1, D, H, W)`` the fit's frame-0 posterior; each part's voxels are its labels (argmax),
            weighted by their posterior.
        spacing, origin: ``(3,)`` of the grid.
        free_poses: ``(T, R, 4, 4)`` the fit's poses, only to report their data term for comparison.
        smooth, band: of the signed distance fields, in voxels (the fit's ``distance.final_smooth`` and ``band``).
        scale: the Cauchy scale :math:`c` of the residuals, in voxels.
        iterations: most LBFGS iterations (at least 1).

    Returns:
        An :class:`ArticulatedFit`.

    Raises:
        InputError: volumes, posterior and tree that disagree in frames, grid or parts; a tree whose joints do not
            form a tree; NaN; a part without voxels.

    Example:
        >>> from artiseg.kinematics import kinematic_tree
        >>> from artiseg.scenes.arm import make_arm
        >>> arm = make_arm(frames=5, grid=20)
        >>> post = torch.nn.functional.one_hot(arm.labels, 4).permute(3, 0, 1, 2).float()
        >>> tree = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin)
        >>> fit = fit_articulated(tree, arm.volumes, post, arm.spacing, arm.origin, iterations=5)
        >>> fit.poses.shape, fit.loss <= fit.loss_start
        (torch.Size([5, 3, 4, 4]), True)
    """
    volumes = check_volumes(volumes)
    frames, grid = int(volumes.shape[0]), tuple(volumes.shape[1:])
    parts = len(tree.joints) + 1
    posterior = torch.as_tensor(posterior)
    if posterior.ndim != 4 or tuple(posterior.shape) != (parts + 1, *grid):
        raise InputError(f"posterior must be (R + 1, D, H, W) = {(parts + 1, *grid)} for the tree's {parts} parts "
                         f"and the volumes' grid, got {tuple(posterior.shape)}")  # fmt: skip
    if not bool(torch.isfinite(posterior).all()):
        raise InputError("posterior holds NaN or infinite values")
    if bool((posterior < 0).any()):
        raise InputError("posterior holds negative values; give the fit's posterior, probabilities in [0, 1]")
    tree = _check_tree(tree, frames)
    spacing64 = check_vector3(spacing, "spacing", positive=True)
    origin64 = check_vector3(origin, "origin")
    if free_poses is not None:
        free_poses = check_poses(free_poses, frames, parts, "free_poses")
    for name, value, low in (("smooth", smooth, 0.0), ("band", band, 0.0), ("scale", scale, 0.0)):
        check_number(value, name, low=low, strict=name != "smooth", unit="voxels")
    if isinstance(iterations, bool) or not isinstance(iterations, numbers.Integral) or iterations < 1:
        raise InputError(f"iterations must be a whole number >= 1, got {iterations!r}")
    iterations = int(iterations)
    dev = volumes.device
    voxel = float(spacing64.min())
    points, weight, index = _part_points(posterior.float().to(dev), spacing64)
    points = points.float()  # relative to the origin, as the fields' grid below
    labelled = posterior.to(dev).argmax(0) > 0
    outside = float((labelled & (volumes[0] <= 0)).sum()) / max(int(labelled.sum()), 1)
    if outside > 0.01:  # another scene, its frames in another order, or moved: the refit would fit it all the same
        raise InputError(f"{outside:.0%} of the posterior's labelled voxels lie outside frame 0 of the volumes: these "
                         "are not the volumes the fit was made on; give its input")  # fmt: skip
    if float(weight.sum()) <= 0:
        raise InputError("the posterior gives the parts' voxels no weight (all 0); give the fit's posterior")
    fields = signed_distance(volumes, spacing64, band=band, smooth=smooth).float()  # after the cheap checks
    sp, zero = spacing64.float().to(dev), torch.zeros(3, dtype=torch.float32, device=dev)
    ref = fields[0].flatten()[index]  # (R, n)
    total = float(weight.sum()) * (frames - 1)
    c = scale * voxel

    def loss_of(rot: Tensor, trans: Tensor) -> Tensor:
        r = distance_residuals(fields[1:], rot, trans, points, ref, sp, zero)  # (T-1, R, n)
        return (weight * cauchy_rho(r, c)).sum() / (total * voxel**2)

    root_pts = points[tree.root - 1][weight[tree.root - 1] > 0]
    model = _Model(tree, root_pts.mean(0), voxel, origin64, device=dev)
    with torch.no_grad():
        start = float(loss_of(*model.poses()))
        free = float("nan")
        if free_poses is not None:
            fp = free_poses[1:]
            local = recentre(fp[..., :3, :3], fp[..., :3, 3], origin64)
            free = float(loss_of(fp[..., :3, :3].to(dev, torch.float32), local.to(dev, torch.float32)))
    lbfgs_minimise(model.tensors(), lambda: loss_of(*model.poses()), iterations=iterations, history_size=20)
    with torch.no_grad():
        loss = float(loss_of(*model.poses()))
    if not loss <= start:  # LBFGS's line search only accepts descent; this guards NaN all the same
        return ArticulatedFit(tree, _all_poses(tree), free, start, start)
    fitted = KinematicTree(tree.root, model.joints(), model.root_poses())
    return ArticulatedFit(fitted, _all_poses(fitted), free, start, loss)


def _all_poses(tree: KinematicTree) -> Tensor:
    """``(T, R, 4, 4)`` every part's poses by forward kinematics on the tree (:func:`~artiseg.kinematics.tree.pose_parts`
    frame by frame), float64 on the CPU."""
    frames = tree.root_poses.shape[0]
    return torch.stack(
        [pose_parts(tree, {j.child: j.values[t] for j in tree.joints}, tree.root_poses[t]) for t in range(frames)]
    )
