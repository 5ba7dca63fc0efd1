"""The kinematic tree of a fit as a URDF robot description.

Every link frame is world-aligned at rest (frame 0) and sits at its joint's point; a hinge becomes a
``revolute`` joint, a slider a ``prismatic`` one, a rigid joint ``fixed``, and a ball joint three revolute joints
about x, y, z through two placeholder links of mass 1e-3 (angles: intrinsic x-y-z Euler, continuous over the frames).
Limits are the observed range (widened by 1e-6 of it, for the digits written). The root part's own motion is not a
joint: it is in ``root_poses.csv``. Coordinates as in :mod:`artiseg.export.motion`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import trimesh
from torch import Tensor

from ..io.atomic import atomic_write
from ..kinematics import JointType, KinematicTree
from .motion import joint_names, joint_values, motion_table, number_text, write_rows

__all__ = ["write_urdf"]


def _xyz(v: Tensor | np.ndarray) -> str:
    return " ".join(number_text(x) for x in np.asarray(v).reshape(3))


def _limit(v: Tensor) -> str:
    """A URDF ``<limit>`` holding the observed range, widened by 1e-6 of its size (at least 1e-6 rad or world
    units) so that the observed extremes are not clipped by the 9 digits written."""
    lo, hi = float(v.min()), float(v.max())
    pad = 1e-6 * max(1.0, abs(lo), abs(hi))
    return f'<limit lower="{number_text(lo - pad)}" upper="{number_text(hi + pad)}" effort="1" velocity="1"/>'


_TINY = (
    '    <inertial><mass value="1e-3"/><inertia ixx="1e-6" iyy="1e-6" izz="1e-6" ixy="0" ixz="0" iyz="0"/></inertial>\n'
)


def write_urdf(
    folder: str | Path, tree: KinematicTree, meshes: list[trimesh.Trimesh | None], *, name: str = "artiseg_model"
) -> Path:
    """Write ``{name}.urdf``, one STL mesh per part, ``joint_values.csv`` and ``root_poses.csv`` into ``folder``.

    Returns:
        The URDF's path.
    """
    folder = Path(folder)
    origin = {tree.root: np.zeros(3)}
    for joint in tree.joints:
        origin[joint.child] = joint.point.double().numpy()

    def link(part: int) -> str:
        mesh = meshes[part - 1] if part - 1 < len(meshes) else None
        body = '    <inertial><mass value="1"/><inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/></inertial>\n'
        if mesh is not None:
            file = f"part_{part}.stl"
            with atomic_write(folder / file) as fh:
                fh.write(mesh.export(file_type="stl"))
            geo = f'<origin xyz="{_xyz(-origin[part])}" rpy="0 0 0"/><geometry><mesh filename="{file}"/></geometry>'
            body += f"    <visual>{geo}</visual>\n    <collision>{geo}</collision>\n"
        return f'  <link name="part_{part}">\n{body}  </link>\n'

    parts = [link(tree.root)]
    joints = []
    values = joint_values(tree)
    for joint in tree.joints:
        names = joint_names(joint)
        offset = _xyz(origin[joint.child] - origin[joint.parent])
        if joint.type is JointType.BALL:
            chain = [
                f"part_{joint.parent}",
                f"part_{joint.child}_ball_x",
                f"part_{joint.child}_ball_y",
                f"part_{joint.child}",
            ]
            for k, axis in enumerate(("1 0 0", "0 1 0", "0 0 1")):
                if k < 2:  # placeholders: 1e-3 of the parts' mass (a link without <inertial> gets mass 1 in pybullet)
                    parts.append(f'  <link name="{chain[k + 1]}">\n{_TINY}  </link>\n')
                v = values[names[k]]
                joints.append(
                    f'  <joint name="{names[k]}" type="revolute">\n    <parent link="{chain[k]}"/><child link="{chain[k + 1]}"/>\n'
                    f'    <origin xyz="{offset if k == 0 else "0 0 0"}" rpy="0 0 0"/><axis xyz="{axis}"/>\n'
                    f"    {_limit(v)}\n  </joint>\n"
                )
        else:
            kind = {JointType.HINGE: "revolute", JointType.SLIDER: "prismatic", JointType.RIGID: "fixed"}[joint.type]
            text = (f'  <joint name="{names[0]}" type="{kind}">\n    <parent link="part_{joint.parent}"/><child link="part_{joint.child}"/>\n'
                    f'    <origin xyz="{offset}" rpy="0 0 0"/>\n')  # fmt: skip
            if kind != "fixed":
                v = values[names[0]]
                text += (f'    <axis xyz="{_xyz(joint.axis)}"/>\n'
                         f"    {_limit(v)}\n")  # fmt: skip
            joints.append(text + "  </joint>\n")
        parts.append(link(joint.child))
    xml = f'<?xml version="1.0"?>\n<robot name="{name}">\n' + "".join(parts) + "".join(joints) + "</robot>\n"
    path = folder / f"{name}.urdf"
    with atomic_write(path, "w") as fh:
        fh.write(xml)
    names = list(values)  # a one-part model has no joint: the file still lists the frames
    frames = int(tree.root_poses.shape[0])
    stack = torch.stack([values[n] for n in names], 1) if names else torch.zeros(frames, 0)
    write_rows(folder / "joint_values.csv", ",".join(["frame", *names]),
                [",".join([str(t), *(number_text(v) for v in row)]) for t, row in enumerate(stack)])  # fmt: skip
    rows = motion_table(tree.root_poses[:, None])
    write_rows(folder / "root_poses.csv", "frame,qw,qx,qy,qz,tx,ty,tz",
                [f"{int(r[0])}," + ",".join(number_text(v) for v in r[2:]) for r in rows])  # fmt: skip
    return path
