"""Scores of a fit against ground truth (:mod:`~artiseg.metrics.scores`), and ground-truth files
(:mod:`~artiseg.metrics.truth`)."""

from __future__ import annotations

from . import scores, truth
from .scores import *  # noqa: F403
from .truth import *  # noqa: F403

__all__ = [*scores.__all__, *truth.__all__]
