"""Silhouette files: masks and their cameras, from one ``.npz`` or a folder (the formats are in the README)."""

from __future__ import annotations

import logging
import os
import warnings
import zipfile
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..config.carve import CarveOptions
from ..config.voxelize import VoxelizeOptions
from ..errors import InputError, InputTypeError
from ..io.readers import native, read_json, read_npz, reading
from ..io.surfaces import is_surface_folder
from ..io.surfaces import natural_key as _natural  # frame 2 before frame 10, as for mesh folders
from ..io.volumes import VolumeSequence, load_volumes
from .cameras import Cameras
from .carving import carve as carve_hulls
from .voxelize import voxelize_files

__all__ = ["is_silhouettes", "load_silhouettes", "load_sequence"]

log = logging.getLogger("artiseg")


def load_silhouettes(path: str | Path) -> tuple[Tensor, Cameras, Tensor, Tensor]:
    """Read silhouettes and calibration from an ``.npz`` or a folder.

    ``.npz``: ``masks`` ``(T, C, H, W)``, ``K`` ``(C, 3, 3)``, ``Rt`` ``(C, 3, 4)``, ``bounds`` ``(2, 3)``,
    ``resolution`` ``(3,)``.

    Folder: ``cameras.json`` and one subfolder per camera (named as in the JSON) holding one binary mask image
    per frame (PNG, sorted by name; the same names in every folder)::

        {"bounds": [[x0, y0, z0], [x1, y1, z1]], "resolution": [D, H, W],
         "cameras": [{"name": "cam0", "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                      "R": [[...], [...], [...]], "t": [tx, ty, tz]}, ...]}

    Images must be binary (0/1 or 0/255, any channel count); anything else is refused with the fix.

    Returns:
        ``masks`` ``(T, C, H, W)`` bool, the :class:`Cameras`, ``bounds`` and ``resolution``.
    """
    if not isinstance(path, (str, os.PathLike)):
        raise InputTypeError(f"path must be a file or folder name, got {type(path).__name__}")
    path = Path(path)
    if path.is_dir():
        return _load_folder(path)
    arrays = read_npz(path)
    missing = [k for k in ("masks", "K", "Rt", "bounds", "resolution") if k not in arrays]
    if missing:
        raise InputError(
            f"{path} lacks key(s) {', '.join(missing)} of a silhouette file (found {', '.join(sorted(arrays))})"
        )
    for key in ("masks", "K", "Rt", "bounds", "resolution"):
        if arrays[key].dtype.kind not in ("biuf" if key == "masks" else "iuf"):
            raise InputError(f"{path}: {key} must hold numbers, got dtype {arrays[key].dtype}")
    masks = torch.from_numpy(arrays["masks"])
    if masks.ndim != 4:
        raise InputError(f"{path}: masks must be (T, C, H, W), got shape {tuple(masks.shape)}")
    cameras = Cameras(torch.from_numpy(arrays["K"]), torch.from_numpy(arrays["Rt"]), tuple(masks.shape[-2:]))
    return masks, cameras, torch.from_numpy(arrays["bounds"]), torch.from_numpy(arrays["resolution"])


_MASK_SUFFIXES = (".png", ".bmp", ".tif", ".tiff", ".pgm")


