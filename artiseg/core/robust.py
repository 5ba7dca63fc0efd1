r"""Robust statistics used across the fit: one definition of each.

- :func:`cauchy_rho`, :func:`cauchy_weight`: the Cauchy (Lorentzian) loss of a residual :math:`r` at scale
  :math:`c`, :math:`\rho(r) = \tfrac{c^2}{2}\log(1 + (r/c)^2)`, and its IRLS weight
  :math:`w(r) = \rho'(r)/r = 1 / (1 + (r/c)^2)`; with no scale both are plain least squares
  (:math:`\rho = r^2/2`, :math:`w = 1`).
- :func:`mad_sigma`: the normal-consistent median absolute deviation about 0, :math:`1.4826\,\mathrm{med}|r|`
  (for Gaussian residuals of standard deviation :math:`\sigma` it estimates :math:`\sigma`; 1.4826 is
  :math:`1/\Phi^{-1}(3/4)`).
- :func:`lbfgs_minimise`: ``torch.optim.LBFGS`` with a strong-Wolfe line search on a scalar objective of some
  tensors, the closure written once.

References:
    Huber & Ronchetti, *Robust Statistics*, 2nd ed., Wiley 2009 (the MAD, 1.4826; M-estimators and IRLS).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

__all__ = ["MAD_TO_SIGMA", "cauchy_rho", "cauchy_weight", "mad_sigma", "lbfgs_minimise"]

MAD_TO_SIGMA = 1.4826  # 1 / Phi^-1(3/4): the MAD of a normal distribution times this is its sigma


def cauchy_rho(r: Tensor, scale: float | None) -> Tensor:
    """The Cauchy loss of residuals ``r`` (any shape) at ``scale`` (same units), or ``r^2 / 2`` for None."""
    if scale is None:
        return 0.5 * r * r
    return 0.5 * scale * scale * torch.log1p((r / scale) ** 2)


def cauchy_weight(r: Tensor, scale: float | None) -> Tensor:
    """The IRLS weight ``1 / (1 + (r / scale)^2)`` of residuals ``r`` (any shape), or ones for None."""
    if scale is None:
        return torch.ones_like(r)
    return 1.0 / (1.0 + (r / scale) ** 2)


def mad_sigma(r: Tensor, dim: int = -1) -> Tensor:
    """``1.4826 * median(|r|)`` along ``dim``: a noise level robust to outliers (the median of an even count is
    torch's lower middle value)."""
    return MAD_TO_SIGMA * r.abs().median(dim=dim).values


def lbfgs_minimise(
    params: Sequence[Tensor], objective: Callable[[], Tensor], *, iterations: int, **options: float | int
) -> None:
    """Minimise ``objective()`` over ``params`` (leaf tensors that require grad) in place: one
    ``torch.optim.LBFGS`` step of at most ``iterations`` iterations, strong-Wolfe line search, ``lr=1``;
    ``options`` go to ``torch.optim.LBFGS`` (``tolerance_change``, ``history_size``, ...). Runs with grad enabled
    whatever the caller's mode."""
    opt = torch.optim.LBFGS(list(params), lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe", **options)

    def closure() -> Tensor:
        opt.zero_grad()
        value = objective()
        value.backward()
        return value

    with torch.enable_grad():
        opt.step(closure)
