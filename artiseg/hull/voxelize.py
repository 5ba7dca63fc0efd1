r"""Occupancy volumes from mesh and point-cloud sequences, on one common grid.

The grid
    One grid holds every frame: its box is the union of the frames' bounds, ``padding`` empty voxels wider on each
    side; the voxels are cubes, ``grid`` of them along the box's longest axis (padding included) or of edge
    ``voxel_size``; the other axes get as many as they need, centred on the box. As cells, the voxels cover the
    box: its faces fall between voxel centres. Or the grid of a given volume
    sequence (``grid_like``), spacing and origin included. As everywhere in artiseg, voxel ``(i, j, k)``'s centre
    is the world point ``origin + spacing * (i, j, k)`` (:mod:`artiseg.core.grid`).

Meshes: a voxel is occupied when its centre lies inside the surface
    A closed (watertight) mesh, or one that trimesh's ``fill_holes`` closes, is filled exactly by its crossings:
    a ray along axis 0 through each column of voxel centres crosses the surface an odd number of times before a
    centre inside it (parity, so the triangles' orientation does not matter, and a hollow shell stays hollow).
    The marching-cubes surface of an occupancy volume thus voxelises back to that volume on the same grid.
    A mesh that stays open is filled by the rule of point clouds below, from its surface sampled every half
    voxel (a shell of radius 1 voxel); one that encloses no volume even then (a flat sheet, an open cup) is
    refused.

Point clouds: the surface-to-solid rule
    1. Shell: the voxels whose centre lies within :math:`r` of a point, with
       :math:`r = \max(1, \mathrm{splat} \cdot m)` voxels and :math:`m` the median distance from a point to its
       nearest neighbour (so a sparse cloud makes a thicker shell and a dense one stays one voxel thin; clouds may
       hold another count in every frame).
    2. Closing: a morphological closing of the shell with a ball of radius ``closing`` voxels seals the gaps
       that missing points leave (scan holes up to about twice that wide).
    3. Fill: the voxels that the outside (the component of empty voxels that reaches the grid's border, by faces)
       does not reach form the solid.
    4. Sides of the surface: every voxel of the closed shell is kept when it lies behind the mean tangent plane of
       its 8 nearest points, :math:`\frac{1}{8}\sum_i (x - p_i) \cdot n_i < 0` (the mean averages the noise out;
       the nearest point alone is biased towards the voxel). The normals are the file's (outward, as scanners
       write them; inward ones are flipped with a warning) or, without them, the direction of least spread of the
       nearest centroids of the cloud averaged in half-voxel cells, turned out of the solid.
    5. A frame whose outside reaches the surface's inner side (more than 5 % of the outside's voxels beside the
       shell lie behind it: a hole wider than the closing seals, a flat patch) is refused with the fix; sealed
       clouds measure at most 1 %, leaking ones 13 % and more.
    Where the shell is sealed, noise of 0.2 voxel and holes of 3 voxels across cost a box of 12 x 10 x 8 voxels
    at most 2 of its 960 voxels (0.3 voxel of noise: 8 % of them without normals, 1 % with).

Shape:
    frames: T meshes or point clouds ``(P, 3)`` (P may change from frame to frame); result: a
    :class:`~artiseg.io.volumes.VolumeSequence` of bool occupancy ``(T, D, H, W)``.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy import ndimage
from scipy.spatial import cKDTree

from ..checks import machine_memory
from ..config.voxelize import VoxelizeOptions
from ..errors import InputError, InputTypeError
from ..io.surfaces import SurfaceFrame, points_frame, read_surfaces
from ..io.volumes import VolumeSequence

__all__ = ["voxelize", "voxelize_files", "surface_grid", "mesh_occupancy", "points_occupancy"]

log = logging.getLogger("artiseg")

_RAY_SHIFT = np.array([2.17e-6, 3.41e-6, 1.29e-6])  # voxels: keeps rays and centres off vertices and edges
_WORK_BYTES = 64  # per voxel of one frame, while it is voxelised (distance transforms, shells, counts)
_CHUNK = 1 << 22
_PLANE_POINTS = 8  # nearest points whose mean tangent plane decides a shell voxel
_NORMAL_POINTS = 12  # nearest points whose spread gives a normal
_MAX_LEAK = 0.05  # of the outside's voxels beside the shell that may lie behind the surface: sealed clouds <= 0.01, leaking ones >= 0.13 (measured)


def voxelize_files(
    source: str | Path | Sequence[str | Path], *, options: VoxelizeOptions | None = None,
    grid_like: VolumeSequence | None = None, progress: bool = False,
) -> VolumeSequence:  # fmt: skip
    """Read a mesh or point-cloud sequence (:func:`~artiseg.io.surfaces.read_surfaces`: a folder, or files in
    frame order) and voxelise it (:func:`voxelize`).

    Example:
        >>> seq = voxelize_files("scans/", options=VoxelizeOptions(grid=64))  # doctest: +SKIP
        >>> seq.volumes.shape, seq.spacing  # doctest: +SKIP
    """
    return voxelize(read_surfaces(source), options=options, grid_like=grid_like, progress=progress)


def voxelize(
    frames: Sequence[Any], *, options: VoxelizeOptions | None = None, grid_like: VolumeSequence | None = None,
    progress: bool = False,
) -> VolumeSequence:  # fmt: skip
    """Voxelise a sequence of meshes or point clouds onto one grid (the rules are in the module's docstring).

    Args:
        frames: T >= 2 frames, all meshes or all point clouds: :class:`~artiseg.io.surfaces.SurfaceFrame`,
            ``trimesh.Trimesh``, or arrays ``(P, 3)`` / ``(P, 6)`` (points, then outward normals), world units.
        options: grid and filling options (default :class:`~artiseg.config.voxelize.VoxelizeOptions`).
        grid_like: voxelise onto this sequence's grid (its shape, spacing and origin) instead of one fitted to the
            frames; ``options.grid``, ``voxel_size`` and ``padding`` are then unused.
        progress: a progress bar on stderr, one step a frame.

    Returns:
        Bool occupancy ``(T, D, H, W)`` with ``spacing`` and ``origin`` in the frames' world units.

    Raises:
        InputError: fewer than 2 frames, meshes mixed with clouds, a frame far larger or smaller than the others, a
            grid too large for memory, or a frame that encloses no volume.
    """
    options = VoxelizeOptions() if options is None else options
    if not isinstance(options, VoxelizeOptions):
        raise InputTypeError(f"options must be VoxelizeOptions, got {type(options).__name__}")
    items = [_as_frame(f, n) for n, f in enumerate(frames)]
    if len(items) < 2:
        what = f" ({items[0].path})" if items else ""
        raise InputError(f"a sequence needs at least 2 frames to show motion, got {len(items)}{what}")
    if len({f.is_mesh for f in items}) > 1:
        raise InputError("the frames mix meshes and point clouds; a sequence holds one kind")
    _check_extents(items, options.max_extent_ratio)
    if grid_like is not None:
        if not isinstance(grid_like, VolumeSequence):
            raise InputTypeError(f"grid_like must be a VolumeSequence, got {type(grid_like).__name__}")
        shape, spacing, origin = grid_like.shape, grid_like.spacing.numpy(), grid_like.origin.numpy()
        _warn_outside(items, shape, spacing, origin)
    else:
        shape, spacing, origin = surface_grid(items, options)
    _check_memory(shape, len(items))
    volumes = torch.zeros((len(items), *shape), dtype=torch.bool)
    steps: Any = range(len(items))
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc="artiseg voxelize", unit="frame", leave=False)
    for t in steps:
        f = items[t]
        if f.is_mesh:
            occ = mesh_occupancy(f.points, f.faces, shape=shape, spacing=spacing, origin=origin,
                                 closing=options.closing, name=_name(f, t))  # fmt: skip
        else:
            occ = points_occupancy(f.points, shape=shape, spacing=spacing, origin=origin, normals=f.normals,
                                   splat=options.splat, closing=options.closing, name=_name(f, t))  # fmt: skip
        if not occ.any():
            raise InputError(f"{_name(f, t)}: no voxel centre lies inside it at this grid (voxel {spacing.min():.4g}):"
                             " it is thinner than a voxel; use a finer grid (--grid, --voxel-size)")  # fmt: skip
        volumes[t] = torch.from_numpy(occ)
    return VolumeSequence(volumes, torch.from_numpy(spacing.copy()), torch.from_numpy(origin.copy()))


def surface_grid(frames: Sequence[SurfaceFrame], options: VoxelizeOptions) -> tuple[tuple[int, int, int], np.ndarray,
                                                                                     np.ndarray]:  # fmt: skip
    """The common grid of a sequence: ``shape`` ``(D, H, W)``, ``spacing`` and ``origin`` ``(3,)`` float64 (see the
    module's docstring)."""
    lo = np.min([f.points.min(0) for f in frames], 0)
    hi = np.max([f.points.max(0) for f in frames], 0)
    extent = hi - lo
    pad = options.padding
    if options.voxel_size is not None:
        pitch = float(options.voxel_size)
    else:
        inner = options.grid - 2 * pad
        if inner < 1:
            raise InputError(f"grid {options.grid} leaves no voxel inside {pad} voxels of padding on each side; use a "
                             "larger grid or less padding")  # fmt: skip
        pitch = float(extent.max()) / inner
    # cells of edge pitch cover the box (its faces fall between voxel centres, never on them), padding beyond
    counts = np.maximum(np.ceil(extent / pitch - 1e-9), 1).astype(np.int64) + 2 * pad
    if (counts > 2**31).any() or float(np.prod(counts.astype(np.float64))) >= 2**62:
        raise InputError(f"voxel size {pitch:.4g} makes a grid of {counts.tolist()} voxels, far more than any "
                         "machine's memory; use a larger --voxel-size or --grid")  # fmt: skip
    shape = (int(counts[0]), int(counts[1]), int(counts[2]))
    centre = 0.5 * (lo + hi)
    origin = centre - pitch * (counts - 1) / 2.0
    return shape, np.full(3, pitch), origin


def mesh_occupancy(
    vertices: np.ndarray, faces: np.ndarray, *, shape: tuple[int, int, int], spacing: np.ndarray,
    origin: np.ndarray, closing: int = 2, name: str = "the mesh",
) -> np.ndarray:  # fmt: skip
    """Occupancy ``(D, H, W)`` bool of a mesh (vertices ``(V, 3)`` world units, faces ``(F, 3)``): the voxels whose
    centre lies inside it (the rule is in the module's docstring)."""
    import trimesh

    index = (np.asarray(vertices, dtype=np.float64) - origin) / spacing
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mesh = trimesh.Trimesh(index, np.asarray(faces), process=True)  # merges the duplicate vertices
        if not mesh.is_watertight:
            mesh.fill_holes()
    if len(mesh.faces) == 0:
        raise InputError(f"{name}: the mesh has no triangles of non-zero area; it encloses nothing")
    if mesh.is_watertight:
        return _crossing_fill(np.asarray(mesh.vertices), np.asarray(mesh.faces), shape)
    open_edges = int(len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)))
    samples, _ = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=0.5, max_iter=16)
    scale = spacing / spacing.min()
    occ = _shell_solid(samples * scale, shape, scale, radius=1.0, closing=closing, normals=None)
    if occ is None:
        raise InputError(f"{name}: the mesh is not closed ({open_edges} open edges that hole filling could not close)"
                         f" and its surface encloses no volume even after closing gaps of {closing} voxels (a flat "
                         "sheet or an open shell); close the mesh, or raise closing (--closing)")  # fmt: skip
    return occ


