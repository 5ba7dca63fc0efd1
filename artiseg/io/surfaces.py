"""Surface sequences: one mesh or one point cloud per frame, read from a folder or a list of files.

Formats (one per sequence, never mixed):

meshes
    ``.ply`` (with faces), ``.obj``, ``.off``, ``.stl``: triangles, watertight or not (read with trimesh).
point clouds
    ``.ply`` without faces (optional ``nx ny nz`` vertex normals), ``.xyz`` (text, 3 or 6 numbers a line: x y z
    [nx ny nz], separated by spaces or commas, ``#`` comments), ``.npy`` ``(P, 3)`` or ``(P, 6)`` (points, then
    normals).

A folder's files are taken in the order of the numbers in their names (``2.ply`` before ``10.ply``); hidden files
(macOS's ``._`` sidecars) and files of other suffixes are skipped. Coordinates stay in the files' world units.

Shape:
    points ``(P, 3)`` float64 (P may differ from frame to frame), normals ``(P, 3)`` or None; a mesh's vertices
    ``(V, 3)`` and faces ``(F, 3)``.
"""

from __future__ import annotations

import dataclasses
import os
import re
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, InputTypeError, ResultFileError
from .readers import native, read_npy, reading

__all__ = [
    "MESH_SUFFIXES", "POINT_SUFFIXES", "SurfaceFrame", "natural_key", "surface_files", "is_surface_folder",
    "read_surfaces", "points_frame",
]  # fmt: skip

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")
POINT_SUFFIXES = (".ply", ".xyz", ".npy")
_SUFFIXES = tuple(sorted(set(MESH_SUFFIXES + POINT_SUFFIXES)))
MIN_POINTS = 16  # fewer cannot describe a surface


@dataclasses.dataclass(frozen=True, repr=False)
class SurfaceFrame:
    """One frame of a surface sequence.

    Attributes:
        path: the file it came from.
        points: ``(P, 3)`` float64: the cloud's points, or the mesh's vertices.
        faces: ``(F, 3)`` int64 triangles of a mesh, None for a point cloud.
        normals: ``(P, 3)`` float64 normals of a point cloud (unit length), None where the file has none.
    """

    path: Path
    points: np.ndarray
    faces: np.ndarray | None = None
    normals: np.ndarray | None = None

    @property
    def is_mesh(self) -> bool:
        return self.faces is not None

    def __repr__(self) -> str:
        if self.faces is not None:
            return f"SurfaceFrame({self.path.name}: {len(self.points)} vertices, {len(self.faces)} faces)"
        return f"SurfaceFrame({self.path.name}: {len(self.points)} points{', normals' if self.normals is not None else ''})"


def natural_key(path: Path) -> list[object]:
    """Sort key of a file name that orders its whole numbers by value: frame 2 before frame 10 (``02`` and ``2``
    tie, then the name decides)."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def _listed(folder: Path) -> list[Path]:
    return sorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in _SUFFIXES and not p.name.startswith(".")),
        key=lambda p: (natural_key(p), p.name),
    )


_IMAGES = (".png", ".bmp", ".tif", ".tiff", ".pgm", ".jpg", ".jpeg")


def is_surface_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder of mesh or point-cloud files, and not a silhouette folder: one without
    ``cameras.json`` and without subfolders of images (a silhouette folder's cameras; a point cloud beside them,
    such as a reconstruction's ``points3D.ply``, does not make it a surface sequence)."""
    p = Path(path)
    if not p.is_dir() or (p / "cameras.json").exists() or not _listed(p):
        return False
    return not any(sub.is_dir() and any(f.suffix.lower() in _IMAGES for f in sub.iterdir()) for sub in p.iterdir())


def surface_files(source: str | Path | Sequence[str | Path]) -> list[Path]:
    """The files of a surface sequence, in frame order: a folder's mesh or point files (natural order), or the
    given files as they come. Refuses an empty folder, a missing file, and a mix of suffixes (``.ply`` with
    ``.obj``): one format per sequence."""
    if isinstance(source, (str, os.PathLike)):
        source = [source]
    if not isinstance(source, Sequence) or not all(isinstance(s, (str, os.PathLike)) for s in source):
        raise InputTypeError(f"give a folder or a list of file names, got {type(source).__name__}")
    if len(source) == 1 and Path(source[0]).is_dir():
        folder = Path(source[0])
        files = _listed(folder)
        if not files:
            raise InputError(f"{folder} holds no mesh or point-cloud files ({', '.join(_SUFFIXES)}); one file a frame")
    else:
        files = [Path(s) for s in source]
        for f in files:
            if f.is_dir():
                raise InputError(f"{f} is a folder: give one folder, or a list of files")
            if not f.is_file():
                raise ResultFileError(f"{f} does not exist or is not a file")
            if f.suffix.lower() not in _SUFFIXES:
                raise InputError(f"{f}: {f.suffix or 'no suffix'} is not a mesh or point-cloud format "
                                 f"({', '.join(_SUFFIXES)})")  # fmt: skip
    suffixes = sorted({f.suffix.lower() for f in files})
    if len(suffixes) > 1:
        first = {s: next(f for f in files if f.suffix.lower() == s) for s in suffixes}
        raise InputError(f"the frames mix formats ({', '.join(f'{s}: {first[s].name}' for s in suffixes)}); a sequence "
                         "holds one format: convert the frames alike or remove the strays")  # fmt: skip
    return files


