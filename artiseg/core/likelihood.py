r"""The data term: how well each part's motion explains each voxel, and its integration over frames.

For a frame-0 voxel :math:`y` of part :math:`i`, the part's motion :math:`F_{ti}` (``frame_from_ref``) carries it
to :math:`F_{ti} y` in frame :math:`t`. Rigid motion keeps distances to the surface, so

.. math::  r_{ti}(y) = S_t(F_{ti}\,y) - S_0(y), \qquad
           \log p(S_t \mid z_i(y) = 1) = -\tfrac12 \log(2\pi\sigma_{ti}^2) - \frac{r_{ti}(y)^2}{2\sigma_{ti}^2}

(the paper's eq. 2, written with ``frame_from_ref`` instead of its inverse). Near joints the hull of frame
``t`` is not a rigid copy of frame 0's (a bent elbow covers, or uncovers, the surface of the other part), so a
voxel of a part can misfit in some frames. With ``frame_outlier`` :math:`\epsilon > 0` each part's per-frame
likelihood is the mixture :math:`(1-\epsilon)\,\mathcal N(r; 0, \sigma^2) + \epsilon / w`: a voxel that misfits in
a few frames stays with its part and those frames stop pulling on the part's motion (their weight in the
M-step is the mixture's inlier responsibility :math:`\gamma_{ti}(y)`). Label 0, "no part", has a
uniform likelihood :math:`1 / w` over a range of :math:`w` voxels of distance: voxels that no part explains
(phantom volume, noise) go there instead of bending a part's motion.

Hull consistency: a visual hull contains the object, so a voxel of part :math:`i` carried by the part's motion
stays inside every later hull, :math:`S_t(F_{ti} y) \ge 0`. A voxel that leaves the hull of some frames by more
than a margin is not (all) that part: phantom volume that no camera of frame 0 could rule out is ruled out by
the cameras of the frames in which the part has turned (shape from silhouette across time). Each such frame
costs the part a fixed ``hull_penalty`` (:func:`hull_loglik`), outside the robust mixture, so that phantom voxels
go to label 0 rather than bend a part's motion.

Integration over frames: frames are independent given the labels of frame 0, so the evidence of label
:math:`i` is the weighted sum :math:`E_i(y) = \sum_t w_t \log p(S_t \mid z_i(y) = 1)`.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import Tensor

__all__ = [
    "gaussian_loglik",
    "robust_loglik",
    "outlier_loglik",
    "integrate_frames",
    "frame_weights",
    "hull_loglik",
    "EvidenceSum",
]


def gaussian_loglik(residual: Tensor, sigma: Tensor) -> Tensor:
    """Per-voxel Gaussian log-likelihood.

    Args:
        residual: ``(T, R, P)``.
        sigma: ``(T, R)`` noise level, world units.

    Returns:
        ``(T, R, P)``.
    """
    s = sigma.unsqueeze(-1)
    return -0.5 * math.log(2 * math.pi) - torch.log(s) - 0.5 * (residual / s) ** 2


def robust_loglik(residual: Tensor, sigma: Tensor, epsilon: float, outlier: float) -> tuple[Tensor, Tensor]:
    """Per-frame mixture of the Gaussian and a uniform outlier, and the inlier responsibility.

    Args:
        residual: ``(T, R, P)``; sigma: ``(T, R)``.
        epsilon: outlier fraction in ``[0, 1)``; 0 gives the plain Gaussian and responsibility 1.
        outlier: log-density of the uniform outlier (:func:`outlier_loglik`).

    Returns:
        ``loglik`` ``(T, R, P)`` and ``inlier`` ``(T, R, P)`` responsibilities in ``[0, 1]``.
    """
    gauss = gaussian_loglik(residual, sigma)
    if epsilon <= 0:
        return gauss, torch.ones_like(gauss)
    a = gauss + math.log1p(-epsilon)
    b = torch.full_like(gauss, math.log(epsilon) + outlier)
    total = torch.logaddexp(a, b)
    return total, torch.exp(a - total)


def outlier_loglik(width: float, voxel: float) -> float:
    """Log-likelihood of label 0 per voxel and frame: uniform over ``width`` voxels of size ``voxel``."""
    return -math.log(width * voxel)


def frame_weights(frames: int, evidence_frames: float, *, like: Tensor) -> Tensor:
    """Weights ``(T,)`` of the frames used as evidence: 1 each, or rescaled to sum to ``evidence_frames``."""
    w = like.new_ones(frames)
    if evidence_frames > 0:
        w = w * (evidence_frames / frames)
    return w


def integrate_frames(loglik: Tensor, outlier: float, weights: Tensor) -> Tensor:
    """Sum the evidence of all frames for every label.

    Args:
        loglik: ``(T, R, P)`` part log-likelihoods.
        outlier: label 0's log-likelihood per voxel and frame.
        weights: ``(T,)`` frame weights.

    Returns:
        ``(R + 1, P)``: row 0 is label 0, rows 1..R the parts.
    """
    parts = torch.einsum("t,trp->rp", weights, loglik)
    background = (weights.sum() * outlier).expand(1, loglik.shape[-1])
    return torch.cat([background.to(parts.dtype), parts], dim=0)


def hull_loglik(sampled: Tensor, margin: float, penalty: float, frames: int, tolerance: float = 0.0) -> Tensor:
    """The hull-consistency evidence of every part: ``-penalty`` per frame in which the moved voxel lies more than
    ``margin`` outside that frame's hull, beyond a free ``tolerance`` fraction of the frames.

    Args:
        sampled: ``(F, R, P)`` signed distance :math:`S_t(F_{ti} y)` at the moved voxels (world units).
        margin: world units of tolerance (discretisation of the hulls).
        penalty: nats per frame outside.
        frames: the number of frames the ``F`` given ones stand for (the count is scaled by ``frames / F``, so
            the evidence does not depend on how many frames EM samples).
        tolerance: fraction of the frames that may lie outside for free (silhouette noise, aliasing).

    Returns:
        ``(R, P)`` log-likelihood, ``<= 0``.
    """
    if penalty <= 0:
        return sampled.new_zeros(sampled.shape[1:])
    return _hull_penalty((sampled < -margin).to(sampled.dtype).mean(0), penalty, frames, tolerance)


def _hull_penalty(outside: Tensor, penalty: float, frames: int, tolerance: float) -> Tensor:
    """``(R, P)``: the hull term of the fraction ``outside`` ``(R, P)`` of the frames a voxel lies outside in."""
    return (outside - tolerance).clamp(min=0) * (-penalty * frames)


@dataclasses.dataclass
class EvidenceSum:
    """The evidence of a sequence added up a chunk of frames at a time, so that no ``(frames, parts, voxels)``
    tensor of the whole sequence is held: the sum of the parts' log-likelihoods and each part's count of frames
    outside the hull (:func:`hull_loglik`), then :meth:`total`. The same evidence as :func:`integrate_frames` and
    :func:`hull_loglik` on all frames at once, up to the order of the float32 sums.

    Args:
        margin: world units a moved voxel may lie outside a hull for free (the hull term's ``margin``).
    """

    margin: float = 0.0
    loglik: Tensor | None = None  # (R, P): sum over the frames added
    outside: Tensor | None = None  # (R, P): frames outside by more than `margin`
    frames: int = 0

    def add(self, loglik: Tensor, sampled: Tensor | None = None) -> None:
        """Add frames: their log-likelihoods ``(F, R, P)`` and, for the hull term, the distance ``(F, R, P)``
        sampled at the moved voxels."""
        ll = loglik.sum(0)
        self.loglik = ll if self.loglik is None else self.loglik + ll
        if sampled is not None:
            out = (sampled < -self.margin).sum(0).to(loglik.dtype)
            self.outside = out if self.outside is None else self.outside + out
        self.frames += loglik.shape[0]

    def total(
        self, outlier: float, evidence_frames: float, *, penalty: float = 0.0, stands_for: int = 0,
        tolerance: float = 0.0,
    ) -> Tensor:  # fmt: skip
        """``(R + 1, P)``: label 0's evidence, then the parts'; the frames weigh ``evidence_frames / frames``
        each (:func:`frame_weights`), and with ``penalty > 0`` the hull term for frames that stand for
        ``stands_for`` frames."""
        assert self.loglik is not None, "no frames added"
        weight = frame_weights(self.frames, evidence_frames, like=self.loglik)[0]  # the same for every frame
        parts = self.loglik * weight
        background = (self.frames * weight * outlier).expand(1, parts.shape[-1])
        if penalty > 0 and self.outside is not None:
            parts = parts + _hull_penalty(self.outside / self.frames, penalty, stands_for, tolerance)
        return torch.cat([background, parts])
