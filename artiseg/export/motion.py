"""The motion of a fit as tables: per-part poses (CSV, ``.npz``) and joint values (per joint, per frame).

Coordinates: world units, with world axes 0, 1, 2 (array-axis order, see :mod:`artiseg.core.grid`) written as x, y, z.
Rotations are unit quaternions ``(w, x, y, z)`` in the CSV. A ball joint's angles are intrinsic x-y-z Euler angles,
continuous over the frames (:func:`ball_euler_path`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_quaternion
from torch import Tensor

from ..core.poses import unwrap_angles
from ..io.atomic import atomic_write, save_npz_atomic
from ..kinematics import Joint, JointType, KinematicTree

__all__ = [
    "number_text",
    "quaternions",
    "write_rows",
    "joint_names",
    "motion_table",
    "write_motion_csv",
    "write_motion_npz",
    "ball_euler",
    "ball_euler_path",
    "joint_values",
    "joint_range",
    "joint_units",
]


def number_text(x: float) -> str:
    return f"{float(x) + 0.0:.9g}"  # + 0.0: no "-0" in the files


def quaternions(rotation: Tensor) -> Tensor:
    """``(T, ..., 4)`` ``(w, x, y, z)`` of rotations ``(T, ..., 3, 3)``, continuous over the frames (dim 0): frame 0
    has ``w >= 0`` and each next frame the sign nearer the one before (``q`` and ``-q`` are one rotation; a sign
    flip between frames makes a viewer that interpolates components, or a curve editor, spin a whole turn)."""
    flat = rotation.double().reshape(-1, 3, 3).contiguous()
    q = rotation_matrix_to_quaternion(flat).reshape(*rotation.shape[:-2], 4)
    if q.ndim < 2:
        return q
    sign = torch.where(q[:1, ..., 0] < 0, -1.0, 1.0).double()
    steps = torch.where((q[1:] * q[:-1]).sum(-1) < 0, -1.0, 1.0).double()
    signs = torch.cat([sign, sign * torch.cumprod(steps, dim=0)])
    return q * signs[..., None] + 0.0  # + 0.0: no "-0" in the files


def motion_table(poses: Tensor) -> np.ndarray:
    """``(T * R, 9)`` rows ``frame, part, qw, qx, qy, qz, tx, ty, tz`` of ``frame_from_ref`` poses ``(T, R, 4, 4)``."""
    t, r = poses.shape[:2]
    frame, part = np.meshgrid(np.arange(t), np.arange(1, r + 1), indexing="ij")
    quat = quaternions(poses[..., :3, :3].cpu()).reshape(-1, 4).numpy()
    trans = poses[..., :3, 3].cpu().double().reshape(-1, 3).numpy()
    return np.concatenate([frame.reshape(-1, 1), part.reshape(-1, 1), quat, trans], axis=1)


def write_rows(path: str | Path, header: str, rows: list[str]) -> Path:
    with atomic_write(path, "w") as fh:
        fh.write(header + "\n" + "".join(row + "\n" for row in rows))
    return Path(path)


def write_motion_csv(path: str | Path, poses: Tensor) -> Path:
    """One row per (frame, part): ``frame,part,qw,qx,qy,qz,tx,ty,tz``."""
    rows = [f"{int(r[0])},{int(r[1])}," + ",".join(number_text(v) for v in r[2:]) for r in motion_table(poses)]
    return write_rows(path, "frame,part,qw,qx,qy,qz,tx,ty,tz", rows)


def write_motion_npz(path: str | Path, poses: Tensor, tree: KinematicTree | None = None) -> Path:
    """The motion as plain arrays (atomically): ``poses`` ``(T, R, 4, 4)`` ``frame_from_ref`` (world units),
    ``quaternion`` ``(T, R, 4)`` ``(w, x, y, z)``, ``translation`` ``(T, R, 3)``, and with a ``tree`` its root
    ``root`` (), ``root_poses`` ``(T, 4, 4)`` and every joint's values ``(T,)`` under the names of
    :func:`joint_values` (radians for hinges, world units for sliders)."""
    arrays = {
        "poses": poses.detach().cpu().double().numpy(),
        "quaternion": quaternions(poses[..., :3, :3].detach().cpu()).numpy(),
        "translation": poses[..., :3, 3].detach().cpu().double().numpy(),
    }
    if tree is not None:
        arrays["root"] = np.asarray(tree.root)
        arrays["root_poses"] = tree.root_poses.double().numpy()
        arrays.update({name: v.cpu().numpy() for name, v in joint_values(tree).items()})
    return save_npz_atomic(path, arrays)


def ball_euler(rotvec: Tensor) -> Tensor:
    """Intrinsic x-y-z Euler angles ``(..., 3)`` of rotation vectors ``(..., 3)``: ``R = Rx(a) Ry(b) Rz(c)``, with
    ``b`` in ``[-pi/2, pi/2]``."""
    m = axis_angle_to_rotation_matrix(rotvec.double().reshape(-1, 3)).reshape(*rotvec.shape[:-1], 3, 3)
    b = torch.asin(m[..., 0, 2].clamp(-1, 1))
    a = torch.atan2(-m[..., 1, 2], m[..., 2, 2])
    c = torch.atan2(-m[..., 0, 1], m[..., 0, 0])
    return torch.stack([a, b, c], -1)


def ball_euler_path(rotvec: Tensor) -> Tensor:
    """Intrinsic x-y-z Euler angles ``(T, 3)`` of the rotation vectors ``(T, 3)`` of a sequence, continuous over
    the frames. Every rotation has two sets, ``(a, b, c)`` and ``(a + pi, pi - b, c + pi)``; :func:`ball_euler`
    keeps ``b`` within ``[-pi/2, pi/2]``, so its angles jump by about pi where ``b`` passes ``pi/2``. Here frame 0
    takes :func:`ball_euler`'s set and each next frame the set nearer the frame before; then the angles are
    unwrapped (:func:`~artiseg.core.poses.unwrap_angles`)."""
    first = ball_euler(rotvec)
    if first.shape[0] < 2:
        return first
    other = first + first.new_tensor([torch.pi, 0.0, torch.pi])
    other[..., 1] = torch.pi - first[..., 1]
    chosen = [first[0]]
    for t in range(1, first.shape[0]):
        options = torch.stack([first[t], other[t]])
        gap = torch.remainder(options - chosen[-1] + torch.pi, 2 * torch.pi) - torch.pi
        chosen.append(options[int(gap.abs().sum(-1).argmin())])
    return unwrap_angles(torch.stack(chosen))


def joint_names(joint) -> list[str]:  # type: ignore[no-untyped-def]
    base = f"joint_{joint.parent}_{joint.child}"
    return [f"{base}_{a}" for a in "xyz"] if joint.type is JointType.BALL else [base]


def _joint_series(joint: Joint) -> dict[str, Tensor]:
    """Per-frame values ``(T,)`` of one joint's URDF joints, by name (a ball joint's three Euler angles, unwrapped
    over the frames; none for a fixed joint)."""
    names = joint_names(joint)
    if joint.type is JointType.BALL:
        euler = ball_euler_path(joint.values)
        return {name: euler[:, k] for k, name in enumerate(names)}
    if joint.type is JointType.RIGID:
        return {}
    return {names[0]: joint.values.double()}


def joint_values(tree: KinematicTree) -> dict[str, Tensor]:
    """Per-frame values ``(T,)`` of every URDF joint, by name (fixed joints have none)."""
    return {name: v for joint in tree.joints for name, v in _joint_series(joint).items()}


def joint_range(joint: Joint) -> list[float] | list[list[float]]:
    """The observed range of a joint's value, which the URDF's limits take: ``[min, max]`` (``[0, 0]`` for a rigid
    joint), or for a ball joint one ``[min, max]`` per intrinsic x-y-z Euler angle."""
    ranges = [[float(v.min()), float(v.max())] for v in _joint_series(joint).values()]
    if joint.type is JointType.BALL:
        return ranges
    return ranges[0] if ranges else [0.0, 0.0]


def joint_units(tree: KinematicTree) -> dict[str, str]:
    """The unit of every URDF joint's values (:func:`joint_values`), by name: ``"rad"`` for angles, ``"world
    units"`` for a slider's displacement."""
    return {
        name: "world units" if j.type is JointType.SLIDER else "rad" for j in tree.joints for name in _joint_series(j)
    }
