"""Silhouette files: masks and their cameras, from one ``.npz`` or a folder (the formats are in the README)."""

from __future__ import annotations

import logging
import os
import warnings
import zipfile
from pathlib import Path, PurePosixPath

import numpy as np
import torch
from torch import Tensor

from ..config.carve import CarveOptions
from ..config.voxelize import VoxelizeOptions
from ..errors import InputError, InputTypeError
from ..io.readers import native, read_npz, reading
from ..io.staging import staged_folder
from ..io.surfaces import is_surface_folder
from ..io.surfaces import natural_key as _natural  # frame 2 before frame 10, as for mesh folders
from ..io.volumes import VolumeSequence, load_volumes
from .camera_files import CameraFile, CameraFormat, read_camera_file, write_camera_file
from .cameras import Cameras
from .carving import carve as carve_hulls
from .voxelize import voxelize_files

__all__ = ["is_silhouettes", "load_silhouettes", "load_sequence", "save_silhouette_folder", "check_output_folder"]

log = logging.getLogger("artiseg")


def load_silhouettes(path: str | Path) -> tuple[Tensor, Cameras, Tensor, Tensor]:
    """Read silhouettes and calibration from an ``.npz`` or a folder.

    ``.npz``: ``masks`` ``(T, C, H, W)``, ``K`` ``(C, 3, 3)``, ``Rt`` ``(C, 3, 4)``, ``bounds`` ``(2, 3)``,
    ``resolution`` ``(3,)``.

    Folder: one camera file (:mod:`~artiseg.hull.camera_files`: ``cameras.json``, COLMAP's ``cameras.txt`` +
    ``images.txt``, or NeRF's ``transforms.json``) and the masks, either one subfolder per camera (named as its
    image, extension dropped) holding one binary mask image per frame (sorted by the numbers in their names; the
    same names in every folder), or one subfolder per frame holding every camera's mask under its image name.
    ``cameras.json``::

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
    rig = read_camera_file(folder)
    frames = _mask_paths(folder, rig)
    masks = _read_masks(folder, frames, rig.names)
    h, w = masks.shape[-2:]
    for c, size in enumerate(rig.sizes):
        if size is not None and size != (h, w):
            raise InputError(f"{rig.path}: camera {rig.names[c]!r} is {size[1]}x{size[0]} pixels (w x h) but its "
                             f"masks ({frames[c][0].relative_to(folder)}, ...) are {w}x{h}; save the masks at the "
                             "calibration's size, or scale the intrinsics with them")  # fmt: skip
    return masks, rig.cameras((int(h), int(w))), rig.bounds, rig.resolution


def _mask_files(directory: Path, cache: dict[Path, dict[str, list[Path]]]) -> dict[str, list[Path]]:
    """The mask images of ``directory`` by their names without extension (hidden files skipped)."""
    if directory not in cache:
        found: dict[str, list[Path]] = {}
        if directory.is_dir():
            for p in directory.iterdir():
                if p.suffix.lower() in _MASK_SUFFIXES and not p.name.startswith(".") and p.is_file():
                    found.setdefault(p.stem, []).append(p)
        cache[directory] = found
    return cache[directory]


def _mask_paths(folder: Path, rig: CameraFile) -> list[list[Path]]:
    """The mask files ``[camera][frame]`` of a folder, in one of two layouts:

    - one folder per camera, named as its image (``cam0/`` for ``cam0`` or ``cam0.png``), holding one mask per
      frame under the same names in every camera's folder, in the order of the numbers in them;
    - one folder per frame (in the order of the numbers in their names), each holding every camera's mask under its
      image name (``0007/cam0.png``; a COLMAP or NeRF model names the images of one frame).
    """
    names, source = rig.names, rig.path.name
    if all((folder / n).is_dir() for n in names):
        return _per_camera(folder, names, source)
    cache: dict[Path, dict[str, list[Path]]] = {}

    def mask(frame: Path, name: str) -> list[Path]:
        return _mask_files((frame / name).parent, cache).get(PurePosixPath(name).name, [])

    candidates = [d for d in folder.iterdir() if d.is_dir() and not d.name.startswith(".")]
    frame_dirs = sorted((d for d in candidates if any(mask(d, n) for n in names)), key=lambda d: (_natural(d), d.name))
    if not frame_dirs and any(mask(folder, n) for n in names):
        frame_dirs = [folder]  # one frame: the masks beside the camera file
    missing = [n for n in names if not (folder / n).is_dir()]
    if not frame_dirs or len(missing) < len(names):
        shown = ", ".join(repr(n) for n in missing[:5]) + (", ..." if len(missing) > 5 else "")
        raise InputError(f"camera(s) {shown} of {source} match no masks: there is no folder {folder / missing[0]} (one "
                         f"mask per frame) and no frame folder holds {missing[0]}.png; give every camera a folder "
                         "named as its image (extension dropped), or every frame a folder of its own holding the "
                         "masks under the images' names")  # fmt: skip
    out: list[list[Path]] = [[] for _ in names]
    for d in frame_dirs:
        for c, n in enumerate(names):
            found = mask(d, n)
            if len(found) > 1:
                raise InputError(f"{d}: camera {n!r} has {len(found)} masks ({', '.join(p.name for p in found)}); "
                                 "keep one")  # fmt: skip
            if not found:
                raise InputError(f"frame folder {d} lacks the mask of camera {n!r} ({n}.png); every frame needs one "
                                 "mask per camera")  # fmt: skip
            out[c].append(found[0])
    return out


def _per_camera(folder: Path, names: tuple[str, ...], source: str) -> list[list[Path]]:
    frames: list[list[Path]] = []
    for name in names:
        sub = folder / name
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
    # a folder beside the cameras that holds the same frames is a camera that the camera file forgot; other folders
    # (previews, exports, hidden ones) are not cameras
    listed = {PurePosixPath(n).parts[0] for n in names}
    unlisted = sorted(
        d.name for d in folder.iterdir()
        if d.is_dir() and not d.name.startswith(".") and d.name not in listed and stems[0]
        and sorted(p.name for p in d.iterdir() if p.suffix.lower() in _MASK_SUFFIXES) == sorted(stems[0])
    )  # fmt: skip
    if unlisted:
        raise InputError(f"{folder}: folder(s) {', '.join(unlisted)} hold the same frames as the cameras but "
                         f"{source} has no camera of that name; add their calibration or move them out")  # fmt: skip
    return frames


def _read_masks(folder: Path, frames: list[list[Path]], names: tuple[str, ...]) -> Tensor:
    """The masks ``(T, C, H, W)`` bool of the files ``[camera][frame]``, each checked to be binary."""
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
                first = f[0].name if f[0].parent == p.parent else f[0].relative_to(folder).as_posix()
                raise InputError(f"{p} is {a.shape[1]}x{a.shape[0]} pixels but {first} of the same camera is "
                                 f"{row[0].shape[1]}x{row[0].shape[0]}; every mask of a camera needs one size")  # fmt: skip
            row.append(a > 0)
        images.append(np.stack(row))
    shapes = [im.shape[1:] for im in images]
    if len(set(shapes)) > 1:
        other = next(i for i, shape in enumerate(shapes) if shape != shapes[0])
        raise InputError(f"mask images differ in size between cameras: {names[0]!r} has {shapes[0][1]}x{shapes[0][0]} "
                         f"pixels but {names[other]!r} {shapes[other][1]}x{shapes[other][0]}; every camera's images "
                         "need one size (the calibration's)")  # fmt: skip
    return torch.from_numpy(np.stack(images, axis=1))


def save_silhouette_folder(
    folder: str | Path, masks: Tensor, cameras: Cameras, bounds: Tensor, resolution: Tensor, *,
    camera_format: str | CameraFormat = CameraFormat.JSON,
) -> Path:  # fmt: skip
    """Write silhouettes as a folder that :func:`load_silhouettes` reads: one folder of PNG masks (0/255) per camera
    (``cam0/0000.png``, ...; the cameras' names where they have them) and the camera file in ``camera_format``
    (:func:`~artiseg.hull.camera_files.write_camera_file`).

    The folder is built in a hidden folder beside it and renamed into place, so an interrupted write leaves nothing;
    ``folder`` must not exist or be empty.

    Args:
        folder: the output folder.
        masks: ``(T, C, H, W)`` bool.
        cameras: C cameras of ``(H, W)`` images.
        bounds: ``(2, 3)`` world box; resolution: ``(3,)`` voxels.
        camera_format: ``"json"``, ``"colmap"`` or ``"nerf"``.

    Returns:
        The folder.
    """
    from PIL import Image

    fmt = CameraFormat.parse(camera_format)
    masks = torch.as_tensor(masks)
    if masks.ndim != 4 or masks.shape[1] != cameras.count or tuple(masks.shape[-2:]) != cameras.image_size:
        raise InputError(f"masks must be (T, C, H, W) = (T, {cameras.count}, {cameras.image_size[0]}, "
                         f"{cameras.image_size[1]}) for these cameras, got {tuple(masks.shape)}")  # fmt: skip
    folder = Path(folder)
    check_output_folder(folder)
    names = list(cameras.names or [f"cam{c}" for c in range(cameras.count)])
    digits = max(4, len(str(masks.shape[0] - 1)))
    with staged_folder(folder, replace="all", label="silhouettes") as stage:
        write_camera_file(stage, cameras, bounds, resolution, camera_format=fmt, names=names)
        for c, name in enumerate(names):
            (stage / name).mkdir(parents=True)
            for t in range(masks.shape[0]):
                # the staging folder is published whole or not at all, so each image needs no atomic write
                Image.fromarray(masks[t, c].cpu().numpy().astype(np.uint8) * 255).save(
                    stage / name / f"{t:0{digits}d}.png"
                )
    return folder


def check_output_folder(folder: str | Path) -> Path:
    """Before the work: ``folder`` is new or an empty folder (a silhouette folder is written whole, never mixed
    with other files)."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{folder} is a file; the silhouettes are a folder: choose another name")
    if folder.is_dir() and any(folder.iterdir()):
        raise InputError(f"{folder} is not empty; the silhouettes go into a new or empty folder: choose another or "
                         "empty it")  # fmt: skip
    return folder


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
