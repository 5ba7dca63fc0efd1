"""The kinematic tree of a fit: which parts touch, the joints between them (:mod:`artiseg.kinematics.joints`) from
the root outwards, and forward kinematics (poses of every part from joint values, and the parts re-posed).
"""

from __future__ import annotations

import dataclasses
import logging

import torch
import trimesh
from scipy import ndimage
from torch import Tensor

from ..checks import check_number
from ..core.mrf import grid_neighbour_counts
from ..core.warp import move_labels
from ..errors import InputError
from .joints import Joint, JointType, check_motions, check_tolerance, fit_joint

__all__ = [
    "KinematicTree",
    "contacts",
    "check_tree_options",
    "default_root",
    "kinematic_tree",
    "pose_parts",
    "PosedModel",
    "repose",
]

log = logging.getLogger("artiseg")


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
    check_motions(poses)
    check_tolerance(tolerance)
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