def points_occupancy(
    points: np.ndarray, *, shape: tuple[int, int, int], spacing: np.ndarray, origin: np.ndarray,
    normals: np.ndarray | None = None, splat: float = 1.0, closing: int = 2, name: str = "the point cloud",
) -> np.ndarray:  # fmt: skip
    """Occupancy ``(D, H, W)`` bool of the surface that points ``(P, 3)`` (world units; optional outward normals
    ``(P, 3)``) sample, by the surface-to-solid rule of the module's docstring."""
    scale = spacing / spacing.min()
    q = (np.asarray(points, dtype=np.float64) - origin) / spacing.min()  # index coordinates times scale
    near = cKDTree(q).query(q, k=2)[0][:, 1]
    radius = max(1.0, splat * float(np.median(near)))
    occ = _shell_solid(q, shape, scale, radius=radius, closing=closing, normals=normals, name=name)
    if occ is None:
        raise InputError(f"{name}: its points enclose no volume even after closing gaps of {closing} voxels (a hole "
                         "in the scan wider than that, or a flat patch); raise closing (--closing) or fill the scan's "
                         "holes")  # fmt: skip
    return occ


def _shell_solid(
    q: np.ndarray, shape: tuple[int, int, int], scale: np.ndarray, *, radius: float, closing: int,
    normals: np.ndarray | None, name: str = "",
) -> np.ndarray | None:  # fmt: skip
    """Steps 1-4 of the surface-to-solid rule on samples ``q`` ``(P, 3)`` (voxel index times ``scale``: the
    distance of the smallest voxel edge is 1); None when nothing is enclosed."""
    dims = np.array(shape)
    index = np.rint(q / scale).astype(np.int64)
    keep = ((index >= 0) & (index < dims)).all(1)
    seeds = np.zeros(shape, dtype=bool)
    seeds[tuple(index[keep].T)] = True
    reach = np.ceil(radius / scale).astype(int) + 1
    band = ndimage.binary_dilation(seeds, structure=np.ones(tuple(2 * reach + 1), dtype=bool))
    cand = np.argwhere(band)
    tree = cKDTree(q)
    dist, nearest = tree.query(cand * scale, distance_upper_bound=radius)
    shell = np.zeros(shape, dtype=bool)
    on = np.isfinite(dist)
    shell[tuple(cand[on].T)] = True
    closed = _closing(shell, closing, scale) if closing else shell
    solid = ndimage.binary_fill_holes(closed)
    # each voxel of the (closed) shell: inside when it lies behind the mean tangent plane of its nearest points
    if normals is None:
        normals = _estimated_normals(q, solid, scale)
    ring = np.argwhere(closed)
    rim = np.argwhere(ndimage.binary_dilation(closed) & ~solid)  # the outside's voxels touching the shell
    k = min(_PLANE_POINTS, len(q))

    def behind_planes(voxels: np.ndarray) -> np.ndarray:
        x = voxels * scale
        _, nb = tree.query(x, k=k)
        return np.einsum("pki,pki->p", x[:, None, :] - q[nb], normals[nb]) < 0

    behind, rim_behind = behind_planes(ring), behind_planes(rim)
    if rim_behind.size and rim_behind.mean() > 0.5:  # given normals that point inwards
        warnings.warn(f"{name}: its normals point inwards (the outside lies behind them); they are flipped",
                      stacklevel=4)  # fmt: skip
        behind, rim_behind = ~behind, ~rim_behind
    leak = float(rim_behind.mean()) if rim_behind.size else 1.0
    log.debug("%s: %.3f of the outside's voxels beside the shell lie behind the surface", name, leak)
    if leak > _MAX_LEAK:  # the outside reaches the surface's inner side: a hole the closing did not seal
        return None
    occ = solid & ~closed
    occ[tuple(ring[behind].T)] = True
    return occ if occ.any() else None


