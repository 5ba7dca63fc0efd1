r"""The Markov random field prior on labels (the paper's eq. 1).

.. math:: \pi_i(y) = \frac{\exp(\alpha_i + \beta \kappa_i(y))}{\sum_k \exp(\alpha_k + \beta \kappa_k(y))}

where :math:`\kappa_i(y)` is the expected number of the 26 neighbours of :math:`y` labelled :math:`i`: a
3x3x3 convolution (centre 0) of the posteriors scattered on the grid, computed as a box sum along the three axes in
turn less the centre (the same sum; ``conv3d`` with one channel a label built a 27-fold copy of the grids for its
matrix product: 0.8 GB for 110 labels at 48^3, several GB for 30 parts at 128^3). Voxels outside the frame-0 object
carry no posterior and so do not vote: a surface voxel is not pulled towards label 0 by the empty space around it.

:class:`NeighbourCounts`, which EM uses, runs the same three passes on the voxels that each pass's result is read at
only (:func:`neighbour_tables`, :func:`sparse_box_counts`): the object's voxels, those one step from them along the
last axis, and those one step from these along the middle one, each a sum of three gathered values in the order the
box sums add them, so the counts are the box sums' to the bit. A thin tree's bounding box holds 20 to 40 times its
voxels: the 30-link creature at 128^3 (19,816 voxels in a box of 772,540) took 156 ms for 31 labels on the box,
3-7 ms so.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .grid import unravel

__all__ = [
    "neighbour_kernel",
    "box_sum",
    "grid_neighbour_counts",
    "neighbour_counts",
    "neighbour_tables",
    "sparse_box_counts",
    "mrf_log_prior",
    "NeighbourCounts",
]


def neighbour_kernel(*, dtype: torch.dtype = torch.float32, device: torch.device | None = None) -> Tensor:
    """The 26-neighbour kernel ``(1, 1, 3, 3, 3)``: ones with a zero centre."""
    k = torch.ones(1, 1, 3, 3, 3, dtype=dtype, device=device)
    k[0, 0, 1, 1, 1] = 0
    return k


def box_sum(grids: Tensor) -> Tensor:
    """``(C, D, H, W)``: for every voxel, the sum of each grid ``(C, D, H, W)`` over the 3x3x3 box around it, zero
    beyond the grid: three passes of a 3-tap sum along the axes (a few copies of the grids, no more)."""
    out = grids
    for axis in (1, 2, 3):
        n = out.shape[axis]
        pad = [0] * 6
        pad[2 * (3 - axis)] = pad[2 * (3 - axis) + 1] = 1
        padded = F.pad(out, pad)
        out = padded.narrow(axis, 0, n) + padded.narrow(axis, 1, n)
        out += padded.narrow(axis, 2, n)
        del padded
    return out


def grid_neighbour_counts(grids: Tensor, kernel: Tensor | None = None) -> Tensor:
    """``(C, D, H, W)``: for every voxel, the sum of each grid ``(C, D, H, W)`` (bool or float) over its 26
    neighbours (float64 for bool input); with a ``kernel`` ``(1, 1, 3, 3, 3)``, that 3x3x3 convolution instead."""
    x = grids.double() if grids.dtype == torch.bool else grids
    if kernel is None:
        return box_sum(x) - x
    return F.conv3d(x[:, None], kernel.to(x.dtype), padding=1)[:, 0]


def neighbour_counts(
    prob: Tensor, flat: Tensor, shape: tuple[int, int, int], kernel: Tensor | None = None
) -> Tensor:  # fmt: skip
    """Expected 26-neighbour label counts.

    Args:
        prob: ``(C, P)`` posteriors of the ``P`` object voxels.
        flat: ``(P,)`` their flat indices in the ``(D, H, W)`` grid.
        shape: ``(D, H, W)``.
        kernel: ``(1, 1, 3, 3, 3)`` (default: the 26 neighbours, :func:`neighbour_kernel`, by box sums).

    Returns:
        ``(C, P)``: for each voxel and label, the sum of that label's posterior over its 26 neighbours.
    """
    voxels = shape[0] * shape[1] * shape[2]
    step = max(1, _GRID_VOXELS // max(voxels, 1))  # labels a batch: each is counted alone, so the same counts
    out = []
    for start in range(0, prob.shape[0], step):
        part = prob[start : start + step]
        grid = prob.new_zeros(part.shape[0], voxels)
        grid[:, flat] = part
        counts = grid_neighbour_counts(grid.reshape(part.shape[0], *shape), kernel)
        out.append(counts.reshape(part.shape[0], -1)[:, flat])
        del grid, counts
    return out[0] if len(out) == 1 else torch.cat(out)


def neighbour_tables(index: Tensor, shape: tuple[int, int, int]) -> tuple[Tensor, Tensor, Tensor]:
    """The gathers of :func:`sparse_box_counts` for the voxels ``index`` ``(P, 3)`` (long, distinct) of a
    ``(D, H, W)`` grid: three ``(3, N_k)`` long tables, pass ``k`` reading its input at ``N_k`` voxels' steps
    ``-1, 0, +1`` along axis ``k``. Pass 3 yields the ``P`` voxels; pass 2 the voxels one step or none from them
    along the last axis; pass 1 the voxels one step or none from those along the middle axis. An entry past the
    input's length (its last index + 1) stands for a voxel beyond the grid or outside the object: zero."""
    dev = index.device
    size = torch.tensor(shape, device=dev)
    strides = torch.tensor([shape[1] * shape[2], shape[2], 1], device=dev)

    def step(axis: int) -> Tensor:
        e = torch.zeros(3, dtype=torch.long, device=dev)
        e[axis] = 1
        return e

    def around(coords: Tensor, axis: int) -> Tensor:  # the voxels one step or none from ``coords`` along ``axis``
        c = torch.cat([coords - step(axis), coords, coords + step(axis)])
        c = c[((c >= 0) & (c < size)).all(-1)]
        flat = torch.unique(c @ strides)  # sorted: the voxels in grid order
        return torch.stack([flat // strides[0], (flat // strides[1]) % shape[1], flat % shape[2]], -1)

    def lookup(coords: Tensor) -> Tensor:  # (V,) grid -> place of each voxel of ``coords``, -1 elsewhere
        table = torch.full((shape[0] * shape[1] * shape[2],), -1, dtype=torch.long, device=dev)
        table[coords @ strides] = torch.arange(len(coords), device=dev)
        return table

    def gathers(coords: Tensor, axis: int, source: Tensor) -> Tensor:
        places = lookup(source)
        out = []
        for sign in (-1, 0, 1):
            c = coords + sign * step(axis)
            inside = ((c >= 0) & (c < size)).all(-1)
            got = places[(c.clamp(min=0) @ strides).clamp(max=len(places) - 1)]
            out.append(torch.where(inside & (got >= 0), got, torch.full_like(got, len(source))))
        return torch.stack(out)

    second = around(index, 2)
    first = around(second, 1)
    return gathers(first, 0, index), gathers(second, 1, first), gathers(index, 2, second)


def sparse_box_counts(prob: Tensor, tables: tuple[Tensor, Tensor, Tensor]) -> Tensor:
    """``(C, P)``: the 26-neighbour sums of ``prob`` ``(C, P)`` over the voxels of :func:`neighbour_tables` (the
    values of :func:`neighbour_counts` to the bit: each pass adds the same three values in the same order)."""
    out = prob
    for table in tables:
        padded = torch.cat([out, out.new_zeros(out.shape[0], 1)], 1)  # the last column: zero
        summed = padded.index_select(1, table[0]) + padded.index_select(1, table[1])
        summed += padded.index_select(1, table[2])
        out = summed
    return out - prob


_GRID_VOXELS = 1 << 23  # label grid voxels counted at once (the box sums hold about 3 copies: some 100 MB)


def mrf_log_prior(alpha: Tensor, beta: Tensor, counts: Tensor) -> Tensor:
    """Log of the prior, ``log_softmax(alpha + beta * counts)`` over labels.

    Args:
        alpha: ``(C,)``; beta: scalar tensor; counts: ``(C, P)``.

    Returns:
        ``(C, P)``.
    """
    return torch.log_softmax(alpha.unsqueeze(-1) + beta * counts, dim=0)


class NeighbourCounts(nn.Module):
    """Module form of :func:`neighbour_counts` for one object, by :func:`sparse_box_counts` (the same values): the
    voxel indices on the object's bounding box and the gathers are buffers, so ``.to(device)`` moves them.

    Shape:
        - Input: ``(C, P)``. Output: ``(C, P)``.
    """

    def __init__(self, flat: Tensor, shape: tuple[int, int, int]) -> None:
        super().__init__()
        index = unravel(flat.detach(), shape)
        lo = index.amin(0) if len(index) else index.new_zeros(3)
        box = (index.amax(0) - lo + 1) if len(index) else index.new_ones(3)
        self.shape = tuple(int(s) for s in box)
        local = index - lo
        self.register_buffer("flat", (local[:, 0] * self.shape[1] + local[:, 1]) * self.shape[2] + local[:, 2])
        for name, table in zip(("first", "second", "third"), neighbour_tables(local, self.shape), strict=True):
            self.register_buffer(name, table)

    def forward(self, prob: Tensor) -> Tensor:
        return sparse_box_counts(prob, (self.first, self.second, self.third))  # type: ignore[arg-type]

    def touching(self, labels: Tensor, count: int) -> Tensor:
        """``(C, C)`` bool: the labels ``0..C-1`` of the object voxels ``labels`` ``(P,)`` that are 26-neighbours
        somewhere (the diagonal: a label with two neighbouring voxels). What ``counts(onehot) > 0`` gives, on one
        integer grid of the box instead of ``C`` float ones."""
        grid = labels.new_full((self.shape[0] * self.shape[1] * self.shape[2],), -1)
        grid[self.flat] = labels  # type: ignore[index]
        grid = grid.view(self.shape)
        touch = torch.zeros(count, count, dtype=torch.bool, device=labels.device)
        size = self.shape
        for di, dj, dk in _HALF_OFFSETS:  # each neighbour pair once; the other half is the transpose
            a = grid[max(0, -di) : size[0] - max(0, di), max(0, -dj) : size[1] - max(0, dj),
                     max(0, -dk) : size[2] - max(0, dk)]  # fmt: skip
            b = grid[max(0, di) : size[0] - max(0, -di), max(0, dj) : size[1] - max(0, -dj),
                     max(0, dk) : size[2] - max(0, -dk)]  # fmt: skip
            both = (a >= 0) & (b >= 0)
            touch[a[both], b[both]] = True
        return touch | touch.T


# the 13 offsets (i, j, k) > (0, 0, 0) lexicographically: with their negatives, the 26 neighbours
_HALF_OFFSETS = [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) > (0, 0, 0)]