def _mask_channels(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """The brightest colour channel ``(H, W)`` of an image file and its alpha channel (None without one); palette
    images through their palette, other colour models (CMYK, ...) through RGB."""
    from PIL import Image

    # a damaged or foreign file (a bad header, a truncated stream, a decompression bomb) is refused in one line;
    # Pillow's warnings about metadata it skips (corrupt EXIF) stay quiet: the pixels are all a mask needs
    with reading(path, "an image"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with Image.open(path) as im:
            if im.mode in ("P", "PA"):
                im = im.convert("RGBA")
            elif im.mode not in ("1", "L", "LA", "RGB", "RGBA", "I", "I;16", "I;16B", "I;16L", "F"):  # F: float
                im = im.convert("RGB")
            a = native(np.asarray(im), path)
            alpha = im.mode in ("LA", "RGBA")
    if not a.any() and _deep_colour_png(path):  # Pillow keeps the high byte of each 16-bit colour sample
        raise InputError(f"{path} is a 16-bit colour PNG that reads as all 0: its reader keeps only the high byte of "
                         "each sample, so 0/1 and 0/255 masks vanish; save the masks as 8-bit or 16-bit grey images")  # fmt: skip
    if alpha:
        return a[..., :-1].max(-1), a[..., -1]
    return (a.max(-1) if a.ndim == 3 else a), None


def _deep_colour_png(path: Path) -> bool:
    """Whether ``path`` is a PNG of 16-bit colour samples (its header's bit depth 16, colour type RGB or RGBA)."""
    with path.open("rb") as fh:
        head = fh.read(26)
    return head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) == 26 and head[24] == 16 and head[25] in (2, 6)


def _camera_masks(paths: list[Path]) -> list[np.ndarray]:
    """The masks of one camera's images: the alpha channels if they are transparent anywhere (a transparent
    background), the colours otherwise (decided per camera, so that an empty or full frame reads like the others)."""
    channels = [_mask_channels(p) for p in paths]
    has_alpha = [al is not None for _, al in channels]
    if any(has_alpha) and not all(has_alpha):
        raise InputError(f"{paths[0].parent}: some masks have an alpha channel and some do not; save them alike")
    # alpha is the mask if it is transparent anywhere (varying within a frame, or a fully transparent frame)
    use_alpha = all(has_alpha) and any(int(al.min()) < np.iinfo(al.dtype).max for _, al in channels)
    return [al if use_alpha else colour for colour, al in channels]  # type: ignore[misc]


def _load_folder(folder: Path) -> tuple[Tensor, Cameras, Tensor, Tensor]:
    meta_path = folder / "cameras.json"
    if not meta_path.is_file():
        raise InputError(f"{folder} has no cameras.json (see the README for its format)")

    def invalid(err: Exception) -> InputError:
        return InputError(f"{meta_path} is not a valid camera file ({err.__class__.__name__}: {err}); see the README")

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
    k, rt = torch.from_numpy(np.stack(k_list)), torch.from_numpy(np.stack(rt_list))
    box = {}
    for key, form in (("bounds", "[[x0, y0, z0], [x1, y1, z1]]"), ("resolution", "[D, H, W]")):
        try:
            box[key] = torch.from_numpy(np.asarray(meta[key], dtype=np.float64))
        except KeyError:
            raise InputError(f"{meta_path} has no {key!r} ({form}); see the README") from None
        except (ValueError, TypeError, OverflowError):
            raise InputError(f"{meta_path}: {key!r} must be numbers, {form}, got {meta[key]!r:.80}") from None
    bounds, resolution = box["bounds"], box["resolution"]
    frames: list[list[Path]] = []
    for name in names:
        sub = folder / name
        if not sub.is_dir():
            raise InputError(f"camera {name!r} of cameras.json has no folder {sub}")
        frames.append(
            sorted(
                (p for p in sub.iterdir() if p.suffix.lower() in _MASK_SUFFIXES and not p.name.startswith(".")),
                key=lambda p: (_natural(p), p.name),  # hidden files (macOS's ._ sidecars) are not masks
            )
        )
    stems = [[p.name for p in f] for f in frames]
    for name, f in zip(names, frames, strict=True):
        if not f:
            sub = folder / name
            lossy = any(p.suffix.lower() in (".jpg", ".jpeg") for p in sub.iterdir())
            raise InputError(f"{sub} holds no mask images ({', '.join(_MASK_SUFFIXES)})"
                             + ("; JPEG is lossy and blurs a mask's edge: save the masks as PNG" if lossy else ""))  # fmt: skip
    for name, s in zip(names, stems, strict=True):
        if s != stems[0]:
            lacking = sorted(set(stems[0]) ^ set(s))
            raise InputError(
                f"camera {name!r} and camera {names[0]!r} differ in frames: {', '.join(lacking[:5])}; every camera needs one mask per frame"
            )
    # a folder beside the cameras that holds the same frames is a camera that cameras.json forgot; other folders
    # (previews, exports, hidden ones) are not cameras
    unlisted = sorted(
        d.name for d in folder.iterdir()
        if d.is_dir() and not d.name.startswith(".") and d.name not in names and stems[0]
        and sorted(p.name for p in d.iterdir() if p.suffix.lower() in _MASK_SUFFIXES) == sorted(stems[0])
    )  # fmt: skip
    if unlisted:
        raise InputError(f"{folder}: folder(s) {', '.join(unlisted)} hold the same frames as the cameras but "
                         "cameras.json has no camera of that name; add their calibration or move them out")  # fmt: skip
    images = []
    for f in frames:
        row = []
        for p, a in zip(f, _camera_masks(f), strict=True):
            values = np.unique(a)
            fg = set(values.tolist()) - {0}
            if not fg <= {1, 255, 65535} or len(fg) > 1:
                raise InputError(
                    f"{p} is not binary (values {values[:6].tolist()}...): a mask holds 0 and one other value (1, 255 "
                    "or 65535); threshold it first, e.g. (image > 127) * 255"
                )
            if row and a.shape != row[0].shape:
                raise InputError(f"{p} is {a.shape[1]}x{a.shape[0]} pixels but {f[0].name} of the same camera is "
                                 f"{row[0].shape[1]}x{row[0].shape[0]}; every mask of a camera needs one size")  # fmt: skip
            row.append(a > 0)
        images.append(np.stack(row))
    shapes = [im.shape[1:] for im in images]
    if len(set(shapes)) > 1:
        other = next(i for i, shape in enumerate(shapes) if shape != shapes[0])
        raise InputError(f"mask images differ in size between cameras: {names[0]!r} has {shapes[0][1]}x{shapes[0][0]} "
                         f"pixels but {names[other]!r} {shapes[other][1]}x{shapes[other][0]}; every camera's images "
                         "need one size (the calibration's)")  # fmt: skip
    masks = torch.from_numpy(np.stack(images, axis=1))
    return masks, Cameras(k, rt, tuple(masks.shape[-2:]), names=tuple(names)), bounds, resolution


def is_silhouettes(path: str | Path) -> bool:
    """Whether ``path`` holds silhouettes (a folder, or an ``.npz`` with ``masks``) rather than volumes or surfaces (a
    folder of meshes or point clouds without ``cameras.json``); an ``.npz`` whose zip directory cannot be read is
    refused (:class:`~artiseg.errors.ResultFileError`)."""
    p = Path(path)
    if p.is_dir():
        return not is_surface_folder(p)
    if p.suffix.lower() == ".npz" and p.is_file() and zipfile.is_zipfile(p):
        with reading(p, "an .npz archive"), zipfile.ZipFile(p) as z:  # a damaged directory: refused in one line
            return "masks.npy" in z.namelist()
    return False


def load_sequence(
    path: str | Path, *, carve: CarveOptions | None = None, device: torch.device | str | None = None,
    progress: bool = False, voxelize: VoxelizeOptions | None = None,
) -> tuple[VolumeSequence, bool]:  # fmt: skip
    """The volume sequence of a file: volumes (:func:`~artiseg.io.volumes.load_volumes`), silhouettes
    (:func:`is_silhouettes`) carved into visual hulls with ``carve`` options (default: the defaults), or a folder
    of meshes or point clouds (:func:`~artiseg.io.surfaces.is_surface_folder`) voxelised with ``voxelize``
    options (default: the defaults; :func:`~artiseg.hull.voxelize.voxelize_files`).

    Args:
        path: volumes ``.npz`` / ``.npy``, silhouettes (``.npz`` with ``masks``, or a folder with ``cameras.json``),
            or a folder of one mesh or point cloud a frame.
        carve: options of the carve, for silhouettes.
        device: where the volumes go (and the carve runs); default: the CPU.
        progress: a progress bar while carving or voxelising.
        voxelize: options of the voxelisation, for meshes and point clouds.

    Returns:
        The sequence, and whether it was carved from silhouettes.
    """
    if is_surface_folder(path):
        seq = voxelize_files(path, options=voxelize, progress=progress)
        if device is not None:
            seq.volumes = seq.volumes.to(device)
        return seq, False
    if is_silhouettes(path):
        masks, cameras, bounds, resolution = load_silhouettes(path)
        if device is not None:
            masks = masks.to(device)
        return carve_hulls(masks, cameras, bounds, resolution, options=carve, progress=progress), True
    seq = load_volumes(path)
    if device is not None:
        seq.volumes = seq.volumes.to(device)
    return seq, False
