"""The records EM passes between its stages: the state it estimates (:class:`EMState`), the start it may be
given (:class:`InitialGuess`), what each iteration and each pose solve did, and the frames it samples.

Shape:
    T frames, R parts (a start's states hold fewer while it adds them), P frame-0 object voxels, F EM frames.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import torch
from torch import Tensor

__all__ = ["EMState", "InitialGuess", "IterationRecord", "PoseStepInfo", "select_frames"]


@dataclasses.dataclass(frozen=True)
class PoseStepInfo:
    """What the pose solver did for each (frame, part): ``iterations``, ``converged`` (bool) and the final
    weighted ``cost``, each ``(T, R)``."""

    iterations: Tensor
    converged: Tensor
    cost: Tensor


@dataclasses.dataclass(frozen=True)
class IterationRecord:
    """One EM iteration.

    Attributes:
        parts: the parts it ran with.
        label_change: the fraction of voxels whose most probable label changed.
        beta: the MRF's neighbour weight after the iteration.
        expected_loglik: the expected log-likelihood of the data under the new posterior (the term the M-step
            maximises, the prior's terms left out).
    """

    parts: int
    label_change: float
    beta: float
    expected_loglik: float

    def as_dict(self) -> dict[str, float]:
        """Plain numbers, as the result file stores them: ``IterationRecord.from_dict(r.as_dict()) == r``."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> IterationRecord:
        """The record of :meth:`as_dict`'s dict (other keys, as other writers may add, are ignored); raises
        ``ValueError`` naming what is missing or not a number."""
        names = [f.name for f in dataclasses.fields(cls)]
        if not isinstance(data, Mapping) or not set(names) <= set(data):
            raise ValueError(f"an EM iteration must have the keys {names}, got {data!r:.80}")
        values = {}
        for name in names:
            value = data[name]
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"an EM iteration's {name} must be a number, got {value!r:.40}")
            values[name] = float(value)
        parts = values.pop("parts")
        if not (math.isfinite(parts) and parts == int(parts) and parts >= 0):
            raise ValueError(f"an EM iteration's parts must be a whole number, got {parts!r}")
        return cls(parts=int(parts), **values)


@dataclasses.dataclass(frozen=True)
class InitialGuess:
    """A start given to EM instead of the automatic one (``fit(init_labels=, init_poses=)``).

    Attributes:
        labels: ``(P,)`` long, 0..R, of the frame-0 object voxels.
        rotation: ``(T, R, 3, 3)`` and translation ``(T, R, 3)``: ``frame_from_ref`` poses in the fit's internal
            frame (:mod:`artiseg.core.grid`), or both None to track each part's motion from its voxels.
    """

    labels: Tensor
    rotation: Tensor | None = None
    translation: Tensor | None = None


@dataclasses.dataclass(frozen=True)
class EMState:
    """Everything EM estimates (a new state per step: ``dataclasses.replace``).

    Attributes:
        rotation: ``(T, R, 3, 3)``; translation: ``(T, R, 3)``: ``frame_from_ref`` of every part.
        sigma: ``(T, R)`` noise levels (world units).
        alpha: ``(R + 1,)``; beta: scalar: MRF parameters.
        posterior: ``(R + 1, P)`` over label 0 and the parts.
        history: one :class:`IterationRecord` per EM iteration.
        frame_info: the last pose solve over all frames.
        loglik: ``(T,)`` expected log-likelihood of each frame's evidence under the final posterior.
        converged: EM stopped because labels stopped changing.
        inlier: ``(F, R, P)`` inlier responsibilities of the EM frames (robust likelihood), or None.
        squares: ``(R, P)`` float64, every part's squared residuals (voxels) summed over all frames under the final
            motions (:mod:`artiseg.core.confidence`), set by the final stage.
    """

    rotation: Tensor
    translation: Tensor
    sigma: Tensor
    alpha: Tensor
    beta: Tensor
    posterior: Tensor
    history: list[IterationRecord] = dataclasses.field(default_factory=list)
    frame_info: PoseStepInfo | None = None
    loglik: Tensor | None = None
    converged: bool = False
    inlier: Tensor | None = None
    squares: Tensor | None = None


def select_frames(frames: int, stride: int, *, device: torch.device | None = None) -> Tensor:
    """Frames ``1..T-1`` every ``stride``-th, the last always included: ``(F,)`` long."""
    idx = list(range(stride, frames, stride))
    if not idx or idx[-1] != frames - 1:
        idx.append(frames - 1)
    return torch.tensor(idx, dtype=torch.long, device=device)
