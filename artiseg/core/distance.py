"""Distance fields: the first step of the data flow.

The paper stores in every voxel its distance to the hull surface, 0 outside. artiseg works with the *signed*
distance ``S`` (positive inside, negative outside, world units): a point that a wrong motion carries out of the
hull then still has a gradient that leads back in. The paper's field is ``S.clamp(min=0)``.

For occupancy the surface lies half a voxel outside the outermost occupied centres, so
``S = edt(inside) - h`` inside and ``S = -(edt(outside) - h)`` outside, with ``h`` half the smallest spacing.
Float input is read as the paper's unsigned distance ``V`` (``V > 0`` inside) and becomes ``V - h`` inside.
Outside the hull, distances are computed within a band and clamped beyond it: only points near the surface
ever sample there.

The distances are exact (Euclidean, to voxel centres, anisotropic spacing included) and made with torch on the
volumes' device: the separable transform of Saito and Toriwaki, each axis a minimum over shifted copies within the
distance that is needed (the band outside; inside, the object's depth, found by a first pass), on the box of the
object and the band only, a few frames at a time. Its cost grows with the box's voxels times the band and the
object's depth, not with the grid.

A fit holds its fields compactly. :func:`fit_fields` makes its two sets in one pass over the frames, a chunk of
frames at a time: the EM's (smoothed to ``distance.smooth``), float32 but only for the frames the start and EM read
(:class:`FrameFields`), and the final refinement's (``final_smooth``) of every frame, kept only in the blocks of
8^3 voxels that differ from the clamped band value, in int16 fixed point (:class:`BlockFields`: a step of
``max |S_t| / 32767``, about 0.0006 voxel for an object 20 voxels thick), read as float32 a chunk of frames at a
time. At 128^3 x 200 frames a 30-link tree's two sets take about 0.6 GB where two float32 copies of every frame
took 3.4 GB.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..checks import check_vector3, check_volumes, is_occupancy
from .memory import release_freed

_INT16_STEPS = 32767  # int16 fixed point: a frame's values are q * step, |q| <= 32767
CHUNK_VOXELS = 1 << 24  # voxels of float32 fields made or materialised at once (64 MB)
BLOCK = 8  # the edge of the blocks BlockFields keeps

__all__ = ["signed_distance", "gaussian_smooth", "FrameFields", "BlockFields", "fit_fields", "kept_voxels"]

Box = tuple[slice, slice, slice]  # a box of a grid, (D, H, W) order


def _min_plus(g: Tensor, dim: int, reach: int, step: float) -> Tensor:
    """``min over |k| <= reach`` of ``g`` shifted by ``k`` samples along ``dim`` plus ``(k step)^2``: one stage of
    the separable squared distance transform (Saito and Toriwaki), within ``reach`` samples."""
    n = g.shape[dim]
    out = g.clone()
    tmp = torch.empty_like(g)
    for k in range(1, min(reach, n - 1) + 1):
        c, m = (k * step) ** 2, n - k
        for src, dst in ((k, 0), (0, k)):  # the voxel k further on, then the one k before
            shifted = torch.add(g.narrow(dim, src, m), c, out=tmp.narrow(dim, 0, m))
            o = out.narrow(dim, dst, m)
            torch.minimum(o, shifted, out=o)
    return out


def _nearest_along(target: Tensor, dim: int, reach: int) -> Tensor:
    """Distance in samples along ``dim`` from every voxel to the nearest True voxel of ``target`` on its line, exact
    up to ``reach`` (beyond it, at least the true one and more than ``reach``). Steps of 1, 2, 4, ... samples: a
    line's distance is the sum of such steps, so ``log2(reach)`` shifts instead of ``reach``."""
    d = torch.where(target, 0.0, float("inf"))
    n, step, covered = target.shape[dim], 1, 0
    tmp = torch.empty_like(d)
    while covered < reach and step < n:
        m = n - step
        for src, dst in ((step, 0), (0, step)):
            shifted = torch.add(d.narrow(dim, src, m), float(step), out=tmp.narrow(dim, 0, m))
            o = d.narrow(dim, dst, m)
            torch.minimum(o, shifted, out=o)  # in place: a step may build on this step's own updates (still true)
        covered += step
        step *= 2
    return d


