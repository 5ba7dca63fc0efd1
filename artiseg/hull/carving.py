"""Visual hulls: volumes carved from calibrated silhouettes (volume intersection, Martin & Aggarwal 1983).

The grid of a carve is given by a world box ``bounds`` ``(2, 3)`` (low and high corner) and ``resolution``
``(3,)`` voxels: ``spacing = (high - low) / resolution`` and voxel centres at ``low + (index + 0.5) * spacing``.
A voxel stays when its centre (or, with ``subsamples`` s, any of its s^3 sub-points) projects inside the
silhouette of every camera that sees it, allowing ``tolerance`` cameras to disagree. Cameras: :mod:`artiseg.hull.cameras`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from ..checks import machine_memory, whole_number
from ..config.carve import CarveOptions, OutsideImage, Unseen
from ..core.grid import unravel, world_from_voxel
from ..errors import InputError, InputTypeError
from ..io.volumes import VolumeSequence
from .cameras import Cameras, as_numbers, project

__all__ = ["carve", "subpoints"]

log = logging.getLogger("artiseg")


def subpoints(points: Tensor, spacing: Tensor, s: int) -> Tensor:
    """``(N, s^3, 3)`` sub-points of each voxel ``(N, 3)``, evenly inside it."""
    if s == 1:
        return points[:, None]
    off = (torch.arange(s, dtype=points.dtype, device=points.device) + 0.5) / s - 0.5
    grid = torch.stack(torch.meshgrid(off, off, off, indexing="ij"), -1).reshape(-1, 3)
    return points[:, None] + grid * spacing.to(points.dtype)


def carve(
    masks: Tensor,
    cameras: Cameras,
    bounds: Tensor,
    resolution: Tensor,
    *,
    options: CarveOptions | None = None,
    chunk: int = 65536,
    progress: bool = False,
) -> VolumeSequence:
    """Carve the visual hull of every frame.

    Args:
        masks: ``(T, C, H, W)`` bool silhouettes (True = object), on any device.
        cameras: C calibrated cameras whose images are ``(H, W)``.
        bounds: ``(2, 3)`` world box (low corner, high corner); resolution: ``(3,)`` voxels ``(D, H, W)``.
        options: :class:`CarveOptions`.
        chunk: voxels per batch (memory: T x C x chunk booleans).
        progress: show a progress bar on stderr (one step a batch).

    Returns:
        A :class:`~artiseg.io.volumes.VolumeSequence` of bool occupancy ``(T, D, H, W)`` on the masks' device.

    Raises:
        InputError: masks and cameras that disagree, an empty or inverted box, silhouettes all empty or all full,
            an object that no camera sees.
    """
    options, step = _check_options(options, cameras, chunk)
    masks = _as_masks(masks)
    per = _check_masks(masks, cameras, options)
    spacing, origin, shape = _grid(bounds, resolution, masks)
    home = masks.device
    if home.type == "mps":  # no float64 there: carve on the CPU, hand the hull back
        masks = masks.cpu()
    occupancy, seen_any, camera_sees = _intersect(masks, cameras, spacing, origin, shape, options, step, progress)
    _check_seen(seen_any, camera_sees, cameras, options)
    volumes = occupancy.reshape(masks.shape[0], *shape).to(home)
    _check_hulls(volumes, per, cameras)
    return VolumeSequence(volumes, spacing, origin)


def _intersect(
    masks: Tensor, cameras: Cameras, spacing: Tensor, origin: Tensor, shape: tuple[int, int, int],
    options: CarveOptions, step: int, progress: bool,
) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """The volume intersection itself, ``step`` voxels a batch on the masks' device: for every voxel of the grid
    ``shape`` (world centres ``origin + index * spacing``), whether it stays in each frame ``(T, V)``, whether any
    camera sees it ``(V,)``, and whether each camera sees any voxel ``(C,)`` (V voxels of the grid)."""
    t, c, h, w = masks.shape
    dev = masks.device
    total = shape[0] * shape[1] * shape[2]
    sp_d, org_d = spacing.to(dev), origin.to(dev)
    flat_masks = masks.reshape(t, c, h * w)
    occupancy = torch.zeros(t, total, dtype=torch.bool, device=dev)
    seen_any = torch.zeros(total, dtype=torch.bool, device=dev)
    camera_sees = torch.zeros(c, dtype=torch.bool, device=dev)
    batches = range(0, total, step)
    if progress:
        from tqdm.auto import tqdm

        batches = tqdm(batches, desc="artiseg carve", unit="batch", leave=False)
    for start in batches:
        flat = torch.arange(start, min(start + step, total), device=dev)
        index = unravel(flat, shape)  # (n, 3) voxel indices, C order
        centres = world_from_voxel(index.double(), sp_d, org_d)
        sub = subpoints(centres, sp_d, options.subsamples)  # (n, s, 3)
        n, s = sub.shape[:2]
        row, col, vis_d = project(sub.reshape(-1, 3), cameras)  # (C, n*s), on the masks' device
        pix = row * w + col
        inside = torch.gather(flat_masks, 2, pix.expand(t, -1, -1))  # (T, C, n*s)
        veto = vis_d & ~inside
        if options.outside_image is OutsideImage.CARVE:
            veto = veto | ~vis_d
        keep = veto.sum(1) <= options.tolerance  # (T, n*s)
        seen = vis_d.any(0)
        if options.unseen is Unseen.CARVE:
            keep = keep & seen
        occupancy[:, start : start + n] = keep.reshape(t, n, s).any(-1)
        seen_any[start : start + n] = seen.reshape(n, s).any(-1)
        camera_sees |= vis_d.any(1)
    return occupancy, seen_any, camera_sees


def _check_options(options: object, cameras: object, chunk: object) -> tuple[CarveOptions, int]:
    """The options (None: defaults; a dict of their fields), checked cameras, and the voxels a batch: ``chunk``
    over the sub-points a voxel (T x C x chunk booleans a batch, whatever the sub-points)."""
    if options is None:
        options = CarveOptions()
    elif isinstance(options, Mapping):
        options = CarveOptions(**options)
    elif not isinstance(options, CarveOptions):
        raise InputTypeError(f"options must be a CarveOptions (or a dict of its fields), got {type(options).__name__}")
    if not isinstance(cameras, Cameras):
        raise InputTypeError(
            f"cameras must be an artiseg.hull.Cameras(K, Rt, image_size), got {type(cameras).__name__}"
        )
    size = whole_number(chunk)
    if size is None or size < 1:
        raise InputError(f"chunk must be a whole number of voxels >= 1, got {chunk!r}")
    return options, max(1, size // options.subsamples**3)


def _check_masks(masks: Tensor, cameras: Cameras, options: CarveOptions) -> Tensor:
    """Masks ``(T, C, H, W)`` that fit the cameras and hold an object in every frame; returns the object pixels
    of every silhouette ``(T, C)``, and warns of silhouettes that cover their whole image border."""
    t, c, h, w = masks.shape
    if t == 0:
        raise InputError("masks hold no frames (T = 0)")
    if c != cameras.count:
        raise InputError(f"masks hold {c} cameras but {cameras.count} cameras are calibrated")
    if options.tolerance >= c:
        raise InputError(f"tolerance {options.tolerance} lets all {c} cameras disagree, so nothing would be carved; "
                         f"use at most {c - 1}")  # fmt: skip
    if (h, w) != cameras.image_size:
        raise InputError(
            f"masks are {h}x{w} pixels but the cameras' images are {cameras.image_size[0]}x{cameras.image_size[1]}"
        )
    per = masks.flatten(2).sum(-1)
    if bool((per == 0).all(1).any()):
        f = int(torch.nonzero((per == 0).all(1))[0])
        raise InputError(f"every silhouette of frame {f} is empty: there is no object to carve")
    if bool((per == h * w).all(1).any()):
        f = int(torch.nonzero((per == h * w).all(1))[0])
        raise InputError(
            f"every silhouette of frame {f} is full: nothing constrains the object; check the masks' polarity"
        )
    border = torch.cat([masks[..., 0, :], masks[..., -1, :], masks[..., :, 0], masks[..., :, -1]], dim=-1)
    framed = torch.nonzero(border.all(-1).all(0)).flatten().tolist()  # (C,): object on every border, every frame
    if framed:
        log.warning(
            "the silhouettes of %s cover the whole border of every image (a full mask carves nothing); if the "
            "object is dark on a white background, invert the masks", cameras.which(framed),
        )  # fmt: skip
    return per


def _grid(bounds: object, resolution: object, masks: Tensor) -> tuple[Tensor, Tensor, tuple[int, int, int]]:
    """The carve's grid of the world box ``bounds`` ``(2, 3)`` at ``resolution`` ``(3,)`` voxels: float64 spacing
    and origin (the first voxel's centre) ``(3,)`` and the shape; refuses a grid too large to carve here."""
    bounds = as_numbers(bounds, "bounds")
    resolution = as_numbers(resolution, "resolution")
    if bounds.shape != (2, 3) or not bool(torch.isfinite(bounds).all()):
        raise InputError(f"bounds must be a finite (2, 3) box [low, high], got {bounds.tolist()}")
    if not bool((bounds[1] > bounds[0]).all()):
        raise InputError(f"bounds {bounds.tolist()} is empty or inverted: every high corner must exceed the low one")
    if resolution.shape != (3,) or not bool(
        torch.isfinite(resolution).all() & (resolution == resolution.round()).all()
    ):
        raise InputError(f"resolution must be 3 whole numbers of voxels, got {resolution.tolist()}")
    if bool((resolution < 3).any()):
        raise InputError(f"resolution must be at least 3 voxels along every axis, got {resolution.tolist()}")
    total_voxels = math.prod(int(r) for r in resolution.tolist())
    _check_size(total_voxels, masks.shape[0], resolution, masks.device)
    resolution = resolution.long()
    spacing = (bounds[1] - bounds[0]) / resolution.double()
    origin = bounds[0] + 0.5 * spacing
    return spacing, origin, (int(resolution[0]), int(resolution[1]), int(resolution[2]))


def _check_seen(seen_any: Tensor, camera_sees: Tensor, cameras: Cameras, options: CarveOptions) -> None:
    """Refuses a box that no camera sees; warns of cameras that see none of it."""
    if not bool(seen_any.any()):
        raise InputError("no camera sees any voxel of the bounds box; check the cameras' poses and the bounds")
    blind = torch.nonzero(~camera_sees).flatten().tolist()
    if blind:  # most often a camera-to-world pose given where world-to-camera is expected
        effect = "carve every voxel" if options.outside_image is OutsideImage.CARVE else "carve nothing"
        log.warning(
            "%s see no voxel of the bounds box (it lies behind them or outside their images), so they %s; check "
            "that their R, t map world to camera (OpenCV: x right, y down, z forward) and the bounds",
            cameras.which(blind), effect,
        )  # fmt: skip


def _check_hulls(volumes: Tensor, per: Tensor, cameras: Cameras) -> None:
    """Refuses hulls ``(T, D, H, W)`` that are empty (naming the camera whose silhouette ``per`` ``(T, C)`` was
    empty) or fill the whole box."""
    counts = volumes.flatten(1).sum(1)
    empty = torch.nonzero(counts == 0).flatten().tolist()
    if empty:
        f = empty[0]
        dark = torch.nonzero(per[f] == 0).flatten().tolist()
        why = (f"the silhouette of {cameras.which(dark)} in frame {f} is empty, which carves everything it sees; "
               "check that camera's masks" if dark else "check the calibration")  # fmt: skip
        raise InputError(f"the carved hull of frame(s) {empty[:8]} is empty: no voxel of the box lies in every "
                         f"silhouette; {why}")  # fmt: skip
    full = torch.nonzero(counts == volumes[0].numel()).flatten().tolist()
    if full:
        raise InputError(f"the carved hull of frame(s) {full[:8]} fills the whole bounds box: the box lies inside the "
                         "object, or the cameras do not constrain it; enlarge the bounds")  # fmt: skip


def _as_masks(masks: object) -> Tensor:
    """Silhouettes ``(T, C, H, W)`` as bool: bool, or numbers holding 0 and one other value (1, 255 or 65535)."""
    try:
        masks = masks if isinstance(masks, Tensor) else torch.as_tensor(np.asarray(masks))
    except (TypeError, ValueError, RuntimeError):
        raise InputError(f"masks must be an array (T, C, H, W) of booleans, got {type(masks).__name__}") from None
    if masks.device.type == "meta":
        raise InputError("masks are on the 'meta' device, which holds no values; pass CPU or CUDA tensors")
    if masks.ndim != 4:
        raise InputError(f"masks must be (T, C, H, W), got shape {tuple(masks.shape)}")
    if masks.dtype == torch.bool:
        return masks
    if masks.is_complex():
        raise InputError(f"masks must be binary, got dtype {masks.dtype}")
    if masks.dtype in (torch.uint16, torch.uint32, torch.uint64):  # torch has no max of these on the CPU
        masks = masks.to(torch.int64)
    top = masks.max() if masks.numel() else masks.new_zeros(())
    on = masks != 0
    if float(top) not in (0.0, 1.0, 255.0, 65535.0) or bool((on & (masks != top)).any()):  # two passes, no sort
        values = torch.unique(masks)  # only to say what was found
        raise InputError(f"masks must be binary (bool, or 0 and one of 1, 255, 65535), got values "
                         f"{values[:6].tolist()}{'...' if len(values) > 6 else ''}; threshold grey images first "
                         "(e.g. image > 127)")  # fmt: skip
    return on


def _check_size(voxels: int, frames: int, resolution: Tensor, device: torch.device) -> None:
    """Refuse a grid whose hulls (one byte a voxel and frame) cannot fit in memory, before carving starts."""
    need = voxels * (frames + 1)
    have = machine_memory(device)
    if voxels >= 2**62 or (have is not None and need > have):
        where = f"this machine's {have / 2**30:.0f} GiB" if have is not None else "any machine's memory"
        count = f"{voxels:,}" if voxels < 10**12 else f"{voxels:.3g}"
        raise InputError(f"resolution {[int(r) for r in resolution.tolist()]} is {count} voxels a frame: the hulls of "
                         f"{frames} frames alone take {need / 2**30:.3g} GiB, more than {where}; use a coarser "
                         "resolution")  # fmt: skip
    if voxels > 2**24:
        log.info("carving %s voxels a frame (%d frames): this takes a while", f"{voxels:,}", frames)
