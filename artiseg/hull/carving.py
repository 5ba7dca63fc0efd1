"""Visual hulls: volumes carved from calibrated silhouettes (volume intersection, Martin & Aggarwal 1983).

Cameras follow OpenCV: ``K`` ``(C, 3, 3)`` intrinsics and ``Rt`` ``(C, 3, 4)`` world-to-camera extrinsics, so a
world point ``X`` (array-axis order, see :mod:`artiseg.core.grid`) lands in camera ``c`` at
``x = K_c (R_c X + t_c)``, pixel column ``u = x_0 / x_2`` and row ``v = x_1 / x_2`` (x right, y down, z forward);
pixel ``(row, col)`` covers ``[row - 0.5, row + 0.5) x [col - 0.5, col + 0.5)`` of the image plane.

The grid of a carve is given by a world box ``bounds`` ``(2, 3)`` (low and high corner) and ``resolution``
``(3,)`` voxels: ``spacing = (high - low) / resolution`` and voxel centres at ``low + (index + 0.5) * spacing``.
A voxel stays when its centre (or, with ``subsamples`` s, any of its s^3 sub-points) projects inside the
silhouette of every camera that sees it, allowing ``tolerance`` cameras to disagree.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..checks import whole_number
from ..config.carve import CarveOptions, OutsideImage, Unseen
from ..core.grid import voxel_centres, world_from_voxel
from ..errors import InputError, InputTypeError
from ..io.volumes import VolumeSequence

__all__ = [
    "Cameras", "Unseen", "OutsideImage", "CarveOptions", "camera_ring", "project", "render_silhouettes", "carve",
    "grid_box", "load_silhouettes", "arm_cameras", "carve_synthetic",
]  # fmt: skip

log = logging.getLogger("artiseg")


def _numbers(value: object, name: str) -> Tensor:
    """``value`` as a float64 CPU tensor, refusing what is not real numbers (text, objects, complex, bool)."""
    try:
        x = value if isinstance(value, Tensor) else torch.as_tensor(np.asarray(value))
    except (TypeError, ValueError, RuntimeError):
        raise InputError(f"{name} must be an array of numbers, got {type(value).__name__} {value!r:.60}") from None
    if x.device.type == "meta":
        raise InputError(f"{name} is on the 'meta' device, which holds no values; pass CPU or CUDA tensors")
    if x.is_complex() or x.dtype == torch.bool:
        raise InputError(f"{name} must hold real numbers, got dtype {x.dtype}")
    return x.detach().cpu().double()


@dataclasses.dataclass(frozen=True)
class Cameras:
    """A calibrated camera set.

    Attributes:
        K: ``(C, 3, 3)`` intrinsics: focal lengths ``fx, fy > 0``, last row ``(0, 0, 1)``.
        Rt: ``(C, 3, 4)`` world-to-camera ``[R | t]``. An ``R`` within 2e-3 of a rotation (a calibration typed to
            3 decimals) is replaced by the nearest rotation; one farther off is refused.
        image_size: ``(H, W)`` pixels of every image.
        names: optional name of every camera, used in messages (a folder input's camera names).
    """

    K: Tensor
    Rt: Tensor
    image_size: tuple[int, int]
    names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        k, rt = _numbers(self.K, "K"), _numbers(self.Rt, "Rt")
        if k.ndim != 3 or k.shape[1:] != (3, 3):
            raise InputError(f"K must be (C, 3, 3) camera intrinsics, got shape {tuple(k.shape)}")
        if rt.ndim != 3 or rt.shape[1:] != (3, 4):
            raise InputError(f"Rt must be (C, 3, 4) world-to-camera extrinsics, got shape {tuple(rt.shape)}")
        if k.shape[0] != rt.shape[0]:
            raise InputError(
                f"{k.shape[0]} intrinsics (K) but {rt.shape[0]} extrinsics (Rt): give one of each per camera"
            )
        if k.shape[0] == 0:
            raise InputError("no cameras: K and Rt hold 0 cameras; carving needs at least one")
        names = None if self.names is None else tuple(str(n) for n in self.names)
        if names is not None and len(names) != k.shape[0]:
            raise InputError(f"{len(names)} camera names for {k.shape[0]} cameras")
        object.__setattr__(self, "names", names)
        for key, value in (("K", k), ("Rt", rt)):
            bad = torch.nonzero(~torch.isfinite(value).flatten(1).all(1)).flatten().tolist()
            if bad:
                raise InputError(f"{key} of {self.which(bad)} holds NaN or infinite values")
        bad = torch.nonzero((k[:, 2] - k.new_tensor([0.0, 0.0, 1.0])).abs().amax(-1) > 1e-9).flatten().tolist()
        if bad:
            raise InputError(f"K of {self.which(bad)} must end in the row (0, 0, 1), got {k[bad[0], 2].tolist()}; "
                             "divide K by K[2, 2] if it is scaled")  # fmt: skip
        bad = torch.nonzero((k[:, 0, 0] <= 0) | (k[:, 1, 1] <= 0)).flatten().tolist()
        if bad:
            fx, fy = float(k[bad[0], 0, 0]), float(k[bad[0], 1, 1])
            raise InputError(f"K of {self.which(bad)} has a focal length <= 0 (fx {fx:g}, fy {fy:g}), which mirrors or "
                             "flattens the image; OpenCV's K has fx, fy > 0 (x right, y down, z forward)")  # fmt: skip
        bad = torch.nonzero(torch.linalg.det(k).abs() < 1e-9).flatten().tolist()
        if bad:
            raise InputError(f"K of {self.which(bad)} is not invertible (determinant 0); check the focal lengths")
        rot = rt[:, :, :3]
        eye = torch.eye(3, dtype=torch.float64)
        off = (rot.transpose(-1, -2) @ rot - eye).abs().amax(dim=(-1, -2))
        bad = torch.nonzero((off > 2e-3) | (torch.linalg.det(rot) <= 0)).flatten().tolist()
        if bad:
            det = float(torch.linalg.det(rot[bad[0]]))
            raise InputError(
                f"R of {self.which(bad)} is not a rotation (|R^T R - I| up to {float(off[bad[0]]):.2g}, determinant "
                f"{det:.3g}; it must be orthonormal with determinant +1); check the calibration, or replace R by the "
                "nearest rotation, U V^T of its SVD, if it is only rounded"
            )
        u, _, vh = torch.linalg.svd(rot)
        rounded = (off > 1e-10)[:, None, None]  # the nearest rotation where R was rounded; exact ones kept as given
        rt = torch.cat([torch.where(rounded, u @ vh, rot), rt[:, :, 3:]], dim=2)
        size = self.image_size
        try:
            h, w = (whole_number(v) for v in size)  # type: ignore[union-attr]
        except (TypeError, ValueError):
            h = w = None
        if h is None or w is None or h < 1 or w < 1:
            raise InputError(f"image_size must be two whole numbers of pixels (H, W), got {size!r}")
        object.__setattr__(self, "K", k)
        object.__setattr__(self, "Rt", rt)
        object.__setattr__(self, "image_size", (h, w))

    @property
    def count(self) -> int:
        """C."""
        return int(self.K.shape[0])

    def which(self, index: list[int]) -> str:
        """The cameras ``index`` (0-based) in words, by name where they have names."""
        shown = ", ".join(repr(self.names[i]) if self.names else str(i) for i in index[:8])
        more = ", ..." if len(index) > 8 else ""
        return f"camera(s) {shown}{more}" + ("" if self.names else " (0-based, in the calibration's order)")


def grid_box(shape: tuple[int, int, int], spacing: Tensor, origin: Tensor) -> tuple[Tensor, Tensor]:
    """The ``bounds`` ``(2, 3)`` and ``resolution`` ``(3,)`` whose carve grid is the grid ``(shape, spacing, origin)``."""
    size = torch.tensor(shape, dtype=torch.float64)
    low = origin.double() - 0.5 * spacing.double()
    return torch.stack([low, low + size * spacing.double()]), size.long()


def camera_ring(
    count: int, *, centre: Tensor, radius: float, image_size: tuple[int, int], focal: float, elevation: float = 20.0,
    up_axis: int = 0,
) -> Cameras:  # fmt: skip
    """``count`` cameras evenly on a ring around ``centre``, each looking at it, alternately above and below.

    Args:
        count: C.
        centre: ``(3,)`` world point the cameras look at.
        radius: distance of each camera from ``centre``.
        image_size: ``(H, W)``.
        focal: focal length in pixels.
        elevation: degrees above (even cameras) or below (odd) the ring's plane.
        up_axis: the world axis the ring turns about.
    """
    if count < 1:
        raise InputError(f"need at least one camera, got {count}")
    centre = torch.as_tensor(centre, dtype=torch.float64)
    h, w = image_size
    k = torch.tensor([[focal, 0.0, (w - 1) / 2], [0.0, focal, (h - 1) / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    a, b = [i for i in range(3) if i != up_axis]
    rts = []
    for c in range(count):
        phi = 2 * math.pi * c / count
        el = math.radians(elevation if c % 2 == 0 else -elevation)
        pos = centre.clone()
        pos[a] += radius * math.cos(phi) * math.cos(el)
        pos[b] += radius * math.sin(phi) * math.cos(el)
        pos[up_axis] += radius * math.sin(el)
        z = centre - pos
        z = z / z.norm()
        up = torch.zeros(3, dtype=torch.float64)
        up[up_axis] = 1.0
        x = torch.linalg.cross(z, up)
        x = x / x.norm()
        y = torch.linalg.cross(z, x)  # x right, y down, z forward
        rot = torch.stack([x, y, z])
        rts.append(torch.cat([rot, (-rot @ pos)[:, None]], dim=1))
    return Cameras(k.expand(count, 3, 3).clone(), torch.stack(rts), (int(h), int(w)))


def arm_cameras(sequence: object, count: int, image_size: int = 256) -> Cameras:
    """A ring of ``count`` cameras around a synthetic sequence's grid (square images of ``image_size`` pixels)
    that frames the whole grid, ring about array axis 2 (world z: the robots' up, the arm's length)."""
    checked = []
    for what, value, low in (("image_size", image_size, 8), ("the camera count", count, 1)):
        number = whole_number(value)
        if number is None or number < low:
            unit = " of pixels" if what == "image_size" else ""
            raise InputError(f"{what} must be a whole number{unit} >= {low}, got {value!r}")
        checked.append(number)
    image_size, count = checked
    shape = torch.tensor(sequence.labels.shape, dtype=torch.float64)  # type: ignore[attr-defined]
    spacing = sequence.spacing.double()  # type: ignore[attr-defined]
    centre = sequence.origin.double() + spacing * (shape - 1) / 2  # type: ignore[attr-defined]
    extent = float((shape * spacing).norm())
    radius = 2.0 * extent
    focal = 0.9 * image_size * radius / extent
    return camera_ring(count, centre=centre, radius=radius, image_size=(image_size, image_size), focal=focal, up_axis=2)


def carve_synthetic(sequence: object, count: int, image_size: int = 256) -> Tensor:
    """The visual hulls ``(T, D, H, W)`` of a synthetic sequence seen by :func:`arm_cameras`, carved on its own grid
    (so that its ground truth still applies)."""
    cams = arm_cameras(sequence, count, image_size)
    shape = tuple(sequence.labels.shape)  # type: ignore[attr-defined]
    spacing, origin = sequence.spacing, sequence.origin  # type: ignore[attr-defined]
    bounds, resolution = grid_box(shape, spacing, origin)
    masks = render_silhouettes(sequence.volumes, spacing, origin, cams)  # type: ignore[attr-defined]
    return carve(masks, cams, bounds, resolution).volumes


def project(points: Tensor, cameras: Cameras) -> tuple[Tensor, Tensor, Tensor]:
    """Project world points ``(N, 3)`` into every camera.

    Returns:
        ``row`` and ``col`` ``(C, N)`` long pixel indices, and ``visible`` ``(C, N)`` bool (in front of the camera
        and inside its image).
    """
    k = cameras.K.to(points.device)
    rt = cameras.Rt.to(points.device)
    cam = torch.einsum("cij,nj->cni", rt[:, :, :3], points.double()) + rt[:, None, :, 3]
    pix = torch.einsum("cij,cnj->cni", k, cam)
    z = pix[..., 2]
    safe = torch.where(z.abs() > 1e-12, z, torch.ones_like(z))
    col = torch.round(pix[..., 0] / safe)
    row = torch.round(pix[..., 1] / safe)
    h, w = cameras.image_size
    visible = (z > 1e-9) & (row >= 0) & (row < h) & (col >= 0) & (col < w)
    return row.clamp(0, h - 1).long(), col.clamp(0, w - 1).long(), visible


def _subpoints(points: Tensor, spacing: Tensor, s: int) -> Tensor:
    """``(N, s^3, 3)`` sub-points of each voxel ``(N, 3)``, evenly inside it."""
    if s == 1:
        return points[:, None]
    off = (torch.arange(s, dtype=points.dtype, device=points.device) + 0.5) / s - 0.5
    grid = torch.stack(torch.meshgrid(off, off, off, indexing="ij"), -1).reshape(-1, 3)
    return points[:, None] + grid * spacing.to(points.dtype)


def render_silhouettes(
    volumes: Tensor, spacing: Tensor, origin: Tensor, cameras: Cameras, *, subsamples: int = 4
) -> Tensor:
    """Silhouettes ``(T, C, H, W)`` bool of occupancy volumes ``(T, D, H, W)``, by splatting sub-voxel points.

    With ``subsamples`` s, each occupied voxel is drawn as s^3 points; choose s so that a sub-voxel spans less
    than a pixel (no holes). Runs on the volumes' device; the silhouettes are returned there.
    """
    t = volumes.shape[0]
    h, w = cameras.image_size
    home = volumes.device
    dev = torch.device("cpu") if home.type == "mps" else home  # no float64 on mps: render on the CPU
    out = torch.zeros(t, cameras.count, h * w, dtype=torch.bool, device=dev)
    spacing, origin = spacing.double().to(dev), origin.double().to(dev)
    for f in range(t):
        pts, _ = voxel_centres(volumes[f].bool().to(dev), spacing, origin)
        sub = _subpoints(pts, spacing, subsamples).reshape(-1, 3)
        row, col, vis = project(sub, cameras)
        for c in range(cameras.count):
            out[f, c, (row[c] * w + col[c])[vis[c]]] = True
    return out.reshape(t, cameras.count, h, w).to(home)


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
    if options is None:
        options = CarveOptions()
    elif isinstance(options, Mapping):
        options = CarveOptions(**options)
    elif not isinstance(options, CarveOptions):
        raise InputTypeError(f"options must be a CarveOptions (or a dict of its fields), got {type(options).__name__}")
    if not isinstance(cameras, Cameras):
        raise InputTypeError(
            f"cameras must be an artiseg.hull.carving.Cameras(K, Rt, image_size), got {type(cameras).__name__}"
        )
    size = whole_number(chunk)
    if size is None or size < 1:
        raise InputError(f"chunk must be a whole number of voxels >= 1, got {chunk!r}")
    masks = _as_masks(masks)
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
    bounds = _numbers(bounds, "bounds")
    resolution = _numbers(resolution, "resolution")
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
    _check_size(total_voxels, t, resolution, masks.device)
    resolution = resolution.long()
    spacing = (bounds[1] - bounds[0]) / resolution.double()
    origin = bounds[0] + 0.5 * spacing
    shape = tuple(int(r) for r in resolution)
    home = masks.device
    if home.type == "mps":  # no float64 there: carve on the CPU, hand the hull back
        masks = masks.cpu()
    dev = masks.device  # the whole carve runs there: projection, lookup and the result
    total = shape[0] * shape[1] * shape[2]
    sp_d, org_d = spacing.to(dev), origin.to(dev)
    flat_masks = masks.reshape(t, c, h * w)
    occupancy = torch.zeros(t, total, dtype=torch.bool, device=dev)
    seen_any = torch.zeros(total, dtype=torch.bool, device=dev)
    camera_sees = torch.zeros(c, dtype=torch.bool, device=dev)
    step = max(1, size // options.subsamples**3)  # voxels a batch: T x C x chunk booleans, whatever the sub-points
    batches = range(0, total, step)
    if progress:
        from tqdm.auto import tqdm

        batches = tqdm(batches, desc="artiseg carve", unit="batch", leave=False)
    for start in batches:
        flat = torch.arange(start, min(start + step, total), device=dev)
        index = torch.stack(torch.unravel_index(flat, shape), -1)  # (n, 3) voxel indices, C order
        centres = world_from_voxel(index.double(), sp_d, org_d)
        sub = _subpoints(centres, sp_d, options.subsamples)  # (n, s, 3)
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
    volumes = occupancy.reshape(t, *shape).to(home)
    counts = volumes.flatten(1).sum(1)
    empty = torch.nonzero(counts == 0).flatten().tolist()
    if empty:
        f = empty[0]
        dark = torch.nonzero(per[f] == 0).flatten().tolist()
        why = (f"the silhouette of {cameras.which(dark)} in frame {f} is empty, which carves everything it sees; "
               "check that camera's masks" if dark else "check the calibration")  # fmt: skip
        raise InputError(f"the carved hull of frame(s) {empty[:8]} is empty: no voxel of the box lies in every "
                         f"silhouette; {why}")  # fmt: skip
    full = torch.nonzero(counts == total).flatten().tolist()
    if full:
        raise InputError(f"the carved hull of frame(s) {full[:8]} fills the whole bounds box: the box lies inside the "
                         "object, or the cameras do not constrain it; enlarge the bounds")  # fmt: skip
    return VolumeSequence(volumes, spacing, origin)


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


def _memory() -> int | None:
    """Bytes of this machine's memory (None where the system does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def _check_size(voxels: int, frames: int, resolution: Tensor, device: torch.device) -> None:
    """Refuse a grid whose hulls (one byte a voxel and frame) cannot fit in memory, before carving starts."""
    need = voxels * (frames + 1)
    if device.type == "cuda":
        have: int | None = int(torch.cuda.mem_get_info(device)[1])
    else:
        have = _memory()
    if voxels >= 2**62 or (have is not None and need > have):
        where = f"this machine's {have / 2**30:.0f} GiB" if have is not None else "any machine's memory"
        count = f"{voxels:,}" if voxels < 10**12 else f"{voxels:.3g}"
        raise InputError(f"resolution {[int(r) for r in resolution.tolist()]} is {count} voxels a frame: the hulls of "
                         f"{frames} frames alone take {need / 2**30:.3g} GiB, more than {where}; use a coarser "
                         "resolution")  # fmt: skip
    if voxels > 2**24:
        log.info("carving %s voxels a frame (%d frames): this takes a while", f"{voxels:,}", frames)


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
    from ..io.volumes import read_npz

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


def _natural(path: Path) -> list[object]:
    """Sort key of a file name that orders its whole numbers by value: frame 2 before frame 10 (``02`` and ``2``
    tie, then the name decides)."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def _mask_channels(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """The brightest colour channel ``(H, W)`` of an image file and its alpha channel (None without one); palette
    images through their palette, other colour models (CMYK, ...) through RGB."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            if im.mode in ("P", "PA"):
                im = im.convert("RGBA")
            elif im.mode not in ("1", "L", "LA", "RGB", "RGBA", "I", "I;16", "I;16B", "I;16L", "F"):  # F: float
                im = im.convert("RGB")
            a = np.asarray(im)
            alpha = im.mode in ("LA", "RGBA")
    except OSError as err:
        raise InputError(f"{path} is not a readable image ({err})") from None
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
    import json

    meta_path = folder / "cameras.json"
    if not meta_path.is_file():
        raise InputError(f"{folder} has no cameras.json (see the README for its format)")

    def invalid(err: Exception) -> InputError:
        return InputError(f"{meta_path} is not a valid camera file ({err.__class__.__name__}: {err}); see the README")

    try:
        meta = json.loads(meta_path.read_text())
        cams = meta["cameras"]
    except (ValueError, KeyError, TypeError) as err:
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
