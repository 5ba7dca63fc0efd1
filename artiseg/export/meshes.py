"""One surface mesh per part, from the frame-0 posterior (marching cubes at the 0.5 level).

Meshes are in world units (``origin + spacing * index``). The posterior is padded with zeros so that every
mesh is closed. Optional Taubin smoothing (keeps the volume, unlike plain Laplacian smoothing) and quadric
decimation (trimesh's wrapper of ``fast-simplification``), which keeps the meshes closed (:func:`decimate`).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import trimesh
from skimage.measure import marching_cubes
from torch import Tensor

from ..errors import InputError
from ..io.atomic import atomic_write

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
            simple = decimate(mesh, keep)
            if not simple.is_watertight:
                log.warning(
                    "part %d: no decimation to %g of its faces stays closed; its mesh is not decimated", i, keep
                )
            else:
                if len(simple.faces) > 1.5 * keep * len(mesh.faces):
                    log.warning("part %d: decimated to %d faces, not the %d asked for: fewer would open the mesh", i,
                                len(simple.faces), round(keep * len(mesh.faces)))  # fmt: skip
                mesh = simple
        out.append(mesh)
    return out


def decimate(mesh: trimesh.Trimesh, keep: float) -> trimesh.Trimesh:
    """Quadric edge-collapse decimation to about ``keep`` of the faces (trimesh's wrapper of fast-simplification)
    that keeps a closed mesh closed.

    An edge collapse can pinch two sheets of the surface together (edges shared by four faces): at fast-
    simplification's defaults, 2 of xarm6's 7 part meshes came out so at half their faces, and whether a target
    does depends on it in no monotone way. So targets near ``keep`` (from 0.6 to 2 times it, nearest first) and
    three aggressiveness levels (7, fast-simplification's default, then 3 and 0) are tried until the result is
    watertight. Returns the first watertight result, or the try at ``keep`` itself if none is (or if ``mesh`` is
    not closed to begin with)."""
    first = mesh.simplify_quadric_decimation(percent=1.0 - keep, aggression=7)
    if first.is_watertight or not mesh.is_watertight:
        return first
    tries = [(keep * f, a) for f in (1.0, 0.9, 1.1, 0.8, 1.25, 0.7, 1.5, 0.6, 2.0) for a in (7, 3, 0)]
    for target, aggression in tries[1:]:  # the first is the try above
        if target < 1.0:
            simple = mesh.simplify_quadric_decimation(percent=1.0 - target, aggression=aggression)
            if simple.is_watertight:
                return simple
    return first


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
