"""Camera files of a silhouette folder: artiseg's ``cameras.json``, COLMAP text models and NeRF ``transforms.json``.

A folder holds exactly one of them. Each names the images of one frame (one image per camera; the same rig films
every frame) and is converted here, once, to artiseg's cameras (:mod:`artiseg.hull.cameras`): OpenCV intrinsics
``K`` and world-to-camera ``[R | t]`` in OpenCV camera axes (x right, y down, z forward), integer pixel coordinates
at pixel centres.

Conventions of the three formats, and the conversion of each:

============================  ==========================  ==========================  ============================
                              ``cameras.json`` (artiseg)  COLMAP ``cameras.txt`` +    NeRF / nerfstudio
                                                          ``images.txt``              ``transforms.json``
============================  ==========================  ==========================  ============================
extrinsics as stored          ``R``, ``t`` world-to-      ``QW QX QY QZ TX TY TZ``    ``transform_matrix`` 4x4
                              camera                      world-to-camera (Hamilton   camera-to-world
                                                          unit quaternion, w first)
camera axes                   OpenCV: x right, y down,    OpenCV                      OpenGL / Blender: x right,
                              z forward                                               y up, z backward
pixel (0, 0) of the image     centre of the top-left      corner of the top-left      corner of the top-left
                              pixel                       pixel (its centre is        pixel (nerfstudio's 0.5
                                                          (0.5, 0.5))                 offset)
============================  ==========================  ==========================  ============================

- COLMAP: ``R = R(q)`` with ``q = (qw, qx, qy, qz)`` normalised, ``t = (tx, ty, tz)``: taken as they are; the
  principal point moves by half a pixel, ``cx = cx_colmap - 0.5`` (and ``cy``).
- NeRF: the OpenGL camera's y and z axes are OpenCV's negated, so
  ``world_from_cv = world_from_gl @ diag(1, -1, -1)`` (the matrix's second and third columns negated), and the
  world-to-camera pose is its inverse: ``R = world_from_cv[:3, :3]^T``, ``t = -R c`` with ``c`` the camera centre
  (the fourth column). The world keeps the file's axes and units (no axis swap, ``scale`` or ``offset`` applied),
  so the carve box is in the file's world. The focal length is ``fl_x``, or ``0.5 w / tan(camera_angle_x / 2)``;
  ``fl_y`` defaults to the same; ``cx = cx_file - 0.5`` and the default ``cx`` (``w / 2`` in the file's
  convention) is the image centre ``(w - 1) / 2``. Intrinsics (``fl_x, fl_y, cx, cy, w, h, camera_angle_x``,
  ``camera_angle_y``) are global or per frame; a frame's own override the global ones.

Lens distortion: carving projects voxel centres through a pinhole, so a distorted model would move the silhouette
edges it tests against. Distortion parameters (COLMAP's SIMPLE_RADIAL, RADIAL and OPENCV ``k``/``p``; nerfstudio's
``k1..k4, p1, p2``) are accepted only where they are zero -- where they move no pixel of the image by more than
:data:`DISTORTION_PIXELS` -- and refused otherwise, with the fix: undistort the masks (``colmap image_undistorter``
writes a PINHOLE model). Other models (fisheye, FOV, thin prism, equirectangular) are refused.

The carve box (``bounds`` ``(2, 3)``, ``resolution`` ``(3,)``) comes with ``cameras.json``; beside a COLMAP model or
a ``transforms.json`` it is ``grid.json`` (``{"bounds": [[x0, y0, z0], [x1, y1, z1]], "resolution": [D, H, W]}``),
or, for ``transforms.json``, the same two keys in the file itself.

Shape:
    C cameras; ``K`` ``(C, 3, 3)``, ``Rt`` ``(C, 3, 4)`` float64; image sizes ``(H, W)``.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from collections.abc import Sequence
from pathlib import Path, PurePosixPath

import numpy as np
import torch
from torch import Tensor

from ..checks import whole_number
from ..errors import InputError
from ..io.atomic import atomic_write
from ..io.readers import read_json, reading
from .cameras import Cameras

__all__ = [
    "CameraFormat", "CameraFile", "read_camera_file", "find_camera_file", "write_camera_file",
    "colmap_from_opencv", "opencv_from_colmap", "opencv_from_nerf", "nerf_from_opencv", "DISTORTION_PIXELS",
]  # fmt: skip

DISTORTION_PIXELS = 1e-3  # distortion that moves no pixel by more than this is zero (a rounded undistorted model)
GRID_FILE = "grid.json"
_IMAGE_SUFFIXES = (".png", ".bmp", ".tif", ".tiff", ".pgm", ".jpg", ".jpeg", ".webp", ".exr", ".ppm")


class CameraFormat(str, enum.Enum):
    """The camera file of a silhouette folder."""

    JSON = "json"  #: artiseg's ``cameras.json``
    COLMAP = "colmap"  #: COLMAP's text model, ``cameras.txt`` + ``images.txt`` (beside the masks or in ``sparse/0/``)
    NERF = "nerf"  #: NeRF / nerfstudio ``transforms.json``

    @classmethod
    def parse(cls, value: object) -> CameraFormat:
        """``value`` as a format; an unknown one is refused with the valid choices."""
        try:
            return cls(value)
        except ValueError:
            raise InputError(
                f"unknown camera format {value!r}; choose one of {', '.join(m.value for m in cls)}"
            ) from None


@dataclasses.dataclass(frozen=True)
class _Pinhole:
    """One camera's intrinsics as a file gives them, in OpenCV's pixel convention; ``None`` where the file leaves a
    value to the image size (a NeRF file without ``w``, ``h`` or ``cx``)."""

    fx: float | None
    fy: float | None
    cx: float | None
    cy: float | None
    angle_x: float | None = None
    angle_y: float | None = None
    full: np.ndarray | None = None  # cameras.json's whole K (skew, last row), checked by Cameras

    def matrix(self, height: int, width: int) -> np.ndarray:
        if self.full is not None:
            return self.full
        fx = self.fx if self.fx is not None else 0.5 * width / math.tan(0.5 * self.angle_x)  # type: ignore[operator]
        if self.fy is not None:
            fy = self.fy
        elif self.angle_y is not None:
            fy = 0.5 * height / math.tan(0.5 * self.angle_y)
        else:
            fy = fx
        cx = (width - 1) / 2 if self.cx is None else self.cx
        cy = (height - 1) / 2 if self.cy is None else self.cy
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclasses.dataclass(frozen=True)
class CameraFile:
    """What a folder's camera file says about the rig of one frame.

    Attributes:
        format: which file it is.
        path: the file (``images.txt`` for COLMAP).
        names: C names of the cameras' images: a path inside the folder, ``/``-separated, its image extension
            dropped (COLMAP's ``NAME``, NeRF's ``file_path``, ``cameras.json``'s ``name``).
        Rt: ``(C, 3, 4)`` float64 world-to-camera, OpenCV axes.
        sizes: ``(H, W)`` of every camera, or None where the file gives none (the masks decide).
        bounds: ``(2, 3)`` float64 world box; resolution: ``(3,)`` voxels.
        intrinsics: every camera's pinhole as the file gives it; :meth:`cameras` completes it with the image size.
    """

    format: CameraFormat
    path: Path
    names: tuple[str, ...]
    Rt: Tensor
    sizes: tuple[tuple[int, int] | None, ...]
    bounds: Tensor
    resolution: Tensor
    intrinsics: tuple[_Pinhole, ...] = dataclasses.field(repr=False, default=())

    def cameras(self, image_size: tuple[int, int]) -> Cameras:
        """The :class:`Cameras` for masks of ``image_size`` ``(H, W)`` (which must match the file's sizes: the
        caller checks and names the masks); the file's errors (a focal length <= 0, a non-rotation) name it."""
        h, w = image_size
        k = torch.from_numpy(np.stack([p.matrix(h, w) for p in self.intrinsics]))
        try:
            return Cameras(k, self.Rt, (h, w), names=self.names)
        except InputError as err:
            raise InputError(f"{self.path}: {err}") from None


# ----------------------------------------------------------------------------------------------------------------
# Conversions (float64 numpy; one definition each, used by the readers, the writers and the tests)
# ----------------------------------------------------------------------------------------------------------------


def opencv_from_colmap(qvec: Sequence[float], tvec: Sequence[float]) -> np.ndarray:
    """COLMAP's ``QW QX QY QZ`` and ``TX TY TZ`` (world-to-camera, OpenCV axes) as ``[R | t]`` ``(3, 4)``.

    >>> opencv_from_colmap([1, 0, 0, 0], [1, 2, 3]).tolist()
    [[1.0, 0.0, 0.0, 1.0], [0.0, 1.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0]]
    """
    w, x, y, z = np.asarray(qvec, dtype=np.float64) / np.linalg.norm(np.asarray(qvec, dtype=np.float64))
    rot = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip
    return np.concatenate([rot, np.asarray(tvec, dtype=np.float64).reshape(3, 1)], axis=1)


def colmap_from_opencv(rt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[R | t]`` ``(3, 4)`` as COLMAP's unit quaternion ``(qw, qx, qy, qz)`` (``qw >= 0``) and ``t`` (Shepperd's
    method: the largest of the four squared components is taken from the trace, the others from it)."""
    r = np.asarray(rt, dtype=np.float64)[:, :3]
    trace = np.trace(r)
    squares = np.array([1 + trace, 1 + 2 * r[0, 0] - trace, 1 + 2 * r[1, 1] - trace, 1 + 2 * r[2, 2] - trace])
    i = int(np.argmax(squares))
    q = np.empty(4)
    s = math.sqrt(squares[i]) * 2  # 4 |q_i|
    if i == 0:
        q[:] = [s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif i == 1:
        q[:] = [(r[2, 1] - r[1, 2]) / s, s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif i == 2:
        q[:] = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s]
    else:
        q[:] = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4]
    q = q / np.linalg.norm(q)
    return (-q if q[0] < 0 else q), np.asarray(rt, dtype=np.float64)[:, 3].copy()


_GL_FROM_CV = np.diag([1.0, -1.0, -1.0])  # OpenGL camera axes from OpenCV's: y and z negated (its own inverse)


def opencv_from_nerf(world_from_gl: np.ndarray) -> np.ndarray:
    """A NeRF ``transform_matrix`` (camera-to-world, OpenGL camera axes; ``(4, 4)`` or ``(3, 4)``) as the
    world-to-camera ``[R | t]`` ``(3, 4)`` in OpenCV axes.

    >>> world_from_gl = np.eye(4)
    >>> world_from_gl[:3, 3] = [0, 0, 5]  # at z = 5, looking down the world's -z, y up
    >>> (opencv_from_nerf(world_from_gl) + 0.0).tolist()  # + 0.0: no signed zeros
    [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 5.0]]
    """
    m = np.asarray(world_from_gl, dtype=np.float64)
    world_from_cv = m[:3, :3] @ _GL_FROM_CV
    rot = world_from_cv.T
    return np.concatenate([rot, (-rot @ m[:3, 3])[:, None]], axis=1)


def nerf_from_opencv(rt: np.ndarray) -> np.ndarray:
    """The inverse of :func:`opencv_from_nerf`: ``[R | t]`` ``(3, 4)`` as a camera-to-world ``(4, 4)`` in OpenGL
    camera axes."""
    rt = np.asarray(rt, dtype=np.float64)
    rot, t = rt[:, :3], rt[:, 3]
    out = np.eye(4)
    out[:3, :3] = rot.T @ _GL_FROM_CV
    out[:3, 3] = -rot.T @ t
    return out


# ----------------------------------------------------------------------------------------------------------------
# Finding the file
# ----------------------------------------------------------------------------------------------------------------


def _colmap_dirs(folder: Path) -> list[Path]:
    return [folder, folder / "sparse" / "0"]


def find_camera_file(folder: str | Path) -> tuple[CameraFormat, Path]:
    """The one camera file of ``folder``: its format and path (COLMAP: the folder holding the model). Refuses a
    folder with none, with two (ambiguous: which calibration is meant?), and a binary COLMAP model."""
    folder = Path(folder)
    found: list[tuple[CameraFormat, Path, str]] = []
    if (folder / "cameras.json").is_file():
        found.append((CameraFormat.JSON, folder / "cameras.json", "cameras.json"))
    if (folder / "transforms.json").is_file():
        found.append((CameraFormat.NERF, folder / "transforms.json", "transforms.json"))
    binary = []
    for where in _colmap_dirs(folder):
        text = [n for n in ("cameras.txt", "images.txt") if (where / n).is_file()]
        if text:
            rel = where.relative_to(folder).as_posix()
            shown = " + ".join(text) if rel == "." else " + ".join(f"{rel}/{n}" for n in text)
            found.append((CameraFormat.COLMAP, where, shown))
        elif (where / "images.bin").is_file() or (where / "cameras.bin").is_file():
            binary.append(where)
    if len(found) > 1:
        raise InputError(f"{folder} holds {len(found)} camera files ({', '.join(f[2] for f in found)}): which one "
                         "calibrates the masks is ambiguous; keep one and move the others out")  # fmt: skip
    if not found and binary:
        raise InputError(f"{binary[0]} holds a binary COLMAP model (.bin), which artiseg does not read; convert it "
                         f"to text: colmap model_converter --input_path {binary[0]} --output_path {binary[0]} "
                         "--output_type TXT")  # fmt: skip
    if not found:
        raise InputError(f"{folder} has no camera file: cameras.json, transforms.json (NeRF), or COLMAP's "
                         "cameras.txt + images.txt beside the masks or in sparse/0/ (see the README)")  # fmt: skip
    fmt, path, _ = found[0]
    if fmt is CameraFormat.COLMAP:
        for need, other in (("cameras.txt", "images.txt"), ("images.txt", "cameras.txt")):
            if not (path / need).is_file():
                raise InputError(f"{path / other} has no {need} beside it: a COLMAP text model is both files "
                                 "(cameras.txt: the intrinsics, images.txt: the poses)")  # fmt: skip
    return fmt, path


def read_camera_file(folder: str | Path) -> CameraFile:
    """The camera file of a silhouette folder (:func:`find_camera_file`), read and converted to OpenCV, with the
    carve box."""
    folder = Path(folder)
    fmt, path = find_camera_file(folder)
    if fmt is CameraFormat.JSON:
        return _read_cameras_json(path)
    if fmt is CameraFormat.COLMAP:
        names, rt, intrinsics, sizes = _read_colmap(path)
        bounds, resolution = _read_grid(folder, path / "images.txt", None)
        return CameraFile(fmt, path / "images.txt", names, rt, sizes, bounds, resolution, intrinsics)
    meta = read_json(path, "a NeRF camera file (transforms.json)")
    names, rt, intrinsics, sizes = _read_transforms(path, meta)
    bounds, resolution = _read_grid(folder, path, meta)
    return CameraFile(fmt, path, names, rt, sizes, bounds, resolution, intrinsics)


# ----------------------------------------------------------------------------------------------------------------
# The carve box
# ----------------------------------------------------------------------------------------------------------------


def _box(meta: object, path: Path) -> tuple[Tensor, Tensor]:
    """``bounds`` and ``resolution`` of a JSON object (``cameras.json``, ``grid.json``, ``transforms.json``)."""
    box = {}
    for key, form in (("bounds", "[[x0, y0, z0], [x1, y1, z1]]"), ("resolution", "[D, H, W]")):
        try:
            box[key] = torch.from_numpy(np.asarray(meta[key], dtype=np.float64))  # type: ignore[index]
        except (KeyError, TypeError):
            raise InputError(f"{path} has no {key!r} ({form}); see the README") from None
        except (ValueError, OverflowError):
            raise InputError(f"{path}: {key!r} must be numbers, {form}, got {meta[key]!r:.80}") from None  # type: ignore[index]
    return box["bounds"], box["resolution"]


def _read_grid(folder: Path, source: Path, meta: object) -> tuple[Tensor, Tensor]:
    """The carve box beside a COLMAP model or a ``transforms.json`` (``meta``, which may hold it itself)."""
    grid = folder / GRID_FILE
    inline = isinstance(meta, dict) and ("bounds" in meta or "resolution" in meta)
    if inline and grid.exists():
        raise InputError(f"{folder} gives the carve box twice, in {source.name} and in {GRID_FILE}: keep one")
    if inline:
        return _box(meta, source)
    if not grid.is_file():
        raise InputError(f"{folder} has no {GRID_FILE}: {source.name} holds no carve box, so write one beside it, "
                         '{"bounds": [[x0, y0, z0], [x1, y1, z1]], "resolution": [D, H, W]} in the cameras\' world '
                         "units (see the README)")  # fmt: skip
    return _box(read_json(grid, "a carve box (grid.json)"), grid)


# ----------------------------------------------------------------------------------------------------------------
# cameras.json
# ----------------------------------------------------------------------------------------------------------------


def _read_cameras_json(meta_path: Path) -> CameraFile:
    def invalid(err: Exception) -> InputError:
        return InputError(f"{meta_path} is not a valid camera file ({err.__class__.__name__}: {err}); see the README")

    folder = meta_path.parent
    if (folder / GRID_FILE).exists():
        raise InputError(f"{folder} gives the carve box twice, in cameras.json and in {GRID_FILE}: keep one")
    meta = read_json(meta_path, "a camera file (JSON; see the README)")
    try:
        cams = meta["cameras"]
    except (KeyError, TypeError) as err:
        raise invalid(err) from None
    if isinstance(cams, list) and not cams:
        raise InputError(f"{meta_path} lists no cameras; carving needs at least one (see the README)")
    if not isinstance(cams, list):
        raise invalid(TypeError("'cameras' must be a list"))
    k_list, rt_list, names = [], [], []
    for n, cam in enumerate(cams):
        name = str(cam.get("name", f"#{n}")) if isinstance(cam, dict) else f"#{n}"
        parts = {}
        for key, shape in (("K", (3, 3)), ("R", (3, 3)), ("t", (3,))):
            try:
                value = np.asarray(cam[key], dtype=np.float64)
            except (ValueError, KeyError, TypeError) as err:
                raise InputError(f"{meta_path}: camera {name!r} has no valid {key!r} ({err.__class__.__name__}: "
                                 f"{err}); see the README") from None  # fmt: skip
            if value.size != int(np.prod(shape)):  # nested or flat, any layout of the right count (t as 3x1 too)
                want = "x".join(map(str, shape))
                raise InputError(f"{meta_path}: camera {name!r} has a {key!r} of shape {value.shape}; it must "
                                 f"be {want} (see the README)")  # fmt: skip
            parts[key] = value.reshape(shape)
        if "name" not in cam:
            raise InputError(f"{meta_path}: camera {name} has no 'name' (the folder of its masks)")
        if not isinstance(cam["name"], str) or name in ("", ".", "..") or "/" in name or "\\" in name:
            raise InputError(f"{meta_path}: camera name {cam['name']!r} is not the name of a folder beside "
                             "cameras.json (one name, no path)")  # fmt: skip
        if name in names:
            raise InputError(
                f"{meta_path}: two cameras are named {name!r}; each camera needs its own name (and folder)"
            )
        k_list.append(parts["K"])
        rt_list.append(np.concatenate([parts["R"], parts["t"][:, None]], axis=1))
        names.append(name)
    intrinsics = tuple(_Pinhole(k[0, 0], k[1, 1], k[0, 2], k[1, 2], full=k) for k in k_list)
    bounds, resolution = _box(meta, meta_path)
    return CameraFile(CameraFormat.JSON, meta_path, tuple(names), torch.from_numpy(np.stack(rt_list)),
                      (None,) * len(names), bounds, resolution, intrinsics)  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------
# COLMAP
# ----------------------------------------------------------------------------------------------------------------

# model: (parameter names, how many are distortion); the accepted ones are pinholes, with their distortion zero
_COLMAP_MODELS = {
    "SIMPLE_PINHOLE": ("f cx cy", 0),
    "PINHOLE": ("fx fy cx cy", 0),
    "SIMPLE_RADIAL": ("f cx cy k", 1),
    "RADIAL": ("f cx cy k1 k2", 2),
    "OPENCV": ("fx fy cx cy k1 k2 p1 p2", 4),
}
_COLMAP_OTHERS = ("OPENCV_FISHEYE", "FULL_OPENCV", "FOV", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE",
                  "THIN_PRISM_FISHEYE", "RAD_TAN_THIN_PRISM_FISHEYE")  # fmt: skip
_UNDISTORT = ("undistort the masks first (colmap image_undistorter writes them with a PINHOLE model), since "
              "carving projects through a pinhole")  # fmt: skip


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """``(line number, text)`` of a COLMAP text file, without its comment lines (``#``), empty lines kept (an image's
    points line may be empty)."""
    with reading(path, "a COLMAP text file"):
        text = path.read_bytes().decode("utf-8")
    return [(n, line.strip()) for n, line in enumerate(text.splitlines(), 1) if not line.lstrip().startswith("#")]


def _numbers(tokens: Sequence[str], path: Path, line: int, what: str) -> list[float]:
    try:
        values = [float(v) for v in tokens]
    except ValueError:
        raise InputError(f"{path} line {line}: {what} must be numbers, got {' '.join(tokens)!r:.100}") from None
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"{path} line {line}: {what} hold NaN or infinite values")
    return values


def _max_shift(fx: float, fy: float, cx: float, cy: float, w: int, h: int, k: Sequence[float], p: Sequence[float]) -> float:  # fmt: skip
    """An upper bound of the pixels that radial ``k`` (``k1 r^2 + k2 r^4 + ...``) and tangential ``p`` distortion
    move any point of a ``w x h`` image: each term grows with ``|x|`` and ``|y|``, so the farthest corner bounds it."""
    x = max(abs(0 - cx), abs(w - cx)) / fx
    y = max(abs(0 - cy), abs(h - cy)) / fy
    r2 = x * x + y * y
    radial = sum(abs(kk) * r2 ** (i + 1) for i, kk in enumerate(k))
    p1, p2 = (abs(v) for v in (list(p) + [0.0, 0.0])[:2])
    dx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    dy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return max(abs(fx) * dx, abs(fy) * dy)


def _read_colmap(model: Path) -> tuple[tuple[str, ...], Tensor, tuple[_Pinhole, ...], tuple[tuple[int, int], ...]]:
    cam_path, img_path = model / "cameras.txt", model / "images.txt"
    intrinsics: dict[int, tuple[_Pinhole, tuple[int, int]]] = {}
    for line, text in _data_lines(cam_path):
        if not text:
            continue
        tokens = text.split()
        if len(tokens) < 4:
            raise InputError(f"{cam_path} line {line}: a camera line is CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got "
                             f"{text!r:.100}")  # fmt: skip
        cid, model_name, width, height = _whole(tokens[0]), tokens[1], *(_whole(v) for v in tokens[2:4])
        if cid is None or width is None or height is None or width < 1 or height < 1:
            raise InputError(f"{cam_path} line {line}: CAMERA_ID, WIDTH and HEIGHT must be whole numbers (the size "
                             f"positive), got {' '.join(tokens[:4])!r}")  # fmt: skip
        if model_name not in _COLMAP_MODELS:
            other = " (a lens model a pinhole cannot hold: " + _UNDISTORT + ")" if model_name in _COLMAP_OTHERS else ""
            raise InputError(f"{cam_path} line {line}: camera model {model_name!r} is not one artiseg reads{other}; "
                             f"valid: {', '.join(_COLMAP_MODELS)}")  # fmt: skip
        names, n_dist = _COLMAP_MODELS[model_name]
        want = len(names.split())
        if len(tokens) - 4 != want:
            raise InputError(f"{cam_path} line {line}: a {model_name} camera has {want} parameters ({names}), got "
                             f"{len(tokens) - 4}")  # fmt: skip
        params = _numbers(tokens[4:], cam_path, line, "the parameters")
        if names.startswith("f "):
            fx = fy = params[0]
            cx, cy = params[1:3]
            dist = params[3:]
        else:
            fx, fy, cx, cy = params[:4]
            dist = params[4:]
        if fx <= 0 or fy <= 0:
            raise InputError(f"{cam_path} line {line}: camera {cid} has a focal length <= 0 ({fx:g}, {fy:g}), which "
                             "mirrors or flattens the image; COLMAP's focal lengths are positive pixels")  # fmt: skip
        k = dist if model_name != "OPENCV" else dist[:2]
        p = [] if model_name != "OPENCV" else dist[2:]
        shift = _max_shift(fx, fy, cx, cy, width, height, k, p)
        if shift > DISTORTION_PIXELS:
            raise InputError(f"{cam_path} line {line}: camera {cid} ({model_name}) has lens distortion "
                             f"({', '.join(names.split()[-n_dist:])} = {', '.join(f'{v:g}' for v in dist)}), which "
                             f"moves pixels by up to {shift:.3g}; {_UNDISTORT}")  # fmt: skip
        if cid in intrinsics:
            raise InputError(f"{cam_path} line {line}: two cameras have CAMERA_ID {cid}")
        intrinsics[cid] = (_Pinhole(fx, fy, cx - 0.5, cy - 0.5), (height, width))
    if not intrinsics:
        raise InputError(f"{cam_path} lists no cameras (CAMERA_ID MODEL WIDTH HEIGHT PARAMS[] lines)")
    lines = _data_lines(img_path)
    names_out: list[str] = []
    rts, pins, sizes = [], [], []
    i = 0
    while i < len(lines):
        line, text = lines[i]
        i += 1
        if not text:
            continue
        tokens = text.split()
        if len(tokens) != 10:
            raise InputError(f"{img_path} line {line}: an image line is IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME "
                             f"(10 fields, a name without spaces), got {len(tokens)} fields: {text!r:.100}")  # fmt: skip
        if i < len(lines):  # the points line: POINTS2D[] as (X, Y, POINT3D_ID), empty where there are none
            pline, points = lines[i]
            i += 1
            ptoks = points.split()
            if len(ptoks) % 3 or not all(_is_number(v) for v in ptoks):
                raise InputError(f"{img_path} line {pline}: the line after an image line is its 2-D points, triples "
                                 "X Y POINT3D_ID (an empty line where there are none); this one is not, so each "
                                 f"image line needs a points line after it, got {points!r:.80}")  # fmt: skip
        q = _numbers(tokens[1:5], img_path, line, "QW QX QY QZ")
        t = _numbers(tokens[5:8], img_path, line, "TX TY TZ")
        norm = math.sqrt(sum(v * v for v in q))
        if abs(norm - 1) > 2e-3:
            raise InputError(f"{img_path} line {line}: the quaternion QW QX QY QZ = {' '.join(tokens[1:5])} has norm "
                             f"{norm:.4g}; COLMAP writes unit quaternions (w first): check the columns")  # fmt: skip
        cid = _whole(tokens[8])
        if cid not in intrinsics:
            raise InputError(f"{img_path} line {line}: image {tokens[9]!r} names CAMERA_ID {tokens[8]}, which "
                             f"cameras.txt does not list (it has {', '.join(map(str, sorted(intrinsics)))})")  # fmt: skip
        name = _image_name(tokens[9], img_path, line)
        if name in names_out:
            raise InputError(f"{img_path} line {line}: two images are named {tokens[9]!r} (extension dropped: "
                             f"{name!r}); each camera needs its own image name")  # fmt: skip
        names_out.append(name)
        rts.append(opencv_from_colmap(q, t))
        pins.append(intrinsics[cid][0])  # type: ignore[index]
        sizes.append(intrinsics[cid][1])  # type: ignore[index]
    if not names_out:
        raise InputError(f"{img_path} lists no images; carving needs at least one camera")
    return tuple(names_out), torch.from_numpy(np.stack(rts)), tuple(pins), tuple(sizes)


def _whole(text: str) -> int | None:
    """``text`` as a whole number, or None."""
    try:
        return whole_number(int(text))
    except ValueError:
        return None


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _image_name(raw: str, path: Path, line: int | str) -> str:
    """An image name of a camera file as a path inside the folder: ``/``-separated, ``./`` dropped, its image
    extension dropped; refuses names that leave the folder."""
    where = f"{path} line {line}" if isinstance(line, int) else f"{path}: {line}"
    text = raw.replace("\\", "/")
    pure = PurePosixPath(text)
    parts = [p for p in pure.parts if p != "."]
    if not text or pure.is_absolute() or ".." in parts or not parts or text.endswith("/"):
        raise InputError(f"{where}: image name {raw!r} is not a path inside the silhouette folder (no absolute "
                         "path, no '..'); name the masks relative to the folder")  # fmt: skip
    name = PurePosixPath(*parts)
    if name.suffix.lower() in _IMAGE_SUFFIXES:
        name = name.with_suffix("")
    return name.as_posix()


# ----------------------------------------------------------------------------------------------------------------
# NeRF transforms.json
# ----------------------------------------------------------------------------------------------------------------

_NERF_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
_NERF_DISTORTION = ("k1", "k2", "k3", "k4", "p1", "p2")


def _read_transforms(
    path: Path, meta: object
) -> tuple[tuple[str, ...], Tensor, tuple[_Pinhole, ...], tuple[tuple[int, int] | None, ...]]:
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise InputError(f"{path} is not a NeRF camera file: it needs a list 'frames' of "
                         "{'file_path', 'transform_matrix'} (see the README)")  # fmt: skip
    if not meta["frames"]:
        raise InputError(f"{path} lists no frames (cameras); carving needs at least one")
    names, rts, pins, sizes = [], [], [], []
    for n, frame in enumerate(meta["frames"]):
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
            raise InputError(f"{path}: frame {n} has no 'file_path' (the image of this camera)")
        raw = frame["file_path"]
        who = f"frame {n} ({raw!r})"
        name = _image_name(raw, path, who)  # relative to the json, which lies in the folder
        if name in names:
            raise InputError(f"{path}: two frames name the image {name!r}; each camera needs its own image")
        try:
            m = np.asarray(frame["transform_matrix"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"{path}: {who} has no valid 'transform_matrix' ({err.__class__.__name__}: {err}); it "
                             "is the 4x4 camera-to-world matrix") from None  # fmt: skip
        if m.shape not in ((4, 4), (3, 4)) or not np.isfinite(m).all():
            raise InputError(f"{path}: {who}'s transform_matrix must be 4x4 finite numbers (camera-to-world), got "
                             f"shape {m.shape}")  # fmt: skip
        if m.shape == (4, 4) and np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise InputError(f"{path}: {who}'s transform_matrix must end in the row (0, 0, 0, 1), got "
                             f"{m[3].tolist()}")  # fmt: skip
        rot = m[:3, :3]
        off = float(np.abs(rot.T @ rot - np.eye(3)).max())
        det = float(np.linalg.det(rot))
        if off > 2e-3 or det <= 0:
            raise InputError(f"{path}: {who}'s transform_matrix is not a rigid camera-to-world pose: its 3x3 block is "
                             f"no rotation (|R^T R - I| up to {off:.2g}, determinant {det:.3g}); remove any scale "
                             "from it (artiseg reads the world in the file's own units)")  # fmt: skip
        names.append(name)
        rts.append(opencv_from_nerf(m))
        pin, size = _nerf_intrinsics(meta, frame, path, who)
        pins.append(pin)
        sizes.append(size)
    return tuple(names), torch.from_numpy(np.stack(rts)), tuple(pins), tuple(sizes)


def _nerf_intrinsics(meta: dict, frame: dict, path: Path, who: str) -> tuple[_Pinhole, tuple[int, int] | None]:
    """One frame's intrinsics: its own keys over the file's global ones."""

    def get(key: str) -> object:
        return frame.get(key, meta.get(key))

    def number(key: str, *, positive: bool = False) -> float | None:
        value = get(key)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InputError(f"{path}: {who}: {key!r} must be a number, got {value!r:.40}")
        if positive and value <= 0:
            raise InputError(f"{path}: {who}: {key!r} is {value:g}; a focal length (and an image size) must be > 0, "
                             "positive pixels")  # fmt: skip
        return float(value)

    model = get("camera_model")
    if model is not None and model not in _NERF_MODELS:
        raise InputError(f"{path}: {who}: camera model {model!r} is not a pinhole artiseg reads ({_UNDISTORT}); "
                         f"valid: {', '.join(_NERF_MODELS)}")  # fmt: skip
    fx, fy = number("fl_x", positive=True), number("fl_y", positive=True)
    cx, cy = number("cx"), number("cy")
    w, h = number("w", positive=True), number("h", positive=True)
    angles = {}
    for key in ("camera_angle_x", "camera_angle_y"):
        a = number(key)
        if a is not None and not 0 < a < math.pi:
            raise InputError(f"{path}: {who}: {key!r} is {a:g} rad; a field of view is between 0 and pi, exclusive "
                             "(a focal length > 0)")  # fmt: skip
        angles[key] = a
    if fx is None and angles["camera_angle_x"] is None:
        raise InputError(f"{path}: {who} has no focal length: give 'fl_x' (pixels) or 'camera_angle_x' (radians), "
                         "for the file or the frame")  # fmt: skip
    size = None
    if (w is None) != (h is None):
        raise InputError(f"{path}: {who} gives one of 'w' and 'h' but not the other; give both or neither")
    if w is not None and h is not None:
        if w != int(w) or h != int(h):
            raise InputError(f"{path}: {who}: 'w' and 'h' must be whole pixels, got {w:g} x {h:g}")
        size = (int(h), int(w))
    dist = {k: number(k) for k in _NERF_DISTORTION if get(k) is not None}
    if any(dist.values()):
        shift = math.inf  # without the image size no bound: only zeros pass
        if size is not None:
            height, width = size
            f_x = fx if fx is not None else 0.5 * width / math.tan(0.5 * angles["camera_angle_x"])  # type: ignore[operator]
            f_y = fy if fy is not None else f_x
            ks = [dist.get(k) or 0.0 for k in ("k1", "k2", "k3", "k4")]
            ps = [dist.get(k) or 0.0 for k in ("p1", "p2")]
            shift = _max_shift(f_x, f_y, width / 2 if cx is None else cx, height / 2 if cy is None else cy,
                               width, height, ks, ps)  # fmt: skip
        if shift > DISTORTION_PIXELS:
            shown = ", ".join(f"{k} = {v:g}" for k, v in dist.items() if v)
            raise InputError(f"{path}: {who} has lens distortion ({shown}), which moves pixels by up to {shift:.3g}; "
                             f"{_UNDISTORT}")  # fmt: skip
    pin = _Pinhole(fx, fy, None if cx is None else cx - 0.5, None if cy is None else cy - 0.5,
                   angles["camera_angle_x"], angles["camera_angle_y"])  # fmt: skip
    return pin, size


# ----------------------------------------------------------------------------------------------------------------
# Writers
# ----------------------------------------------------------------------------------------------------------------


def _fmt(v: float) -> str:
    return repr(float(v))  # the shortest text that reads back as the same float64


def write_camera_file(
    folder: str | Path, cameras: Cameras, bounds: Tensor, resolution: Tensor, *, camera_format: str | CameraFormat,
    names: Sequence[str] | None = None,
) -> list[Path]:  # fmt: skip
    """Write the camera file of ``cameras`` (and the carve box) into ``folder``, in ``camera_format``; each file is
    written atomically.

    ``names`` (default ``cameras.names``, else ``cam0``, ``cam1``, ...) name the cameras' mask folders; COLMAP and
    NeRF files name their images ``<name>.png``, which maps to that folder (the image extension dropped). COLMAP's
    model goes into ``sparse/0/`` (``cameras.txt``, ``images.txt``, an empty ``points3D.txt``), with ``grid.json``
    beside the masks; NeRF's ``transforms.json`` holds the box itself.

    Returns:
        The files written.
    """
    fmt = CameraFormat.parse(camera_format)
    folder = Path(folder)
    names = list(names if names is not None else cameras.names or [f"cam{c}" for c in range(cameras.count)])
    if len(names) != cameras.count:
        raise InputError(f"{len(names)} names for {cameras.count} cameras")
    for n in names:  # each names a folder inside ``folder``, as the readers take it
        plain = "/" not in n and "\\" not in n
        if _image_name(n, folder, "names") != n or (fmt is CameraFormat.JSON and not plain) or n in ("sparse",):
            raise InputError(f"camera name {n!r} cannot name its mask folder in {fmt.value} (a path inside the "
                             "folder without an image extension; cameras.json: one name, no path; not 'sparse')")  # fmt: skip
    if len(set(names)) != len(names):
        raise InputError(f"camera names repeat ({', '.join(names)}); each camera needs its own folder")
    k, rt = cameras.K.numpy(), cameras.Rt.numpy()
    h, w = cameras.image_size
    box = {"bounds": bounds.double().tolist(), "resolution": [int(v) for v in resolution.tolist()]}
    written = []

    def put(path: Path, text: str) -> None:
        with atomic_write(path, "w") as fh:
            fh.write(text)
        written.append(path)

    if fmt is CameraFormat.JSON:
        meta = {**box, "cameras": [
            {"name": n, "K": k[c].tolist(), "R": rt[c, :, :3].tolist(), "t": rt[c, :, 3].tolist()}
            for c, n in enumerate(names)
        ]}  # fmt: skip
        put(folder / "cameras.json", json.dumps(meta, indent=1) + "\n")
    elif fmt is CameraFormat.COLMAP:
        model = folder / "sparse" / "0"
        cams = ["# Camera list with one line of data per camera:",
                "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]", f"# Number of cameras: {cameras.count}"]  # fmt: skip
        imgs = ["# Image list with two lines of data per image:",
                "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {cameras.count}"]  # fmt: skip
        for c, n in enumerate(names):
            fx, fy, cx, cy = k[c, 0, 0], k[c, 1, 1], k[c, 0, 2] + 0.5, k[c, 1, 2] + 0.5  # COLMAP: corner at 0
            cams.append(" ".join([str(c + 1), "PINHOLE", str(w), str(h), *map(_fmt, (fx, fy, cx, cy))]))
            q, t = colmap_from_opencv(rt[c])
            imgs.append(" ".join([str(c + 1), *map(_fmt, q), *map(_fmt, t), str(c + 1), f"{n}.png"]))
            imgs.append("")  # no 2-D points
        put(model / "cameras.txt", "\n".join(cams) + "\n")
        put(model / "images.txt", "\n".join(imgs) + "\n")
        put(model / "points3D.txt", "# 3D point list (none: artiseg writes cameras only)\n")
        put(folder / GRID_FILE, json.dumps(box) + "\n")
    else:
        frames = [{
            "file_path": f"{n}.png", "transform_matrix": nerf_from_opencv(rt[c]).tolist(),
            "fl_x": float(k[c, 0, 0]), "fl_y": float(k[c, 1, 1]),
            "cx": float(k[c, 0, 2] + 0.5), "cy": float(k[c, 1, 2] + 0.5),  # nerfstudio: corner at 0
        } for c, n in enumerate(names)]  # fmt: skip
        meta = {"camera_model": "PINHOLE", "w": int(w), "h": int(h), **box, "frames": frames}
        put(folder / "transforms.json", json.dumps(meta, indent=1) + "\n")
    return written