def _squared_distance(target: Tensor, spacing: Sequence[float], reach: float) -> Tensor:
    """``(F, D, H, W)`` float32 squared world distance from every voxel to the nearest True voxel of ``target``
    (within the array: nothing beyond it counts), exact wherever that distance is at most ``reach`` (world units);
    elsewhere the squared distance to some True voxel (``inf`` if none is within ``reach`` along the axes), so at
    least the true one and more than ``reach^2``.

    The separable transform, each axis minimised over offsets within ``reach``: the nearest True voxel of a point at
    distance ``d <= reach`` lies within ``d / spacing`` samples of it along every axis. The cost is ``reach`` shifts
    of the box an axis, not the grid's length."""
    g = (_nearest_along(target, 1, int(math.ceil(reach / spacing[0]))) * spacing[0]).square_()
    for dim, s in zip((2, 3), spacing[1:], strict=True):
        g = _min_plus(g, dim, int(math.ceil(reach / s)), s)
    return g


def _inside_distance(inside: Tensor, spacing: Sequence[float], guess: float) -> tuple[Tensor, float]:
    """``(F, D, H, W)`` exact world distance from every voxel of ``inside`` to the nearest voxel that is not, and the
    largest of them. Tried within ``guess``; where some voxel lies further, its squared distance found bounds every
    voxel's (the transform's values are distances to real voxels), so a second pass within that is exact."""
    outside = ~inside
    reach, exact = guess, False
    across = math.dist([0.0] * 3, [n * s for n, s in zip(inside.shape[1:], spacing, strict=True)])
    while True:
        g = _squared_distance(outside, spacing, reach)
        top = float(g.max())  # over the inside: the outside voxels read 0
        if exact or top <= reach * reach:
            return g.sqrt_(), math.sqrt(top)
        if not math.isfinite(top) and reach > across:  # every voxel of the box searched: a frame with no outside
            raise ValueError("a frame of this box holds no voxel outside its object")
        exact = math.isfinite(top)  # then the next pass, within the bound, is exact
        reach = math.sqrt(top) * (1 + 1e-6) if exact else 2 * reach


def _sdf_box(
    frames: Tensor, inner: Box, occupancy: bool, spacing: Sequence[float], band: float,
    smooth: float, depth: float,
) -> tuple[Tensor, float]:  # fmt: skip
    """Signed distance ``(F, d, h, w)`` float32 of a box of frames ``(F, d, h, w)`` (:func:`_tiles`), and the largest
    inside distance.

    ``inner`` (a box within it) holds every object voxel of the frames with a margin of the band and a voxel: the
    distances within it are those of the whole grid, and the rest of the box, read by the smoothing, is the band
    value. ``depth``: a guess of the largest inside distance (world units; the previous box's)."""
    crop = frames[(slice(None), *inner)]
    inside = crop > 0 if not occupancy else crop.bool()
    h = 0.5 * min(spacing)
    band_world = band * min(spacing)
    if occupancy:
        d_in, depth = _inside_distance(inside, spacing, depth or band_world)
    else:
        d_in = crop.float()
    d_out = _squared_distance(inside, spacing, band_world + h).sqrt_()
    sdf = frames.new_full(frames.shape, -band_world, dtype=torch.float32)
    sdf[(slice(None), *inner)] = torch.where(inside, d_in - h, h - d_out).clamp_(min=-band_world)
    if smooth > 0:
        sdf = _smooth_frames(sdf, smooth, torch.tensor(spacing, dtype=torch.float64))
    return sdf, depth


