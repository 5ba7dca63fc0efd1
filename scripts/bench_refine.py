#!/usr/bin/env python
"""The shape refinement across time (artiseg.hull.refine_shape) on the carved benchmark scenes.

    python scripts/bench_refine.py --cases arm xarm6 --true-poses            # the stage alone, on the true motions
    python scripts/bench_refine.py --cases arm xarm6                         # after a fit: the real row
    python scripts/bench_refine.py --set footprint=0.3 --set threshold=0.05  # options for silhouettes of whole voxels

Per case and camera count (silhouettes rendered from the scene's voxels by a ring of cameras, hulls carved on the
scene's grid): frame-0 shape IoU against the true object before (the labelled hull) and after the refinement,
the fraction of phantom voxels (in frame 0's hull, not in the object) that end at label 0, the fraction of the true
object's voxels kept, the accuracy on the object's voxels (the right part, matched for a fit; with --true-poses
every hull voxel takes the part of the nearest object voxel) and the seconds of the stage.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from artiseg import FitConfig, fit
from artiseg.config.fit import parse_value
from artiseg.hull import arm_cameras, carve, grid_box, refine_result, refine_shape, render_silhouettes
from artiseg.metrics import evaluate
from artiseg.scenes.arm import make_arm

PARTS = {"arm": 3, "xarm6": 7, "panda": 9, "a1": 13, "mini_cheetah": 13}


def scene(name: str, frames: int, grid: int):
    if name == "arm":
        return make_arm(frames=frames, grid=grid)
    from artiseg.scenes.robots import make_robot

    return make_robot(name, frames=frames, grid=grid)


def nearest_part_labels(hull0: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Every hull voxel labelled with the true part of its nearest object voxel (the object's own labels kept)."""
    labels = torch.where(hull0, truth, torch.zeros_like(truth))
    idx, obj = torch.nonzero(hull0 & (truth == 0)), torch.nonzero(truth > 0)
    if len(idx):
        near = torch.cdist(idx.double(), obj.double()).argmin(1)
        labels[tuple(idx.T)] = truth[tuple(obj[near].T)]
    return labels


def scores(before: torch.Tensor, after: torch.Tensor, seq, hull0: torch.Tensor) -> dict:
    obj = seq.labels > 0
    phantom = hull0 & ~obj

    def iou(lab):
        shape = lab > 0
        return float((shape & obj).sum() / (shape | obj).sum())

    return {
        "iou_before": iou(before),
        "iou_after": iou(after),
        "phantom_voxels": int(phantom.sum()),
        "phantom_to_0_before": float((before[phantom] == 0).double().mean()) if phantom.any() else float("nan"),
        "phantom_to_0": float((after[phantom] == 0).double().mean()) if phantom.any() else float("nan"),
        "object_kept": float((after[obj] > 0).double().mean()),
        "object_accuracy_before": evaluate(before, seq.labels).object_accuracy,
        "object_accuracy": evaluate(after, seq.labels).object_accuracy,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", nargs="+", default=["arm", "xarm6"], choices=list(PARTS))
    p.add_argument("--cameras", nargs="+", type=int, default=[4, 8, 16, 32])
    p.add_argument("--grid", type=int, default=48)
    p.add_argument("--frames", type=int, default=41)
    p.add_argument("--true-poses", action="store_true", help="refine with the true labels and motions (no fit)")
    p.add_argument("--set", action="append", default=[], metavar="OPTION=VALUE", help="a RefineOptions field")
    p.add_argument("--json", help="write the rows here")
    args = p.parse_args()
    options = {k: parse_value(v) for k, _, v in (item.partition("=") for item in args.set)}
    torch.set_num_threads(2)
    rows = []
    for name in args.cases:
        seq = scene(name, args.frames, args.grid)
        bounds, resolution = grid_box(tuple(seq.labels.shape), seq.spacing, seq.origin)
        for count in args.cameras:
            cams = arm_cameras(seq, count)
            masks = render_silhouettes(seq.volumes, seq.spacing, seq.origin, cams)
            hulls = carve(masks, cams, bounds, resolution).volumes
            row = {"case": name, "cameras": count, "poses": "true" if args.true_poses else "fitted"}
            if args.true_poses:
                before = nearest_part_labels(hulls[0], seq.labels)
                tic = time.perf_counter()
                out = refine_shape(before, seq.poses, masks, cams, spacing=seq.spacing, origin=seq.origin,
                                   options=options)  # fmt: skip
            else:
                tic = time.perf_counter()
                result = fit(hulls, PARTS[name], spacing=seq.spacing, origin=seq.origin,
                             config=FitConfig().for_hulls())  # fmt: skip
                row["fit_s"] = time.perf_counter() - tic
                before = result.labels
                tic = time.perf_counter()
                out = refine_result(result, masks, cams, options=options)
            row["refine_s"] = time.perf_counter() - tic
            row |= scores(before, out.labels, seq, hulls[0])
            rows.append(row)
            print(f"{name:12s} C={count:2d} {row['poses']:6s} IoU {row['iou_before']:.3f} -> {row['iou_after']:.3f}  "
                  f"phantom->0 {row['phantom_to_0_before']:.3f} -> {row['phantom_to_0']:.3f} (of "
                  f"{row['phantom_voxels']})  object kept {row['object_kept']:.3f}  object accuracy "
                  f"{row['object_accuracy_before']:.3f} -> {row['object_accuracy']:.3f}  stage {row['refine_s']:.1f} s",
                  flush=True)  # fmt: skip
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"options": options, "grid": args.grid, "frames": args.frames, "rows": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
