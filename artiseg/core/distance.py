"""Distance fields: the first step of the data flow.

The paper stores in every voxel its distance to the hull surface, 0 outside. artiseg works with the *signed*
distance ``S`` (positive inside, negative outside, world units): a point that a wrong motion carries out of the
hull then still has a gradient that leads back in. The paper's field is ``S.clamp(min=0)``.

For occupancy the surface lies half a voxel outside the outermost occupied centres, so
``S = edt(inside) - h`` inside and ``S = -(edt(outside) - h)`` outside, with ``h`` half the smallest spacing.
Float input is read as the paper's unsigned distance ``V`` (``V > 0`` inside) and becomes ``V - h`` inside.
Outside the hull, distances are computed within a band and clamped beyond it: only points near the surface
ever sample there.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from scipy import ndimage
from torch import Tensor

from ..checks import check_vector3, check_volumes, is_occupancy

__all__ = ["signed_distance", "gaussian_smooth"]


def _frame_sdf(
    frame: np.ndarray, occupancy: bool, spacing: np.ndarray, band: float, smooth: float, out: np.ndarray
) -> None:
    """Write one frame's signed distance into ``out`` (float32, the frame's shape)."""
    inside = frame > 0 if not occupancy else frame.astype(bool)
    h = 0.5 * float(spacing.min())
    band_world = band * float(spacing.min())
    out.fill(-band_world)
    # Crop to the object's box plus the band (and the smoothing support): the rest is clamped anyway.
    margin = int(np.ceil(band + 3 * smooth)) + 2
    nz = (
        np.nonzero(inside.any(axis=(1, 2)))[0],
        np.nonzero(inside.any(axis=(0, 2)))[0],
        np.nonzero(inside.any(axis=(0, 1)))[0],
    )
    box = tuple(
        slice(max(int(a[0]) - margin, 0), min(int(a[-1]) + margin + 1, n)) for a, n in zip(nz, frame.shape, strict=True)
    )
    crop = inside[box]
    sampling = tuple(float(s) for s in spacing)
    if occupancy:
        d_in = ndimage.distance_transform_edt(crop, sampling=sampling)
    else:
        d_in = frame[box].astype(np.float64)
    d_out = ndimage.distance_transform_edt(~crop, sampling=sampling)
    sdf = np.where(crop, d_in - h, -(d_out - h))
    np.clip(sdf, -band_world, None, out=sdf)
    if smooth > 0:
        sdf = ndimage.gaussian_filter(sdf, sigma=[smooth * float(spacing.min()) / s for s in spacing], mode="nearest")
    out[box] = sdf


def signed_distance(
    volumes: Tensor,
    spacing: Tensor | tuple[float, float, float] | float = 1.0,
    *,
    band: float = 6.0,
    smooth: float = 0.0,
    workers: int | None = None,
) -> Tensor:
    """Signed distance fields of a volume sequence.

    Args:
        volumes: ``(T, D, H, W)`` occupancy (bool or 0/1 integers) or the paper's distances (float, ``>= 0``,
            0 outside).
        spacing: ``(3,)`` voxel size in world units, array-axis order.
        band: outside distances are computed up to ``band`` voxels and clamped there.
        smooth: Gaussian smoothing of the result, standard deviation in voxels (0: none).
        workers: threads used over frames (default: torch.get_num_threads()).

    Returns:
        ``(T, D, H, W)`` float32 signed distance in world units, positive inside, on the input's device.

    Example:
        >>> occ = torch.zeros(2, 9, 9, 9, dtype=torch.bool); occ[:, 2:7, 2:7, 2:7] = True
        >>> sdf = signed_distance(occ)
        >>> float(sdf[0, 4, 4, 4]), float(sdf[0, 1, 4, 4])
        (2.5, -0.5)
    """
    volumes = check_volumes(volumes, frames=1)
    spacing_np = check_vector3(spacing, "spacing", positive=True).numpy()
    occupancy = is_occupancy(volumes)
    frames = volumes.detach().cpu().numpy()
    workers = workers or min(torch.get_num_threads(), len(frames))
    out = torch.empty(frames.shape, dtype=torch.float32)  # written in place: one copy of the fields, not two
    dest = out.numpy()
    with ThreadPoolExecutor(max_workers=workers) as pool:
        list(
            pool.map(lambda t: _frame_sdf(frames[t], occupancy, spacing_np, band, smooth, dest[t]), range(len(frames)))
        )
    return out.to(volumes.device)


def gaussian_smooth(fields: Tensor, sigma: float, spacing: Tensor | tuple[float, float, float] | float = 1.0) -> Tensor:
    """Separable Gaussian smoothing of ``(T, D, H, W)`` fields along the three grid axes, on the fields' device,
    with replicated borders.

    ``sigma`` is in voxels of the smallest spacing (as every length of :mod:`artiseg.config.fit`): along an axis of
    spacing ``s_k`` the standard deviation is ``sigma * min(spacing) / s_k`` samples, so the smoothing is isotropic
    in world units, as :func:`signed_distance`'s ``smooth``.
    """
    if sigma <= 0:
        return fields
    sp = check_vector3(spacing, "spacing", positive=True)
    # A few frames at a time into one preallocated result: the shifted copies then cost a chunk's memory, not four
    # times the whole sequence's (the 128^3 arm's 201 frames are 1.7 GB a copy). Frames are independent, so the
    # result is the same.
    result = torch.empty_like(fields, memory_format=torch.contiguous_format)
    chunk = max(1, (1 << 24) // max(fields[0].numel() if len(fields) else 1, 1))  # about 64 MB of float32 a chunk
    for start in range(0, fields.shape[0], chunk):
        result[start : start + chunk] = _smooth_frames(fields[start : start + chunk], sigma, sp)
    return result


def _smooth_frames(fields: Tensor, sigma: float, sp: Tensor) -> Tensor:
    out = fields
    for axis in range(1, 4):  # a weighted sum of shifted copies along each grid axis
        s = sigma * float(sp.min()) / float(sp[axis - 1])
        radius = max(1, int(math.ceil(3 * s)))
        x = torch.arange(-radius, radius + 1, dtype=fields.dtype, device=fields.device)
        kernel = torch.exp(-0.5 * (x / s) ** 2)
        kernel = kernel / kernel.sum()
        n = out.shape[axis]
        first = out.narrow(axis, 0, 1).expand(*[radius if d == axis else -1 for d in range(4)])
        last = out.narrow(axis, n - 1, 1).expand(*[radius if d == axis else -1 for d in range(4)])
        padded = torch.cat([first, out, last], dim=axis)
        acc = padded.narrow(axis, 0, n) * kernel[0]
        for k in range(1, len(kernel)):
            acc.add_(padded.narrow(axis, k, n), alpha=float(kernel[k]))
        out = acc
    return out
