"""An animated glTF 2.0 binary scene (``.glb``) of the part meshes moving with their poses.

Coordinates: world units, world axes 0, 1, 2 (array-axis order, see :mod:`artiseg.core.grid`) written as x, y, z;
rotations as glTF's unit quaternions ``(x, y, z, w)``.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import trimesh
from torch import Tensor

from ..io.atomic import atomic_write
from .figures import part_colours
from .motion import quaternions

__all__ = ["write_glb"]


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
    quat = quaternions(poses[..., :3, :3].cpu()).numpy()[..., [1, 2, 3, 0]].astype(np.float32)  # x, y, z, w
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
