"""``artiseg eval``: a result scored against ground truth."""

from __future__ import annotations

import argparse
import json
import math
from typing import Any


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("eval", parents=[common], help="score a result against ground truth")
    p.add_argument("result", help="result .npz from 'artiseg fit'")
    p.add_argument("truth", help=".npz with gt_labels (and gt_poses), e.g. from 'artiseg synth'")
    p.add_argument("--json", action="store_true", help="print the scores as JSON (null where not computed)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..core.result import FitResult
    from ..metrics import load_truth, score_result

    scores = score_result(FitResult.load(args.result), load_truth(args.truth))
    if args.json:  # strict JSON: a score that could not be computed (NaN) is null
        print(json.dumps(_no_nan(scores), indent=2, allow_nan=False))
    else:
        print_scores(scores)
    return 0


def print_scores(scores: dict[str, Any]) -> None:
    """The scores of :func:`~artiseg.metrics.score_result` (or ``evaluate(...).as_dict()``) as text."""
    print(f"voxel accuracy  {scores['accuracy']:.4f}")
    print(f"mean IoU        {scores['mean_iou']:.4f}")
    print(f"Rand index      {scores['rand_index']:.4f}")
    print(f"object voxels   {scores['object_accuracy']:.4f} with the right part (of the true object's voxels)")
    if "decidable_not_computed" in scores:
        print(f"decided voxels  not computed: {scores['decidable_not_computed']}")
    elif math.isfinite(scores["decidable_accuracy"]):
        print(f"decided voxels  {scores['decidable_accuracy']:.4f} with the right part, of the "
              f"{scores['decidable_fraction']:.0%} of the object that the volumes decide (their true motion fits them "
              "better than any other part's; artiseg.metrics.evidence_margin)")  # fmt: skip
    if "epe_not_computed" in scores:
        print(f"mean EPE        not computed: {scores['epe_not_computed']}")
        return
    print(f"mean EPE        {scores['epe']:.3f} voxel (per part: {', '.join(f'{e:.3f}' for e in scores['epe_per_part'])};"
          f" max {scores['epe_max']:.2f})")  # fmt: skip


def _no_nan(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _no_nan(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_no_nan(v) for v in value]
    return value
