r"""Visual-hull refinement across time: frame 0's shape carved by the silhouettes of every frame.

A visual hull carved from a few cameras holds phantom volume: voxels inside every silhouette cone of frame 0 but not
in the object. Once the fit has recovered every part's motion, each later frame's cameras see frame 0's voxels
from other directions (shape from silhouette across time, Cheung, Baker & Kanade): the centre :math:`y` of a
frame-0 voxel of part :math:`i`, moved by the part's motion :math:`F_{ni}` (``poses[n, i]``, ``frame_from_ref``)
into frame :math:`n`, must project inside the silhouette of every camera of frame :math:`n` if it is the object.

Per frame :math:`n` and camera :math:`c`, :math:`d_{nc}(y)` is the signed distance, in pixels (positive inside),
of the projected moved centre to the mask's boundary: the Euclidean distance transform of the mask, read with
bilinear interpolation (integer coordinates are pixel centres; the boundary lies half a pixel beyond the last
pixel of the mask). Divided by the pixels a voxel spans at that depth, :math:`f_c\,s / z_{nc}(y)` (``f`` the mean
focal length, ``s`` the smallest spacing, ``z`` the depth), it is a length in voxels. One camera suffices to rule a
point out, so each frame's evidence is its strictest camera among those that see the point (in front of it, inside
its image),

.. math::  o_n(y) = \min_c \frac{d_{nc}(y)\, z_{nc}(y)}{f_c\, s}, \qquad
           u_n(y) = \operatorname{clip}\bigl(\phi - o_n(y) - m_{ni},\ -\kappa_{in},\ \kappa\bigr)

with :math:`\phi` the depth a true voxel keeps inside the silhouettes (``footprint``: 0 for silhouettes of a
continuous object, about half a voxel for silhouettes drawn from whole voxels), :math:`m_{ni}` the pose error
forgiven (``pose_margin`` plus ``sigma_margin`` times the part's noise level in that frame, in voxels),
:math:`\kappa` = ``clip`` and :math:`\kappa_{in}` = ``inside_clip`` (smaller: inside is weak evidence, since any
voxel in front of or behind the object is inside; outside is strong). The phantom score is the mean over the frames that see
the voxel, :math:`\psi(y) = \frac{1}{|N(y)|}\sum_{n \in N(y)} u_n(y)` (voxels: how far outside the silhouettes the
voxel lies on average, positive outside), and a voxel with :math:`\psi(y) > \tau` (``threshold``) is phantom: its
label becomes 0. The clip bounds what one frame can do (:math:`\kappa / |N|` of the score), so one frame of a bad
pose or a damaged mask does not carve away a true voxel, and the mean rewards the depth inside: a true surface voxel
lies inside as often as the voxelisation of the silhouettes pushes it out, while a phantom voxel, half a voxel and
more outside the object, stays near or beyond the boundary in every frame. A part that never turns (nor moves
across the cameras) shows its phantom from the same directions in every frame; nothing removes it.

Measured on the carved benchmark scenes (``scripts/bench_refine.py``, README): with the true motions a voxel's
moved centre is at most about half a voxel outside the later silhouettes, as much as the object's own surface
voxels are from the voxelisation of every frame, so the rule trades phantom found against object kept.

References:
    K. M. Cheung, S. Baker, T. Kanade. Shape-from-silhouette across time, part I: theory and algorithms.
    IJCV 62(3), 2005.

Shape:
    labels ``(D, H, W)``; poses ``(T, R, 4, 4)``; masks ``(T, C, H_img, W_img)``; score ``(D, H, W)``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from scipy import ndimage
from torch import Tensor

from ..checks import check_poses, check_vector3
from ..config.refine import RefineOptions, refine_options
from ..core.result import FitResult, ShapeRefinement
from ..errors import InputError, InputTypeError
from .cameras import Cameras, project_points
from .carving import _as_masks

__all__ = ["refine_shape", "refine_result", "silhouette_distance"]

log = logging.getLogger("artiseg")


def refine_result(
    result: FitResult, masks: Tensor, cameras: Cameras, *, options: RefineOptions | Mapping[str, Any] | None = None
) -> ShapeRefinement:
    """:func:`refine_shape` of a fit: its labels, poses, grid and per-frame noise levels (for ``sigma_margin``).

    Example:
        >>> result.refinement = refine_result(result, masks, cameras)  # doctest: +SKIP
    """
    if not isinstance(result, FitResult):
        raise InputTypeError(f"result must be an artiseg.FitResult, got {type(result).__name__}")
    return refine_shape(
        result.labels, result.poses, masks, cameras, spacing=result.spacing, origin=result.origin,
        sigma=result.diagnostics.sigma, options=options,
    )  # fmt: skip


def refine_shape(
    labels: Tensor,
    poses: Tensor,
    masks: Tensor,
    cameras: Cameras,
    *,
    spacing: Tensor,
    origin: Tensor,
    sigma: Tensor | None = None,
    options: RefineOptions | Mapping[str, Any] | None = None,
    chunk: int = 1 << 18,
) -> ShapeRefinement:
    """Refine frame 0's labelled shape against the silhouettes of every frame (equations in the module).

    Args:
        labels: ``(D, H, W)`` integer labels 0..R of frame 0 (0: no part), on any device.
        poses: ``(T, R, 4, 4)`` ``frame_from_ref`` motions, world units; ``poses[0]`` the identity.
        masks: ``(T, C, H_img, W_img)`` bool silhouettes of the same T frames (or 0 and one of 1, 255, 65535).
        cameras: the C cameras of the masks.
        spacing, origin: ``(3,)`` the labels' grid (world point of voxel ``(i, j, k)``: ``origin + spacing * index``).
        sigma: ``(T, R)`` the fit's noise level of every part in every frame (world units); needed only when
            ``options.sigma_margin > 0``.
        options: :class:`~artiseg.config.refine.RefineOptions` (or a dict of its fields).
        chunk: camera-points per batch (memory: a few times C x chunk numbers).

    Returns:
        A :class:`~artiseg.core.result.ShapeRefinement` on the labels' device: the labels with the phantom voxels
        set to 0 and the phantom score, in the dtype of ``poses`` where it is a float (float64 otherwise).

    Raises:
        InputError: masks, cameras, poses and labels that disagree (frames, cameras, image size, parts, grid).
    """
    opts = refine_options(options)
    labels, poses, masks, spacing, origin, sigma = _check(labels, poses, masks, cameras, spacing, origin, sigma, opts)
    home = labels.device
    dtype = poses.dtype if poses.dtype in (torch.float32, torch.float64) else torch.float64
    dev = torch.device("cpu") if home.type == "mps" else home  # no float64 on mps: geometry on the CPU
    labels_d = labels.to(dev)
    index = torch.nonzero(labels_d > 0)  # (P, 3)
    part = labels_d[tuple(index.T)] - 1  # (P,)
    frames = masks.shape[0]
    rot = poses.to(dev, torch.float64)
    centres = origin.to(dev) + spacing.to(dev) * index.double()  # (P, 3) world
    voxel = float(spacing.min())
    margin = torch.full(tuple(poses.shape[:2]), opts.pose_margin, dtype=torch.float64, device=dev)
    if opts.sigma_margin > 0:
        margin = margin + opts.sigma_margin * sigma.to(dev, torch.float64) / voxel  # type: ignore[union-attr]
    focal = 0.5 * (cameras.K[:, 0, 0] + cameras.K[:, 1, 1]).to(dev)  # (C,) pixels per world unit at depth 1
    total = torch.zeros(index.shape[0], dtype=torch.float64, device=dev)
    seen = torch.zeros(index.shape[0], dtype=torch.float64, device=dev)
    step = max(1, chunk // cameras.count)
    for n in range(frames):
        pose = rot[n, part]  # (P, 4, 4)
        moved = torch.einsum("pij,pj->pi", pose[:, :3, :3], centres) + pose[:, :3, 3]
        row, col, depth = project_points(moved, cameras)  # (C, P)
        visible = _visible(row, col, depth, cameras.image_size)
        scale = focal[:, None] * voxel / torch.where(visible, depth, torch.ones_like(depth))  # pixels per voxel
        reach = opts.clip + opts.footprint + float(margin[n].max())
        band = math.ceil(reach * float(scale[visible].max())) + 2 if bool(visible.any()) else 2
        images = silhouette_distance(masks[n], band=band).to(dev, torch.float64)  # (C, H, W) pixels
        for s in range(0, index.shape[0], step):
            sl = slice(s, s + step)
            d = _sample(images, row[:, sl], col[:, sl]) / scale[:, sl]  # (C, p) voxels, positive inside
            d = torch.where(visible[:, sl], d, torch.full_like(d, math.inf))
            strict, _ = d.min(0)
            any_view = visible[:, sl].any(0)
            term = (opts.footprint - strict - margin[n, part[sl]]).clamp(-opts.inside_clip, opts.clip)
            total[sl] += torch.where(any_view, term, torch.zeros_like(term))
            seen[sl] += any_view.double()
    score_p = torch.where(seen > 0, total / seen.clamp(min=1.0), torch.full_like(total, math.nan))
    phantom = score_p > opts.threshold  # NaN (never seen): kept
    refined = labels_d.clone()
    refined[tuple(index[phantom].T)] = 0
    score = torch.full(labels.shape, math.nan, dtype=dtype, device=dev)
    score[tuple(index.T)] = score_p.to(dtype)
    removed, kept = int(phantom.sum()), int(index.shape[0])
    log.info("shape refinement: %d of %d labelled voxels are phantom (%.1f %%)", removed, kept,
             100.0 * removed / max(kept, 1))  # fmt: skip
    return ShapeRefinement(labels=refined.to(home), score=score.to(home), options=opts.as_dict())


def silhouette_distance(masks: Tensor, *, band: int) -> Tensor:
    """The signed distance ``(C, H, W)`` float32, in pixels, of every pixel centre to the boundary of its mask
    ``(C, H, W)`` (positive inside, the boundary half a pixel beyond the mask's last pixel), clipped to
    ``[-band, band]``. Computed with SciPy's exact Euclidean distance transform on the CPU, on each mask's box
    widened by ``band`` pixels (exact within the band), and returned on the masks' device."""
    if band < 1:
        raise InputError(f"band must be at least 1 pixel, got {band}")
    m = masks.detach().bool().cpu().numpy()
    out = np.full(m.shape, -float(band), dtype=np.float32)
    for c, mask in enumerate(m):
        rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
        if rows.size == 0:
            continue
        h, w = mask.shape
        r0, r1 = max(rows[0] - band - 1, 0), min(rows[-1] + band + 2, h)
        c0, c1 = max(cols[0] - band - 1, 0), min(cols[-1] + band + 2, w)
        crop = mask[r0:r1, c0:c1]
        if crop.all():  # nothing but object here (a full mask): inside everywhere within the band
            out[c, r0:r1, c0:c1] = band
            continue
        inside = ndimage.distance_transform_edt(crop) - 0.5
        outside = ndimage.distance_transform_edt(~crop) - 0.5
        out[c, r0:r1, c0:c1] = np.clip(np.where(crop, inside, -outside), -band, band)
    return torch.from_numpy(out).to(masks.device)


def _visible(row: Tensor, col: Tensor, depth: Tensor, size: tuple[int, int]) -> Tensor:
    """``(C, P)`` whether each projected point lies in front of its camera and inside its image (pixel ``(r, c)``
    covers ``[r - 0.5, r + 0.5)``)."""
    h, w = size
    return (depth > 1e-9) & (row >= -0.5) & (row < h - 0.5) & (col >= -0.5) & (col < w - 0.5)


def _sample(images: Tensor, row: Tensor, col: Tensor) -> Tensor:
    """Bilinear samples ``(C, p)`` of ``images`` ``(C, H, W)`` at continuous pixel coordinates ``(C, p)``."""
    c, h, w = images.shape
    x = col / max(w - 1, 1) * 2 - 1
    y = row / max(h - 1, 1) * 2 - 1
    grid = torch.stack([x, y], -1)[:, :, None].to(images.dtype)  # (C, p, 1, 2)
    out = torch.nn.functional.grid_sample(images[:, None], grid, mode="bilinear", padding_mode="border",
                                          align_corners=True)  # fmt: skip
    return out[:, 0, :, 0]


def _check(
    labels: object, poses: object, masks: object, cameras: object, spacing: object, origin: object,
    sigma: object, options: RefineOptions,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor | None]:  # fmt: skip
    """The inputs checked against each other, once, at the door."""
    if not isinstance(cameras, Cameras):
        raise InputTypeError(
            f"cameras must be an artiseg.hull.Cameras(K, Rt, image_size), got {type(cameras).__name__}"
        )
    masks = _as_masks(masks)
    t, c, h, w = masks.shape
    if c != cameras.count:
        raise InputError(f"masks hold {c} cameras but {cameras.count} cameras are calibrated; give one mask per camera")
    if (h, w) != cameras.image_size:
        size = cameras.image_size
        raise InputError(f"masks are {h}x{w} pixels but the cameras' images are {size[0]}x{size[1]}")
    if not isinstance(labels, Tensor):
        raise InputTypeError(f"labels must be a tensor (D, H, W) of part labels, got {type(labels).__name__}")
    if labels.ndim != 3 or labels.is_floating_point() or labels.dtype == torch.bool or labels.is_complex():
        raise InputError(f"labels must be (D, H, W) integers 0..R, got shape {tuple(labels.shape)} {labels.dtype}")
    if not isinstance(poses, Tensor) or poses.ndim != 4 or poses.shape[-2:] != (4, 4):
        shape = tuple(poses.shape) if isinstance(poses, Tensor) else type(poses).__name__
        raise InputError(f"poses must be a (T, R, 4, 4) tensor of frame_from_ref motions, got {shape}")
    if poses.shape[0] != t:
        raise InputError(f"masks hold {t} frames but poses {poses.shape[0]}; give the silhouettes of the frames the "
                         "poses were fitted on")  # fmt: skip
    parts = int(poses.shape[1])
    dtype = poses.dtype
    checked = check_poses(poses, t, parts, "poses", tol=1e-3, row_tol=1e-6)
    if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) > parts):
        raise InputError(f"labels must lie in 0..{parts} (the poses hold {parts} parts), "
                         f"got {int(labels.min())}..{int(labels.max())}")  # fmt: skip
    if options.sigma_margin > 0:
        if sigma is None:
            raise InputError("refine option sigma_margin > 0 needs the fit's noise levels: pass sigma (T, R)")
        sigma = torch.as_tensor(sigma)
        if tuple(sigma.shape) != (t, parts) or not bool(torch.isfinite(sigma).all() & (sigma >= 0).all()):
            raise InputError(f"sigma must be (T, R) = {(t, parts)} finite noise levels >= 0, got {tuple(sigma.shape)}")
    spacing = check_vector3(spacing, "spacing", positive=True).double().cpu()
    origin = check_vector3(origin, "origin").double().cpu()
    return labels.long(), checked.to(dtype), masks, spacing, origin, sigma  # type: ignore[return-value]