def _boxes(volumes: Tensor, margin: int) -> list[Box]:
    """Each frame's box: the bounding box of its object (the nonzero voxels of ``volumes`` ``(T, D, H, W)``) grown
    by ``margin`` voxels and clipped to the grid. Every frame must hold an object voxel
    (:func:`~artiseg.checks.check_volumes`). One read to the host a chunk of frames."""
    grid = volumes.shape[1:]
    step = max(1, CHUNK_VOXELS // max(volumes[0].numel(), 1))
    flags: list[list[np.ndarray]] = [[], [], []]
    for s in range(0, volumes.shape[0], step):
        chunk = volumes[s : s + step]
        occupied = chunk if chunk.dtype == torch.bool else chunk != 0
        rows = occupied.amax(3)  # (F, D, H): the lines along the last axis that hold some
        for axis, plane in enumerate((rows.amax(2), rows.amax(1), occupied.amax(2).amax(1))):
            flags[axis].append(plane.cpu().numpy())  # (F, n): which planes across the axis hold object voxels
    planes = [np.concatenate(f) for f in flags]
    boxes = []
    for t in range(volumes.shape[0]):
        box = []
        for f, n in zip(planes, grid, strict=True):
            nz = np.flatnonzero(f[t])
            box.append(slice(max(int(nz[0]) - margin, 0), min(int(nz[-1]) + margin + 1, n)))
        boxes.append(tuple(box))
    return boxes  # type: ignore[return-value]


def _chunks(boxes: list[Box], budget: int) -> list[tuple[int, int, Box]]:
    """Consecutive frames grouped under the union of their boxes, ``(start, stop, box)``, each group's frames times
    its box's voxels at most ``budget`` (one frame at least)."""

    def union(a: tuple[slice, ...], b: tuple[slice, ...]) -> tuple[slice, slice, slice]:
        return tuple(slice(min(x.start, y.start), max(x.stop, y.stop)) for x, y in zip(a, b, strict=True))  # type: ignore[return-value]

    def size(box: tuple[slice, ...]) -> int:
        return math.prod(s.stop - s.start for s in box)

    out: list[tuple[int, int, Box]] = []
    start, box = 0, boxes[0]
    for t in range(1, len(boxes)):
        grown = union(box, boxes[t])
        if (t + 1 - start) * size(grown) > budget:
            out.append((start, t, box))
            start, box = t, boxes[t]
        else:
            box = grown
    out.append((start, len(boxes), box))
    return out


def _radius(sigma: float) -> int:
    """The half-width in samples of :func:`_smooth_frames`' kernel of ``sigma`` samples (0 for no smoothing)."""
    return max(1, int(math.ceil(3 * sigma))) if sigma > 0 else 0


def _tiles(volumes: Tensor, band: float, reach: int, align: int = 1) -> list[tuple[slice, Box, Box]]:
    """The pieces a sequence's fields are made in: ``(frames, box, inner)``. Consecutive frames share the union of
    their objects' boxes grown by the band and a voxel (``inner``, relative to ``box``), at most about
    ``CHUNK_VOXELS / 4`` voxels a piece; ``box`` is that grown further by the smoothing's ``reach`` (samples: the
    kernels' half-widths, :func:`_radius`, summed), its lower corner on a multiple of ``align`` (clipped to the grid
    throughout)."""
    grid = volumes.shape[1:]
    edt = int(math.ceil(band + 0.5)) + 1  # samples: at least the band and half a voxel in world units on every axis
    tiles = []
    for start, stop, inner in _chunks(_boxes(volumes, edt), CHUNK_VOXELS // 4):
        box = tuple(
            slice(max(s.start - reach, 0) // align * align, min(s.stop + reach, n))
            for s, n in zip(inner, grid, strict=True)
        )
        rel = tuple(slice(s.start - o.start, s.stop - o.start) for s, o in zip(inner, box, strict=True))
        tiles.append((slice(start, stop), box, rel))
    return tiles  # type: ignore[return-value]


def signed_distance(
    volumes: Tensor,
    spacing: Tensor | tuple[float, float, float] | float = 1.0,
    *,
    band: float = 6.0,
    smooth: float = 0.0,
) -> Tensor:
    """Signed distance fields of a volume sequence.

    Args:
        volumes: ``(T, D, H, W)`` occupancy (bool or 0/1 integers) or the paper's distances (float, ``>= 0``,
            0 outside).
        spacing: ``(3,)`` voxel size in world units, array-axis order.
        band: outside distances are computed up to ``band`` voxels and clamped there.
        smooth: Gaussian smoothing of the result, standard deviation in voxels (0: none).

    Returns:
        ``(T, D, H, W)`` float32 signed distance in world units, positive inside, on the input's device.

    Example:
        >>> occ = torch.zeros(2, 9, 9, 9, dtype=torch.bool); occ[:, 2:7, 2:7, 2:7] = True
        >>> sdf = signed_distance(occ)
        >>> float(sdf[0, 4, 4, 4]), float(sdf[0, 1, 4, 4])
        (2.5, -0.5)
    """
    volumes = check_volumes(volumes, frames=1)
    sp = tuple(float(s) for s in check_vector3(spacing, "spacing", positive=True))
    out = torch.full(volumes.shape, -band * min(sp), dtype=torch.float32, device=volumes.device)
    occupancy = is_occupancy(volumes)
    depth = 0.0
    for frames, box, inner in _tiles(volumes, band, _radius(smooth)):
        out[(frames, *box)], depth = _sdf_box(volumes[(frames, *box)], inner, occupancy, sp, band, smooth, depth)
    return out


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
        radius = _radius(s)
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


def _select(rows: tuple[int, ...], index: int | slice | Sequence[int] | Tensor) -> tuple[int, ...]:
    """``rows`` at ``index``: a frame, a slice, frame numbers, or a long tensor of them (read back once)."""
    if isinstance(index, int):
        index = slice(index, index + 1)
    if isinstance(index, slice):
        return rows[index]
    picked = index.tolist() if isinstance(index, Tensor) else list(index)
    return tuple(rows[t] for t in picked)


@dataclasses.dataclass(frozen=True)
class FrameFields:
    """Float signed distance fields ``(T, D, H, W)`` of the frames a fit reads.

    Selecting frames (:meth:`frames`) copies nothing; :meth:`dense` gives them as a tensor (a view where the rows
    form a run).

    Attributes:
        data: ``(S, D, H, W)`` the stored frames.
        rows: ``(T,)`` the stored row of each frame, ``-1`` where the frame is not kept.

    Example:
        >>> f = FrameFields.of(torch.arange(6.0).reshape(6, 1, 1, 1))
        >>> f.frames(slice(2, 4)).dense().flatten().tolist(), f.shape
        ([2.0, 3.0], torch.Size([6, 1, 1, 1]))
    """

    data: Tensor
    rows: tuple[int, ...]

    @staticmethod
    def of(fields: Tensor) -> FrameFields:
        """Every frame of the float ``(T, D, H, W)`` ``fields``, stored as they are (no copy)."""
        return FrameFields(fields, tuple(range(fields.shape[0])))

    @property
    def shape(self) -> torch.Size:
        return torch.Size((len(self.rows), *self.data.shape[1:]))

    @property
    def dtype(self) -> torch.dtype:
        return self.data.dtype

    @property
    def device(self) -> torch.device:
        return self.data.device

    @property
    def copies(self) -> bool:
        """Whether :meth:`dense` copies (the rows are no run): then a fit reads the frames a chunk at a time."""
        first = self.rows[0] if self.rows else 0
        return self.rows != tuple(range(first, first + len(self.rows)))

    @property
    def nbytes(self) -> int:
        return self.data.numel() * self.data.element_size()

    def __len__(self) -> int:
        return len(self.rows)

    def frames(self, index: int | slice | Sequence[int] | Tensor) -> FrameFields:
        """The frames ``index`` (a frame, a slice, frame numbers, or a long tensor of them) of these."""
        return FrameFields(self.data, _select(self.rows, index))

    def released(self) -> FrameFields:
        """These frames with none of them stored: the same shape, the data freed (once nothing else holds it), every
        read an error."""
        return FrameFields(self.data.new_empty((0, *self.data.shape[1:])), (-1,) * len(self.rows))

    def dense(self) -> Tensor:
        """``(T, D, H, W)`` fields of these frames; a frame that is not stored is an error."""
        missing = [t for t, r in enumerate(self.rows) if r < 0]
        if missing:
            raise ValueError(f"frames {missing[:8]} of these {len(self.rows)} are not stored: select stored frames")
        if not self.copies:
            first = self.rows[0] if self.rows else 0
            return self.data[first : first + len(self.rows)]
        return self.data.index_select(0, torch.tensor(self.rows, dtype=torch.long, device=self.device))


@dataclasses.dataclass(frozen=True)
class BlockFields:
    """Signed distance fields ``(T, D, H, W)`` kept only where they differ from the clamped band value: blocks of
    ``BLOCK^3`` voxels in int16 fixed point (a step of ``max |S_t| / 32767`` a frame), the rest ``fill``. A thin
    tree at 128^3 keeps about 17 % of its 8^3 blocks, the arm 10 %: 0.3 bytes a voxel instead of float32's 4. The
    interface of :class:`FrameFields`; :meth:`dense` copies, so a fit reads these a chunk of frames at a time.

    Attributes:
        data: ``(N, b, b, b)`` int16 blocks of the stored frames, frame by frame, each ``value / scale``.
        scale: ``(N,)`` float32 step of each block (its frame's).
        place: ``(N,)`` long index of each block in its frame's grid of blocks (``(D, H, W)`` divided by ``b``,
            rounded up; C order).
        offsets: ``(S + 1,)`` stored frame ``k`` holds the blocks ``offsets[k]:offsets[k + 1]``.
        rows: ``(T,)`` the stored frame of each frame, ``-1`` where the frame is not kept.
        grid: ``(D, H, W)``; fill: the value everywhere outside the blocks (``-band``, world units).
    """

    data: Tensor
    scale: Tensor
    place: Tensor
    offsets: tuple[int, ...]
    rows: tuple[int, ...]
    grid: tuple[int, int, int]
    fill: float

    @property
    def shape(self) -> torch.Size:
        return torch.Size((len(self.rows), *self.grid))

    @property
    def dtype(self) -> torch.dtype:
        return self.scale.dtype

    @property
    def device(self) -> torch.device:
        return self.data.device

    @property
    def copies(self) -> bool:
        return True

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.data, self.scale, self.place))

    def __len__(self) -> int:
        return len(self.rows)

    def frames(self, index: int | slice | Sequence[int] | Tensor) -> BlockFields:
        """The frames ``index`` of these (as :meth:`FrameFields.frames`)."""
        return dataclasses.replace(self, rows=_select(self.rows, index))

    def released(self) -> BlockFields:
        """These frames with none of them stored (as :meth:`FrameFields.released`)."""
        empty = self.data.new_empty((0, *self.data.shape[1:]))
        return BlockFields(empty, self.scale[:0], self.place[:0], (0,), (-1,) * len(self.rows), self.grid, self.fill)

    def dense(self) -> Tensor:
        """``(T, D, H, W)`` float32 fields of these frames; a frame that is not stored is an error."""
        missing = [t for t, r in enumerate(self.rows) if r < 0]
        if missing:
            raise ValueError(f"frames {missing[:8]} of these {len(self.rows)} are not stored: select stored frames")
        b, (d, h, w) = self.data.shape[-1], self.grid
        nb = [-(-n // b) for n in (d, h, w)]
        per_frame, frames = nb[0] * nb[1] * nb[2], len(self.rows)
        out = torch.full((frames * per_frame, b, b, b), self.fill, dtype=self.dtype, device=self.device)
        spans = [(self.offsets[r], self.offsets[r + 1]) for r in self.rows]
        if any(z > a for a, z in spans):
            src = torch.cat([torch.arange(a, z) for a, z in spans]).to(self.device)
            shift = torch.cat([torch.full((z - a,), k * per_frame) for k, (a, z) in enumerate(spans)]).to(self.device)
            values = self.data.index_select(0, src).to(self.dtype)
            values.mul_(self.scale.index_select(0, src).view(-1, 1, 1, 1))
            out.index_copy_(0, self.place.index_select(0, src) + shift, values)
        out = out.view(frames, *nb, b, b, b).permute(0, 1, 4, 2, 5, 3, 6)
        return out.reshape(frames, nb[0] * b, nb[1] * b, nb[2] * b)[:, :d, :h, :w].contiguous()


def kept_voxels(occupied: Tensor, band: float) -> int:
    """About how many voxels :class:`BlockFields` keeps of a frame whose object is ``occupied`` ``(D, H, W)``: those
    of the ``BLOCK^3`` blocks within ``band + 2`` voxels of it (the smoothing spreads the band by a voxel or two).
    For :func:`artiseg.core.fit.memory_estimate`, before any field is made."""
    reach = int(math.ceil(band)) + 2
    grown = occupied[None, None].float()
    for axis in range(3):  # the box's maximum, one axis at a time (a 17^3 window at once took 23 s at 128^3)
        size = [1, 1, 1]
        size[axis] = 2 * reach + 1
        grown = F.max_pool3d(grown, tuple(size), stride=1, padding=tuple(k // 2 for k in size))
    blocks = F.max_pool3d(grown, BLOCK, stride=BLOCK, ceil_mode=True)
    return int(blocks.sum()) * BLOCK**3


def _steps(fields: Tensor) -> Tensor:
    """``(F,)`` the int16 step of each frame of ``fields`` ``(F, D, H, W)``: ``max |S_t| / 32767``."""
    return fields.abs().flatten(1).amax(1).clamp(min=torch.finfo(fields.dtype).tiny) / _INT16_STEPS


def _blocks(
    fields: Tensor, fill: float, corner: tuple[int, int, int] = (0, 0, 0), grid: tuple[int, int, int] | None = None
) -> tuple[Tensor, Tensor, Tensor, list[int]]:
    """Float32 ``fields`` ``(F, d, h, w)`` as :class:`BlockFields` keeps them: ``(blocks, scale, place, counts)``,
    ``counts[k]`` the blocks kept of frame ``k``: those with a value further than half a step from ``fill`` (a
    block left out reads ``fill``, so every voxel is within half a step of its value, plus float32 rounding).

    ``fields`` may be a box of the frames, whose lower corner is the block ``corner`` of a ``grid`` ``(D, H, W)``
    (default: the fields' own shape) and outside which the frames read ``fill``: ``place`` then indexes the grid's
    blocks."""
    b, f, (d, h, w) = BLOCK, fields.shape[0], fields.shape[1:]
    nb = [-(-n // b) for n in (d, h, w)]
    padded = fields.new_full((f, nb[0] * b, nb[1] * b, nb[2] * b), fill)
    padded[:, :d, :h, :w] = fields
    cells = padded.view(f, nb[0], b, nb[1], b, nb[2], b).permute(0, 1, 3, 5, 2, 4, 6).reshape(f, -1, b, b, b)
    step = _steps(fields).clamp(min=abs(fill) / _INT16_STEPS)  # the frame outside the box reads fill
    keep = (cells - fill).abs().flatten(2).amax(2) > step.view(-1, 1) / 2  # (F, blocks a frame)
    frame, place = torch.nonzero(keep, as_tuple=True)
    kept = cells[frame, place] / step[frame].view(-1, 1, 1, 1)
    blocks = torch.round(kept).clamp_(-_INT16_STEPS, _INT16_STEPS).to(torch.int16)
    if grid is not None:  # the box's blocks among the grid's
        whole = [-(-n // b) for n in grid]
        z, y, x = place // (nb[1] * nb[2]), place // nb[2] % nb[1], place % nb[2]
        place = ((z + corner[0]) * whole[1] + y + corner[1]) * whole[2] + x + corner[2]
    return blocks, step[frame], place, keep.sum(1).tolist()


def fit_fields(
    volumes: Tensor,
    spacing: Tensor | tuple[float, float, float] | float,
    *,
    band: float,
    smooth: float,
    final_smooth: float,
    keep: Sequence[int],
    compact: bool = True,
    compact_em: bool = False,
    checked: bool = False,
) -> tuple[FrameFields | BlockFields, FrameFields | BlockFields]:
    """The two sets of fields a fit reads, made in one pass over the frames, a chunk of frames at a time.

    Args:
        volumes: ``(T, D, H, W)`` as :func:`signed_distance`.
        spacing: ``(3,)``.
        band: outside distances are clamped at ``band`` voxels.
        smooth: the EM's fields' total smoothing (voxels); final_smooth: the final fields' (at most ``smooth``).
        keep: the frames whose EM fields are stored (the start's and EM's frames, frame 0 among them).
        compact: keep the final fields as :class:`BlockFields`; False keeps them float32 (:class:`FrameFields`).
        compact_em: keep the EM's fields as :class:`BlockFields` too (a long sequence on a fine grid: 0.4 GB of
            float32 for 51 frames at 128^3, some 0.04 GB so); each read then materialises its frames.
        checked: ``volumes`` are :func:`~artiseg.checks.check_volumes`'s output already (:func:`artiseg.fit`
            checks them first): not checked again.

    Returns:
        ``(em, final)``: the EM's fields of the frames ``keep`` (float32, or int16 blocks; each is the final field smoothed further,
        by ``sqrt(smooth^2 - final_smooth^2)``, as :func:`gaussian_smooth` would on all frames at once), and the
        final fields of every frame, on the volumes' device.
    """
    if not checked:
        volumes = check_volumes(volumes, frames=1)
    sp = check_vector3(spacing, "spacing", positive=True)
    sp_t = tuple(float(s) for s in sp)
    frames, device = volumes.shape[0], volumes.device
    keep = sorted({int(t) for t in keep})
    if any(t < 0 or t >= frames for t in keep):
        raise ValueError(f"keep: frames {keep} outside 0..{frames - 1}")
    occupancy = is_occupancy(volumes)
    grid = tuple(volumes.shape[1:])
    fill = -band * min(sp_t)
    extra = math.sqrt(max(smooth**2 - final_smooth**2, 0.0))
    em = None if compact_em else torch.full((len(keep), *grid), fill, dtype=torch.float32, device=device)
    final = None if compact else torch.full((frames, *grid), fill, dtype=torch.float32, device=device)
    pieces: list[tuple[Tensor, Tensor, Tensor, list[int]]] = []  # _blocks' pieces of the final fields
    em_pieces: list[tuple[Tensor, Tensor, Tensor, list[int]]] = []  # and of the EM's, where those are blocks too
    row_of = {t: k for k, t in enumerate(keep)}
    # Each piece's box holds the reach of the final smoothing and the EM's further one: the fields beyond it read the
    # band value, as on the whole grid. Its corner lies on the blocks' grid.
    depth = 0.0
    for frames_, box, inner in _tiles(volumes, band, _radius(final_smooth) + _radius(extra), align=BLOCK):
        start, stop = frames_.start, frames_.stop
        values, depth = _sdf_box(volumes[(frames_, *box)], inner, occupancy, sp_t, band, final_smooth, depth)
        corner = (box[0].start // BLOCK, box[1].start // BLOCK, box[2].start // BLOCK)
        if final is None:
            pieces.append(_blocks(values, fill, corner, grid))  # type: ignore[arg-type]
        else:
            final[(slice(start, stop), *box)] = values
        picked = [t for t in range(start, stop) if t in row_of]
        if picked:
            local = torch.tensor([t - start for t in picked], device=device)
            chosen = values.index_select(0, local)
            chosen = _smooth_frames(chosen, extra, sp) if extra > 0 else chosen
            if em is None:
                em_pieces.append(_blocks(chosen, fill, corner, grid))  # type: ignore[arg-type]
            else:
                em[row_of[picked[0]] : row_of[picked[-1]] + 1][(slice(None), *box)] = chosen
        release_freed()  # the chunk's temporaries (artiseg.core.memory)
    em_rows = tuple(row_of.get(t, -1) for t in range(frames))
    em_fields = FrameFields(em, em_rows) if em is not None else _block_fields(em_pieces, em_rows, grid, fill)
    if final is not None:
        return em_fields, FrameFields.of(final)
    return em_fields, _block_fields(pieces, tuple(range(frames)), grid, fill)  # type: ignore[arg-type]


def _block_fields(
    pieces: list[tuple[Tensor, Tensor, Tensor, list[int]]], rows: tuple[int, ...], grid: tuple[int, ...], fill: float
) -> BlockFields:
    """:class:`BlockFields` of the pieces :func:`_blocks` cut, frame by frame, ``rows`` as the attribute."""
    data, scale, place = (torch.cat([p[k] for p in pieces]) for k in range(3))
    offsets = tuple(int(x) for x in np.cumsum([0, *[n for p in pieces for n in p[3]]]))
    return BlockFields(data, scale, place, offsets, rows, grid, fill)  # type: ignore[arg-type]
