r"""The E-step: posteriors of the labels (the paper's eq. 4), by mean-field sweeps.

.. math:: \lambda_i(y) = \frac{\exp(E_i(y))\,\pi_i(y)}{\sum_k \exp(E_k(y))\,\pi_k(y)}

with :math:`E_i` the frame-integrated evidence (:mod:`artiseg.core.likelihood`) and :math:`\pi` the MRF prior
(:mod:`artiseg.core.mrf`) computed from the previous posterior. Each sweep recomputes the neighbour counts from the
newest posterior. Computed with ``log_softmax``, so it is exact even where evidence is hundreds of nats.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from .mrf import mrf_log_prior

__all__ = ["posterior", "e_step"]


def posterior(evidence: Tensor, log_prior: Tensor) -> Tensor:
    """``softmax(evidence + log_prior)`` over labels; both ``(C, P)``; returns ``(C, P)`` summing to 1."""
    return torch.softmax(evidence + log_prior, dim=0)


def e_step(
    evidence: Tensor,
    alpha: Tensor,
    beta: Tensor,
    counts: Callable[[Tensor], Tensor],
    previous: Tensor,
    *,
    sweeps: int = 2,
) -> tuple[Tensor, Tensor]:
    """Mean-field E-step.

    Args:
        evidence: ``(C, P)``.
        alpha: ``(C,)``; beta: scalar tensor.
        counts: maps a posterior ``(C, P)`` to neighbour counts ``(C, P)``.
        previous: ``(C, P)`` the last posterior (starts the first sweep's counts).
        sweeps: number of mean-field sweeps.

    Returns:
        The posterior ``(C, P)`` and the neighbour counts ``(C, P)`` its last sweep used.
    """
    lam = previous
    for _ in range(sweeps):
        kappa = counts(lam)
        lam = posterior(evidence, mrf_log_prior(alpha, beta, kappa))
    return lam, kappa