def read_surfaces(source: str | Path | Sequence[str | Path]) -> list[SurfaceFrame]:
    """Read a surface sequence (:func:`surface_files`): every frame a mesh, or every frame a point cloud.

    Refuses, in one line naming the file: an unreadable or empty file, a mesh without triangles, a point file with
    NaN or infinite coordinates or columns other than 3 or 6, fewer than 16 points, and meshes mixed with point
    clouds (``.ply`` files with and without faces).

    Returns:
        One :class:`SurfaceFrame` a file, in frame order.
    """
    frames = [_read_one(p) for p in surface_files(source)]
    kinds = {f.is_mesh for f in frames}
    if len(kinds) > 1:
        mesh = next(f for f in frames if f.is_mesh)
        cloud = next(f for f in frames if not f.is_mesh)
        raise InputError(f"the frames mix meshes ({mesh.path.name}) and point clouds without faces "
                         f"({cloud.path.name}); a sequence holds one kind")  # fmt: skip
    return frames


def _read_one(path: Path) -> SurfaceFrame:
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return points_frame(path, read_npy(path))
    if suffix == ".xyz":
        with reading(path, "a point file (x y z [nx ny nz] a line)"):
            text = path.read_text(encoding="utf-8").replace(",", " ")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # numpy warns of an empty file; refused below
                array = np.loadtxt(text.splitlines(), comments="#", ndmin=2, dtype=np.float64)
        return points_frame(path, array)
    import trimesh

    with reading(path, f"a {suffix[1:].upper()} file"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loaded: Any = trimesh.load(path, process=False)
    if isinstance(loaded, trimesh.Scene):  # OBJ groups, a scene of several meshes; an empty file
        geometry = [g for g in loaded.geometry.values() if isinstance(g, (trimesh.Trimesh, trimesh.PointCloud))]
        meshes = [g for g in geometry if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if meshes:
            loaded = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
        elif geometry:
            loaded = trimesh.PointCloud(np.concatenate([np.asarray(g.vertices) for g in geometry]))
        else:
            raise InputError(f"{path} holds no mesh or points (an empty file?)")
    if isinstance(loaded, trimesh.Trimesh) and len(loaded.faces):
        vertices = native(np.asarray(loaded.vertices, dtype=np.float64), path)
        faces = np.asarray(loaded.faces, dtype=np.int64)
        if not np.isfinite(vertices).all():
            raise InputError(f"{path}: the mesh has NaN or infinite vertex coordinates; fix or remove the frame")
        if len(vertices) < 3 or faces.min() < 0 or faces.max() >= len(vertices):
            raise InputError(f"{path}: the mesh's faces name vertices it does not have (a damaged file)")
        return SurfaceFrame(path, vertices, faces)
    if suffix in (".obj", ".off", ".stl") and not (isinstance(loaded, trimesh.PointCloud) and len(loaded.vertices)):
        raise InputError(f"{path} holds no triangles: an empty mesh")
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    normals = _ply_normals(loaded, len(vertices))
    return points_frame(path, vertices if normals is None else np.concatenate([vertices, normals], 1))


def _ply_normals(loaded: Any, count: int) -> np.ndarray | None:
    """The ``nx ny nz`` vertex properties of a PLY point cloud ``(P, 3)``, None without them."""
    raw = getattr(loaded, "metadata", {}).get("_ply_raw", {}).get("vertex", {}).get("data")
    if not isinstance(raw, dict) or not all(k in raw for k in ("nx", "ny", "nz")):
        return None
    normals = np.stack([np.asarray(raw[k], dtype=np.float64).reshape(-1) for k in ("nx", "ny", "nz")], -1)
    return normals if len(normals) == count else None


def points_frame(path: Path, array: np.ndarray) -> SurfaceFrame:
    """A point frame from an array ``(P, 3)`` or ``(P, 6)``, checked."""
    if array.dtype.kind not in "iuf":
        raise InputError(f"{path}: points must be numbers, got dtype {array.dtype}")
    if array.ndim != 2 or array.shape[1] not in (3, 6):
        raise InputError(f"{path}: points must be (P, 3) x y z or (P, 6) x y z nx ny nz, got shape {array.shape}")
    array = array.astype(np.float64)
    if not np.isfinite(array).all():
        rows = np.flatnonzero(~np.isfinite(array).all(1))
        raise InputError(f"{path}: {len(rows)} point(s) hold NaN or infinite values (first at row {rows[0]}); "
                         "remove them")  # fmt: skip
    if len(array) < MIN_POINTS:
        raise InputError(f"{path} holds {len(array)} points; a surface needs at least {MIN_POINTS}")
    normals = None
    if array.shape[1] == 6:
        normals = array[:, 3:]
        length = np.linalg.norm(normals, axis=1)
        if (length < 1e-12).any():
            raise InputError(f"{path}: {int((length < 1e-12).sum())} normal(s) are zero; give unit normals or none "
                             "(3 columns)")  # fmt: skip
        normals = normals / length[:, None]
    return SurfaceFrame(path, np.ascontiguousarray(array[:, :3]), None, normals)
