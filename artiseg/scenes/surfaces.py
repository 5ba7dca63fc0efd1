"""Synthetic scenes as the 4D data scanners give: a mesh sequence and point-cloud sequences, with files.

- :func:`scene_meshes`: the marching-cubes surface of every frame's occupancy (level 0.5, so that
  :func:`artiseg.hull.voxelize` onto the scene's own grid gives the scene's volumes back);
- :func:`scene_points`: points sampled on those surfaces, with Gaussian noise, missing patches (as a scan's
  holes) and another count in every frame, and their outward normals;
- :func:`save_surfaces`: one file a frame (``frame_000.ply`` ...), each written atomically.

World units are the scene's (``origin + spacing * index``).

Shape:
    volumes ``(T, D, H, W)``; meshes: vertices ``(V, 3)``, faces ``(F, 3)``; points ``(P_t, 3)``, P_t per frame.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from ..checks import check_number, check_seed, whole_number
from ..errors import InputError
from ..io.atomic import atomic_write
from ..io.volumes import VolumeSequence

if TYPE_CHECKING:
    import trimesh

__all__ = ["PointClouds", "scene_meshes", "scene_points", "save_surfaces", "labels_on_grid"]


@dataclasses.dataclass(frozen=True)
class PointClouds:
    """Point clouds of a sequence.

    Attributes:
        points: T arrays ``(P_t, 3)`` float64, world units.
        normals: T arrays ``(P_t, 3)`` float64, outward unit normals of the surface they were sampled from.
    """

    points: list[np.ndarray]
    normals: list[np.ndarray]


def scene_meshes(volumes: Tensor, spacing: Tensor, origin: Tensor) -> list[trimesh.Trimesh]:
    """The surface of every frame of an occupancy sequence ``(T, D, H, W)``: marching cubes at level 0.5 of the
    zero-padded volume, closed, faces wound outward, world units."""
    import trimesh  # deferred: trimesh and scikit-image take 2 s to import, and a scene of volumes needs neither
    from skimage.measure import marching_cubes

    sp = spacing.cpu().double().numpy()
    org = origin.cpu().double().numpy()
    meshes = []
    for t in range(volumes.shape[0]):
        vol = np.pad(volumes[t].cpu().numpy().astype(np.float32), 1)
        if vol.max() < 0.5:
            raise InputError(f"frame {t} is empty: it has no surface")
        verts, faces, _, _ = marching_cubes(vol, level=0.5, spacing=tuple(sp))
        mesh = trimesh.Trimesh(verts - sp + org, faces[:, ::-1], process=True)
        trimesh.repair.fix_normals(mesh)
        meshes.append(mesh)
    return meshes


def scene_points(
    meshes: Sequence[trimesh.Trimesh], *, count: int = 20000, count_spread: float = 0.3, noise: float = 0.0,
    holes: int = 0, hole_radius: float = 0.0, seed: int = 0,
) -> PointClouds:  # fmt: skip
    """Sample point clouds from surfaces, as a scanner would see them.

    Args:
        meshes: T surfaces.
        count: points per frame on average; each frame draws its own count from ``count * (1 +- count_spread)``.
        noise: standard deviation of isotropic Gaussian noise on each point, world units.
        holes: patches removed from every frame (at random surface points), as a scan's missing parts.
        hole_radius: radius of each patch, world units.
        seed: the random generator's seed.
    """
    import trimesh

    n = whole_number(count)
    if n is None or n < 16:
        raise InputError(f"count must be a whole number of points >= 16, got {count!r}")
    spread = check_number(count_spread, "count_spread", low=0.0)
    if spread >= 1:
        raise InputError(f"count_spread must be below 1, got {count_spread!r}")
    sigma = check_number(noise, "noise", low=0.0, unit="world units")
    k = whole_number(holes)
    if k is None or k < 0:
        raise InputError(f"holes must be a whole number >= 0, got {holes!r}")
    radius = check_number(hole_radius, "hole_radius", low=0.0, unit="world units")
    rng = np.random.default_rng(check_seed(seed))
    points, normals = [], []
    for mesh in meshes:
        m = int(round(n * rng.uniform(1 - spread, 1 + spread)))
        p, face = trimesh.sample.sample_surface(mesh, m, seed=int(rng.integers(2**31)))
        nrm = np.asarray(mesh.face_normals)[face]
        keep = np.ones(len(p), dtype=bool)
        for c in p[rng.choice(len(p), size=min(k, len(p)), replace=False)]:
            keep &= np.linalg.norm(p - c, axis=1) > radius
        p = p[keep] + rng.normal(scale=sigma, size=(int(keep.sum()), 3)) if sigma else p[keep]
        points.append(np.asarray(p, dtype=np.float64))
        normals.append(np.asarray(nrm[keep], dtype=np.float64))
    return PointClouds(points, normals)


def save_surfaces(folder: str | Path, frames: Sequence[trimesh.Trimesh] | PointClouds, *, suffix: str = ".ply",
                  normals: bool = True) -> list[Path]:  # fmt: skip
    """Write one file a frame into ``folder`` (made if missing): meshes as ``.ply``, ``.obj``, ``.off`` or
    ``.stl``; point clouds as ``.ply`` (with ``nx ny nz`` when ``normals``), ``.xyz`` text or ``.npy``
    ``(P, 3)`` / ``(P, 6)``. Returns the paths, in frame order."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    suffix = suffix.lower()
    is_cloud = isinstance(frames, PointClouds)
    allowed = (".ply", ".xyz", ".npy") if is_cloud else (".ply", ".obj", ".off", ".stl")
    if suffix not in allowed:
        raise InputError(f"suffix {suffix!r} cannot hold {'point clouds' if is_cloud else 'meshes'}; use one of "
                         f"{', '.join(allowed)}")  # fmt: skip
    items = list(zip(frames.points, frames.normals, strict=True)) if is_cloud else list(frames)
    width = max(3, len(str(len(items) - 1)))
    paths = []
    for t, item in enumerate(items):
        path = folder / f"frame_{t:0{width}d}{suffix}"
        with atomic_write(path, "wb") as fh:
            if not is_cloud:
                data = item.export(file_type=suffix[1:])  # bytes (PLY, STL) or text (OBJ, OFF)
                fh.write(data if isinstance(data, bytes) else data.encode())
            else:
                fh.write(_cloud_bytes(item[0], item[1] if normals else None, suffix))
        paths.append(path)
    return paths