def _estimated_normals(q: np.ndarray, solid: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Unit normals ``(P, 3)`` of a cloud without them: the direction of least spread (principal components) of
    the nearest cell centroids (the cloud averaged in cells of half a voxel, so that noise averages out and the
    neighbourhood spans about a voxel whatever the density), turned to point out of the filled solid."""
    cell = np.floor(q / 0.5).astype(np.int64)
    _, which, count = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
    which = which.reshape(-1)
    centroid = np.stack([np.bincount(which, q[:, a], len(count)) for a in range(3)], -1) / count[:, None]
    ctree = cKDTree(centroid)
    _, nb = ctree.query(centroid, k=min(_NORMAL_POINTS, len(centroid)))
    local = centroid[nb] - centroid[nb].mean(1, keepdims=True)
    _, vectors = np.linalg.eigh(np.einsum("pki,pkj->pij", local, local))
    normal = vectors[:, :, 0][which]
    inward = np.stack(np.gradient(ndimage.gaussian_filter(solid.astype(np.float32), 1.0)), -1)  # (D, H, W, 3)
    index = np.clip(np.rint(q / scale).astype(np.int64), 0, np.array(solid.shape) - 1)
    toward = inward[tuple(index.T)] / scale  # per unit of distance
    return np.where((np.einsum("pi,pi->p", normal, toward) > 0)[:, None], -normal, normal)


def _closing(mask: np.ndarray, radius: int, scale: np.ndarray) -> np.ndarray:
    """Morphological closing by a ball of ``radius`` (distance units of ``scale``), padded so the border does not
    erode it."""
    half = np.floor(radius / scale).astype(int)
    axes = np.meshgrid(*[np.arange(-h, h + 1) * s for h, s in zip(half, scale, strict=True)], indexing="ij")
    ball = sum(a**2 for a in axes) <= radius**2 + 1e-9
    pad = int(half.max()) + 1
    grown = ndimage.binary_closing(np.pad(mask, pad), structure=ball)
    return grown[pad:-pad, pad:-pad, pad:-pad]


def _crossing_fill(index: np.ndarray, faces: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Occupancy ``(D, H, W)`` of a closed mesh in voxel index coordinates (vertices ``(V, 3)``): the centres
    with an odd number of surface crossings below them along axis 0."""
    d, h, w = shape
    tri = (index - _RAY_SHIFT)[faces]  # (F, 3, 3); shifting the mesh keeps the rays off its vertices and edges
    ty, tz = tri[:, :, 1], tri[:, :, 2]
    j0 = np.clip(np.ceil(ty.min(1)), 0, h).astype(np.int64)
    j1 = np.clip(np.floor(ty.max(1)), -1, h - 1).astype(np.int64)
    k0 = np.clip(np.ceil(tz.min(1)), 0, w).astype(np.int64)
    k1 = np.clip(np.floor(tz.max(1)), -1, w - 1).astype(np.int64)
    nj, nk = np.maximum(j1 - j0 + 1, 0), np.maximum(k1 - k0 + 1, 0)
    n = nj * nk
    crossings = np.zeros((h * w, d + 1), dtype=np.uint8)  # crossings per column, at the first centre beyond each
    ends = np.cumsum(n)
    first = 0
    while first < len(n):
        last = int(np.searchsorted(ends, (ends[first - 1] if first else 0) + _CHUNK, side="right"))
        last = max(last, first + 1)
        sel = np.arange(first, last)
        count = n[sel]
        if count.sum():
            tid = np.repeat(sel, count)
            local = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
            jj = j0[tid] + local // nk[tid]
            kk = k0[tid] + local % nk[tid]
            y, z, x = ty[tid], tz[tid], tri[tid, :, 0]

            def edge(a: int, b: int) -> np.ndarray:
                return (y[:, b] - y[:, a]) * (kk - z[:, a]) - (z[:, b] - z[:, a]) * (jj - y[:, a])  # noqa: B023

            w0, w1, w2 = edge(1, 2), edge(2, 0), edge(0, 1)
            hit = ((w0 > 0) & (w1 > 0) & (w2 > 0)) | ((w0 < 0) & (w1 < 0) & (w2 < 0))
            total = (w0 + w1 + w2)[hit]
            xs = (w0[hit] * x[hit, 0] + w1[hit] * x[hit, 1] + w2[hit] * x[hit, 2]) / total
            at = np.clip(np.ceil(xs), 0, d).astype(np.int64)
            np.add.at(crossings, (jj[hit] * w + kk[hit], at), 1)
        first = last
    inside = np.bitwise_xor.accumulate(crossings[:, :d] & 1, axis=1).astype(bool)  # (H*W, D)
    return np.ascontiguousarray(inside.reshape(h, w, d).transpose(2, 0, 1))


def _as_frame(frame: Any, n: int) -> SurfaceFrame:
    """A frame given as a :class:`SurfaceFrame`, a trimesh mesh or point cloud, or an array ``(P, 3)`` / ``(P, 6)``."""
    if isinstance(frame, SurfaceFrame):
        return frame
    label = Path(f"frame {n}")
    try:
        import trimesh
    except ImportError:  # pragma: no cover - trimesh is a dependency
        trimesh = None
    if trimesh is not None and isinstance(frame, trimesh.Trimesh):
        if len(frame.faces) == 0:
            raise InputError(f"frame {n}: the mesh has no triangles")
        return SurfaceFrame(label, np.asarray(frame.vertices, dtype=np.float64), np.asarray(frame.faces))
    if trimesh is not None and isinstance(frame, trimesh.PointCloud):
        frame = np.asarray(frame.vertices)
    if isinstance(frame, torch.Tensor):
        frame = frame.detach().cpu().numpy()
    if not isinstance(frame, np.ndarray):
        raise InputTypeError(
            f"frame {n}: expected a mesh, a point cloud or an array (P, 3), got {type(frame).__name__}"
        )
    return points_frame(label, frame)


def _name(frame: SurfaceFrame, t: int) -> str:
    return f"frame {t} ({frame.path.name})" if not frame.path.name.startswith("frame ") else f"frame {t}"


def _check_extents(frames: Sequence[SurfaceFrame], ratio: float) -> None:
    """Refuse a frame whose extent (longest side of its box) is over ``ratio`` times the median frame's, or under
    its inverse: other units, or a stray point."""
    extent = np.array([float((f.points.max(0) - f.points.min(0)).max()) for f in frames])
    median = float(np.median(extent))
    if not median > 0:
        raise InputError("the frames' points all coincide (a box of size 0); nothing to voxelise")
    factor = np.maximum(extent / median, median / np.maximum(extent, 1e-300))
    worst = int(np.argmax(factor))
    if factor[worst] > ratio:
        raise InputError(f"{_name(frames[worst], worst)} spans {extent[worst]:.4g} units but the median frame "
                         f"{median:.4g} ({factor[worst]:.3g} times {'larger' if extent[worst] > median else 'smaller'}):"
                         " other units, or a stray point? fix or remove it")  # fmt: skip


def _warn_outside(frames: Sequence[SurfaceFrame], shape: tuple[int, int, int], spacing: np.ndarray,
                  origin: np.ndarray) -> None:  # fmt: skip
    low = origin - 0.5 * spacing
    high = origin + (np.array(shape) - 0.5) * spacing
    out = [t for t, f in enumerate(frames) if (f.points.min(0) < low).any() or (f.points.max(0) > high).any()]
    if out:
        shown = ", ".join(map(str, out[:8])) + (" ..." if len(out) > 8 else "")
        warnings.warn(f"frame(s) {shown} reach outside the given grid; what lies outside it is cut off",
                      stacklevel=3)  # fmt: skip


def _check_memory(shape: tuple[int, int, int], frames: int) -> None:
    """Refuse a grid whose occupancy (a byte a voxel and frame) and one frame's working arrays exceed memory."""
    voxels = math.prod(shape)
    need = voxels * (frames + _WORK_BYTES)
    have = machine_memory()
    if have is not None and need > have:
        raise InputError(f"a grid of {'x'.join(map(str, shape))} voxels for {frames} frames needs about "
                         f"{need / 2**30:.3g} GiB, more than this machine's {have / 2**30:.0f} GiB; use a coarser grid "
                         "(--grid, a larger --voxel-size)")  # fmt: skip
    if voxels > 2**24:
        log.info("voxelising %s voxels a frame (%d frames): this takes a while", f"{voxels:,}", frames)
