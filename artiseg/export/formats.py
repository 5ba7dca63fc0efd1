"""Exports of a fit for other tools: the motion as CSV, an animated glTF 2.0 scene and a URDF.

Coordinates: world units, with world axes 0, 1, 2 (array-axis order, see :mod:`artiseg.core.grid`) written as x, y, z.
Rotations are unit quaternions ``(w, x, y, z)`` in the CSV and ``(x, y, z, w)`` in glTF (that format's order).

URDF: every link frame is world-aligned at rest (frame 0) and sits at its joint's point; a hinge becomes a
``revolute`` joint, a slider a ``prismatic`` one, a rigid joint ``fixed``, and a ball joint three revolute joints
about x, y, z through two placeholder links of mass 1e-3 (angles: intrinsic x-y-z Euler, continuous over the frames).
Limits are the observed range (widened by 1e-6 of it, for the digits written). The
root part's own motion is not a joint: it is in ``root_poses.csv``.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import torch
import trimesh
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_quaternion
from torch import Tensor

from ..core.poses import unwrap_angles
from ..io.atomic import atomic_write, save_npz_atomic
from ..kinematics.tree import Joint, JointType, KinematicTree
from .figures import part_colours

__all__ = [
    "motion_table",
    "write_motion_csv",
    "write_motion_npz",
    "write_glb",
    "joint_values",
    "joint_range",
    "joint_units",
    "write_urdf",
    "ball_euler",
    "ball_euler_path",
]


def _quaternions(rotation: Tensor) -> Tensor:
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
    quat = _quaternions(poses[..., :3, :3].cpu()).reshape(-1, 4).numpy()
    trans = poses[..., :3, 3].cpu().double().reshape(-1, 3).numpy()
    return np.concatenate([frame.reshape(-1, 1), part.reshape(-1, 1), quat, trans], axis=1)


def _write_rows(path: str | Path, header: str, rows: list[str]) -> Path:
    with atomic_write(path, "w") as fh:
        fh.write(header + "\n" + "".join(row + "\n" for row in rows))
    return Path(path)


def write_motion_csv(path: str | Path, poses: Tensor) -> Path:
    """One row per (frame, part): ``frame,part,qw,qx,qy,qz,tx,ty,tz``."""
    rows = [f"{int(r[0])},{int(r[1])}," + ",".join(_g(v) for v in r[2:]) for r in motion_table(poses)]
    return _write_rows(path, "frame,part,qw,qx,qy,qz,tx,ty,tz", rows)


def write_motion_npz(path: str | Path, poses: Tensor, tree: KinematicTree | None = None) -> Path:
    """The motion as plain arrays (atomically): ``poses`` ``(T, R, 4, 4)`` ``frame_from_ref`` (world units),
    ``quaternion`` ``(T, R, 4)`` ``(w, x, y, z)``, ``translation`` ``(T, R, 3)``, and with a ``tree`` its root
    ``root`` (), ``root_poses`` ``(T, 4, 4)`` and every joint's values ``(T,)`` under the names of
    :func:`joint_values` (radians for hinges, world units for sliders)."""
    arrays = {
        "poses": poses.detach().cpu().double().numpy(),
        "quaternion": _quaternions(poses[..., :3, :3].detach().cpu()).numpy(),
        "translation": poses[..., :3, 3].detach().cpu().double().numpy(),
    }
    if tree is not None:
        arrays["root"] = np.asarray(tree.root)
        arrays["root_poses"] = tree.root_poses.double().numpy()
        arrays.update({name: v.cpu().numpy() for name, v in joint_values(tree).items()})
    return save_npz_atomic(path, arrays)


def write_glb(path: str | Path, meshes: list[trimesh.Trimesh | None], poses: Tensor, *, fps: float = 25.0) -> Path:
    """An animated glTF 2.0 binary: one node per part (its frame-0 mesh, in world units), moved by its pose.

    Args:
        meshes: one mesh (or None) per part, vertices in world coordinates of frame 0.
        poses: ``(T, R, 4, 4)`` ``frame_from_ref``; frame ``t`` plays at ``t / fps`` seconds.
    """
    blob = bytearray()
    views: list[dict] = []
    accessors: list[dict] = []

    def add(array: np.ndarray, kind: str, target: int | None = None, with_bounds: bool = False) -> int:
        while len(blob) % 4:
            blob.append(0)
        data = np.ascontiguousarray(array)
        view = {"buffer": 0, "byteOffset": len(blob), "byteLength": data.nbytes}
        if target is not None:
            view["target"] = target
        blob.extend(data.tobytes())
        views.append(view)
        comp = 5125 if data.dtype == np.uint32 else 5126
        acc = {"bufferView": len(views) - 1, "componentType": comp, "count": int(data.shape[0]), "type": kind}
        if with_bounds:
            acc["min"] = data.min(0).reshape(-1).tolist()
            acc["max"] = data.max(0).reshape(-1).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    t, r = poses.shape[:2]
    times = add((np.arange(t, dtype=np.float32) / fps), "SCALAR", with_bounds=True)
    gl_meshes, nodes, materials, samplers, channels = [], [], [], [], []
    quat = _quaternions(poses[..., :3, :3].cpu()).numpy()[..., [1, 2, 3, 0]].astype(np.float32)  # x, y, z, w
    trans = poses[..., :3, 3].cpu().numpy().astype(np.float32)
    for i in range(r):
        node = {"name": f"part_{i + 1}"}
        mesh = meshes[i] if i < len(meshes) else None
        if mesh is not None:
            pos = add(np.asarray(mesh.vertices, dtype=np.float32), "VEC3", target=34962, with_bounds=True)
            idx = add(np.asarray(mesh.faces, dtype=np.uint32).reshape(-1), "SCALAR", target=34963)
            color = (part_colours(r)[i + 1] / 255).tolist() + [1.0]
            materials.append(
                {"name": f"part_{i + 1}", "pbrMetallicRoughness": {"baseColorFactor": color, "metallicFactor": 0.0}}
            )
            gl_meshes.append({"name": f"part_{i + 1}", "primitives": [{"attributes": {"POSITION": pos}, "indices": idx,
                                                                        "material": len(materials) - 1}]})  # fmt: skip
            node["mesh"] = len(gl_meshes) - 1
        nodes.append(node)
        for path_name, values, kind in (("translation", trans[:, i], "VEC3"), ("rotation", quat[:, i], "VEC4")):
            samplers.append({"input": times, "output": add(values, kind), "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": i, "path": path_name}})
    while len(blob) % 4:
        blob.append(0)
    doc = {
        "asset": {"version": "2.0", "generator": "artiseg"},
        "scene": 0,
        "scenes": [{"nodes": list(range(r))}],
        "nodes": nodes,
        "meshes": gl_meshes,
        "materials": materials,
        "animations": [{"name": "motion", "samplers": samplers, "channels": channels}],
        "buffers": [{"byteLength": len(blob)}],
        "bufferViews": views,
        "accessors": accessors,
    }
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    with atomic_write(path) as fh:
        fh.write(struct.pack("<4sII", b"glTF", 2, total))
        fh.write(struct.pack("<I4s", len(text), b"JSON") + text)
        fh.write(struct.pack("<I4s", len(blob), b"BIN\x00") + bytes(blob))
    return Path(path)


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


def _joint_names(joint) -> list[str]:  # type: ignore[no-untyped-def]
    base = f"joint_{joint.parent}_{joint.child}"
    return [f"{base}_{a}" for a in "xyz"] if joint.type is JointType.BALL else [base]


def _joint_series(joint: Joint) -> dict[str, Tensor]:
    """Per-frame values ``(T,)`` of one joint's URDF joints, by name (a ball joint's three Euler angles, unwrapped
    over the frames; none for a fixed joint)."""
    names = _joint_names(joint)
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


def _g(x: float) -> str:
    return f"{float(x) + 0.0:.9g}"  # + 0.0: no "-0" in the files


def _xyz(v: Tensor | np.ndarray) -> str:
    return " ".join(_g(x) for x in np.asarray(v).reshape(3))


def _limit(v: Tensor) -> str:
    """A URDF ``<limit>`` holding the observed range, widened by 1e-6 of its size (at least 1e-6 rad or world
    units) so that the observed extremes are not clipped by the 9 digits written."""
    lo, hi = float(v.min()), float(v.max())
    pad = 1e-6 * max(1.0, abs(lo), abs(hi))
    return f'<limit lower="{_g(lo - pad)}" upper="{_g(hi + pad)}" effort="1" velocity="1"/>'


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
        names = _joint_names(joint)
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
    _write_rows(folder / "joint_values.csv", ",".join(["frame", *names]),
                [",".join([str(t), *(_g(v) for v in row)]) for t, row in enumerate(stack)])  # fmt: skip
    rows = motion_table(tree.root_poses[:, None])
    _write_rows(folder / "root_poses.csv", "frame,qw,qx,qy,qz,tx,ty,tz",
                [f"{int(r[0])}," + ",".join(_g(v) for v in r[2:]) for r in rows])  # fmt: skip
    return path
