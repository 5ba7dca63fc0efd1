"""Scores of a fit against ground truth (:mod:`~artiseg.metrics.scores`), and ground-truth files
(:mod:`~artiseg.metrics.truth`)."""

from __future__ import annotations

from .scores import (
    DECIDABLE_MARGIN,
    SegmentationScores,
    end_point_error,
    evaluate,
    evidence_margin,
    match_parts,
    segmentation_scores,
)
from .truth import GroundTruth, load_truth, score_result

__all__ = [
    "DECIDABLE_MARGIN",
    "SegmentationScores",
    "match_parts",
    "segmentation_scores",
    "end_point_error",
    "evidence_margin",
    "evaluate",
    "GroundTruth",
    "load_truth",
    "score_result",
]
