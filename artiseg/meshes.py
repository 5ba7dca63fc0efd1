"""One surface mesh per part, from the frame-0 posterior (marching cubes at the 0.5 level).

Meshes are in world units (``origin + spacing * index``). The posterior is padded with zeros so that every
mesh is closed. Optional Taubin smoothing (keeps the volume, unlike plain Laplacian smoothing) and quadric
decimation (trimesh's wrapper of ``fast-simplification``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import trimesh
from skimage.measure import marching_cubes
from torch import Tensor

from .errors import InputError
from .io import atomic_write

__all__ = ["decimate", "part_meshes", "save_meshes"]

log = logging.getLogger("artiseg")


def part_meshes(
    posterior: Tensor, spacing: Tensor, origin: Tensor, *, level: float = 0.5, smooth: int = 0, keep: float = 1.0
) -> list[trimesh.Trimesh | None]:
    """Meshes of parts 1..R from a posterior ``(R + 1, D, H, W)``; None for a part without voxels.

    Args:
        posterior: ``(R + 1, D, H, W)``; spacing, origin: ``(3,)``.
        level: iso-level of each part's probability.
        smooth: Taubin smoothing iterations (0: none).
        keep: fraction of the faces kept by quadric decimation, in ``(0, 1]`` (1: none).
    """
    if not 0 < keep <= 1:
        raise InputError(f"keep must be a fraction of the faces in (0, 1], got {keep}")
    if smooth < 0:
        raise InputError(f"smooth must be a number of iterations >= 0, got {smooth}")
    out: list[trimesh.Trimesh | None] = []
    sp = spacing.cpu().double().numpy()
    org = origin.cpu().double().numpy()
    for i in range(1, posterior.shape[0]):
        vol = np.pad(posterior[i].detach().cpu().float().numpy(), 1)
        if vol.max() <= level:
            if vol.max() > 0:
                log.warning("part %d has no voxel of probability above %g (at most %.2f): it gets no mesh", i, level,
                            float(vol.max()))  # fmt: skip
            out.append(None)
            continue
        verts, faces, _, _ = marching_cubes(vol, level=level, spacing=tuple(sp))
        verts = verts - sp + org  # undo the padding, then to world
        mesh = trimesh.Trimesh(vertices=verts, faces=faces[:, ::-1], process=True)
        if smooth:
            trimesh.smoothing.filter_taubin(mesh, iterations=smooth)
        if keep < 1:
            mesh = decimate(mesh, keep)
        out.append(mesh)
    return out


def decimate(mesh: trimesh.Trimesh, keep: float) -> trimesh.Trimesh:
    """Quadric edge-collapse decimation to about ``keep`` of the faces (trimesh's wrapper of fast-simplification)."""
    return mesh.simplify_quadric_decimation(percent=1.0 - keep)


def save_meshes(
    meshes: list[trimesh.Trimesh | None], folder: str | Path, *, stem: str = "part", file_type: str = "ply"
) -> list[Path]:
    """Write ``{stem}_{i}.{file_type}`` for every part that has a mesh, each atomically."""
    folder = Path(folder)
    paths = []
    for i, mesh in enumerate(meshes, start=1):
        if mesh is None:
            continue
        path = folder / f"{stem}_{i}.{file_type}"
        data = mesh.export(file_type=file_type)
        with atomic_write(path) as fh:
            fh.write(data if isinstance(data, bytes) else data.encode())
        paths.append(path)
    return paths
