"""What EM carries from step to step (:class:`EMState`), and the frames it samples."""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from .mstep import PoseStepInfo

__all__ = ["EMState", "select_frames"]


@dataclasses.dataclass
class EMState:
    """Everything EM estimates.

    Attributes:
        rotation: ``(T, K, 3, 3)``; translation: ``(T, K, 3)``: ``frame_from_ref`` of every part.
        sigma: ``(T, K)`` noise levels (world units).
        alpha: ``(K + 1,)``; beta: scalar: MRF parameters.
        posterior: ``(K + 1, P)`` over label 0 and the parts.
        history: one dict per EM iteration (stage, parts, label changes, beta, expected log-likelihood).
        frame_info: the last pose solve over all frames.
        loglik: ``(T,)`` expected log-likelihood of each frame's evidence under the final posterior.
        converged: EM stopped because labels stopped changing.
        inlier: ``(F, K, P)`` inlier responsibilities of the EM frames (robust likelihood), or None.
    """

    rotation: Tensor
    translation: Tensor
    sigma: Tensor
    alpha: Tensor
    beta: Tensor
    posterior: Tensor
    history: list[dict[str, float]] = dataclasses.field(default_factory=list)
    frame_info: PoseStepInfo | None = None
    loglik: Tensor | None = None
    converged: bool = False
    inlier: Tensor | None = None


def select_frames(frames: int, stride: int, *, device: torch.device | None = None) -> Tensor:
    """Frames ``1..T-1`` every ``stride``-th, the last always included: ``(F,)`` long."""
    idx = list(range(stride, frames, stride))
    if not idx or idx[-1] != frames - 1:
        idx.append(frames - 1)
    return torch.tensor(idx, dtype=torch.long, device=device)
