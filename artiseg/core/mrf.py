r"""The Markov random field prior on labels (the paper's eq. 1).

.. math:: \pi_i(y) = \frac{\exp(\alpha_i + \beta \kappa_i(y))}{\sum_k \exp(\alpha_k + \beta \kappa_k(y))}

where :math:`\kappa_i(y)` is the expected number of the 26 neighbours of :math:`y` labelled :math:`i`: a
3x3x3 convolution (centre 0) of the posteriors scattered on the grid. Voxels outside the frame-0 object carry
no posterior and so do not vote: a surface voxel is not pulled towards label 0 by the empty space around it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["neighbour_kernel", "grid_neighbour_counts", "neighbour_counts", "mrf_log_prior", "NeighbourCounts"]


def neighbour_kernel(*, dtype: torch.dtype = torch.float32, device: torch.device | None = None) -> Tensor:
    """The 26-neighbour kernel ``(1, 1, 3, 3, 3)``: ones with a zero centre."""
    k = torch.ones(1, 1, 3, 3, 3, dtype=dtype, device=device)
    k[0, 0, 1, 1, 1] = 0
    return k


def grid_neighbour_counts(grids: Tensor, kernel: Tensor | None = None) -> Tensor:
    """``(C, D, H, W)``: for every voxel, the sum of each grid ``(C, D, H, W)`` (bool or float) over its 26
    neighbours (a 3x3x3 convolution; float64 for bool input)."""
    x = grids.double() if grids.dtype == torch.bool else grids
    k = neighbour_kernel(dtype=x.dtype, device=x.device) if kernel is None else kernel.to(x.dtype)
    return F.conv3d(x[:, None], k, padding=1)[:, 0]


def neighbour_counts(prob: Tensor, flat: Tensor, shape: tuple[int, int, int], kernel: Tensor) -> Tensor:
    """Expected 26-neighbour label counts.

    Args:
        prob: ``(C, P)`` posteriors of the ``P`` object voxels.
        flat: ``(P,)`` their flat indices in the ``(D, H, W)`` grid.
        shape: ``(D, H, W)``.
        kernel: ``(1, 1, 3, 3, 3)`` from :func:`neighbour_kernel`.

    Returns:
        ``(C, P)``: for each voxel and label, the sum of that label's posterior over its 26 neighbours.
    """
    c = prob.shape[0]
    grid = prob.new_zeros(c, shape[0] * shape[1] * shape[2])
    grid[:, flat] = prob
    counts = grid_neighbour_counts(grid.reshape(c, *shape), kernel)
    return counts.reshape(c, -1)[:, flat]


def mrf_log_prior(alpha: Tensor, beta: Tensor, counts: Tensor) -> Tensor:
    """Log of the prior, ``log_softmax(alpha + beta * counts)`` over labels.

    Args:
        alpha: ``(C,)``; beta: scalar tensor; counts: ``(C, P)``.

    Returns:
        ``(C, P)``.
    """
    return torch.log_softmax(alpha.unsqueeze(-1) + beta * counts, dim=0)


class NeighbourCounts(nn.Module):
    """Module form of :func:`neighbour_counts` for one object: the kernel and the voxel indices are buffers,
    so ``.to(device)`` moves them.

    Shape:
        - Input: ``(C, P)``. Output: ``(C, P)``.
    """

    def __init__(self, flat: Tensor, shape: tuple[int, int, int]) -> None:
        super().__init__()
        self.shape = tuple(int(s) for s in shape)
        self.register_buffer("flat", flat.detach().clone())
        self.register_buffer("kernel", neighbour_kernel(device=flat.device))

    def forward(self, prob: Tensor) -> Tensor:
        return neighbour_counts(prob, self.flat, self.shape, self.kernel)  # type: ignore[arg-type]