def _cloud_bytes(points: np.ndarray, normals: np.ndarray | None, suffix: str) -> bytes:
    table = points if normals is None else np.concatenate([points, normals], 1)
    if suffix == ".npy":
        import io

        buf = io.BytesIO()
        np.save(buf, table)
        return buf.getvalue()
    if suffix == ".xyz":
        return "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in table).encode()
    names = ["x", "y", "z"] + ([] if normals is None else ["nx", "ny", "nz"])
    head = ["ply", "format binary_little_endian 1.0", f"element vertex {len(table)}"]
    head += [f"property double {k}" for k in names] + ["end_header", ""]
    return "\n".join(head).encode() + table.astype("<f8").tobytes()


def labels_on_grid(labels: Tensor, spacing: Tensor, origin: Tensor, grid: VolumeSequence) -> Tensor:
    """Ground-truth labels ``(D, H, W)`` (on the grid of ``spacing``, ``origin``) read at the voxel centres of another
    grid (``grid``'s shape, spacing and origin), by the nearest voxel; 0 outside the labels' grid. Returns
    ``(D', H', W')`` int64: the truth to score a fit on ``grid`` against."""
    shape = grid.shape
    index = torch.stack(torch.meshgrid(*[torch.arange(n, dtype=torch.float64) for n in shape], indexing="ij"), -1)
    world = grid.origin + index * grid.spacing
    near = torch.round((world - origin.double()) / spacing.double()).long()
    size = torch.tensor(labels.shape)
    inside = ((near >= 0) & (near < size)).all(-1)
    out = torch.zeros(shape, dtype=torch.long)
    n = near[inside]
    out[inside] = labels.long()[n[:, 0], n[:, 1], n[:, 2]]
    return out
