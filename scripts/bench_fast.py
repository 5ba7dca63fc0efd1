#!/usr/bin/env python
"""Benchmark of tracking fast motions (``init.track_step``, :meth:`artiseg.core.starts.Starts.track`).

    python scripts/bench_fast.py                       # every scene below, 2 processes of one thread each
    python scripts/bench_fast.py --staged              # the staged start alone, without moves: what tracking changes
    python scripts/bench_fast.py --cases xarm6x11 chain4x11 --steps 0 4 8 --json fast.json

The suite's scenes with their motion pressed into fewer frames: the same joint sweep in 9 to 51 frames instead of
15 to 201, so each part moves 2 to 8 times as far a frame and up to 10 voxels between the frames the staged start
tracks (every ``init.track_stride``-th, 4). Each scene is fitted once for every value of ``--steps``
(``init.track_step``: 0 solves each tracked frame in one step from the last, as before 2026-12-18; 4, the
default, solves a frame again through the frame halfway back when its solve moved a voxel beyond the solver's
4-voxel trust region, and keeps that track if it fits the frame better), and scored against the truth: accuracy
on all voxels and on the voxels the true motions decide (``artiseg.metrics.evidence_margin``), and the mean and
largest EPE. One thread a process (``torch.set_num_threads(1)``).

Scenes: ``NAMExFRAMES``; NAME one of ``arm`` (64^3), ``chain4`` (40^3), ``chain6s1`` (48^3, seed 1),
``quadruped7`` (48^3), ``hexapod7`` (44^3), ``xarm6`` (48^3), ``panda`` (48^3), ``creature12`` (56^3, seed 2).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import time
import warnings

MAKERS = {  # name: (constructor, arguments), frames given by the case
    "arm": ("arm", {"grid": 64}),
    "chain4": ("tree", {"kind": "chain", "links": 4, "grid": 40, "seed": 0}),
    "chain6s1": ("tree", {"kind": "chain", "links": 6, "grid": 48, "seed": 1}),
    "quadruped7": ("tree", {"kind": "quadruped", "links": 7, "grid": 48, "seed": 0}),
    "hexapod7": ("tree", {"kind": "hexapod", "links": 7, "grid": 44, "seed": 0}),
    "xarm6": ("robot", {"name": "xarm6", "grid": 48}),
    "panda": ("robot", {"name": "panda", "grid": 48}),
    "creature12": ("tree", {"kind": "creature", "links": 12, "grid": 56, "seed": 2}),
}
DEFAULT = ["armx26", "armx51", "chain4x11", "chain6s1x16", "quadruped7x11", "hexapod7x9", "xarm6x11", "pandax11",
           "creature12x16"]  # fmt: skip


def scene(case: str, grid: int | None = None):
    """The synthetic sequence of a case name ``NAMExFRAMES`` (on a grid of ``grid`` voxels a side, default the
    case's)."""
    import artiseg
    from artiseg.scenes import make_robot, make_tree

    name, _, frames = case.rpartition("x")
    kind, args = MAKERS[name]
    args = {**args, "frames": int(frames), **({"grid": grid} if grid else {})}
    if kind == "tree":
        return make_tree(args.pop("kind"), **args)
    if kind == "robot":
        return make_robot(args.pop("name"), **args)
    return artiseg.make_arm(**args)


def measure(job: tuple[str, float, bool, int | None]) -> dict:
    """One fit of one case with ``init.track_step`` = ``step``, scored (a process of its own: one thread)."""
    case, step, staged, grid = job
    import torch

    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    import artiseg
    from artiseg.config.fit import apply_overrides
    from artiseg.metrics import evidence_margin

    arr = scene(case, grid).arrays()
    vol, gt, gtp = (torch.from_numpy(arr[k]) for k in ("volumes", "gt_labels", "gt_poses"))
    sp, org = torch.from_numpy(arr["spacing"]), torch.from_numpy(arr["origin"])
    extra = ["init.method=staged", "parts.moves=0"] if staged else []
    config = apply_overrides(artiseg.FitConfig(), [f"init.track_step={step}", *extra])
    margin = evidence_margin(vol, gt, gtp, spacing=sp, origin=org, smooth=config.distance.final_smooth,
                             band=config.distance.band)  # fmt: skip
    tic = time.perf_counter()
    result = artiseg.fit(vol, int(gtp.shape[1]), spacing=sp, origin=org, config=config)
    seconds = time.perf_counter() - tic
    s = artiseg.evaluate(result.labels, gt, poses=result.poses, true_poses=gtp, spacing=sp, origin=org, margin=margin)
    return {"case": case, "step": step, "accuracy": s.accuracy, "decided_accuracy": s.decidable_accuracy,
            "epe": s.epe, "epe_max": s.epe_max, "seconds": seconds}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", default=DEFAULT)
    ap.add_argument("--steps", nargs="+", type=float, default=[0.0, 4.0], help="values of init.track_step")
    ap.add_argument("--staged", action="store_true", help="the staged start alone (init.method=staged), no moves")
    ap.add_argument("--grid", type=int, help="every case on this grid instead of its own (a quick check)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", help="also write the rows here")
    args = ap.parse_args()
    for case in args.cases:
        name, _, frames = case.rpartition("x")
        if name not in MAKERS or not frames.isdigit():
            ap.error(f"case {case!r}: NAMExFRAMES with NAME one of {', '.join(MAKERS)}")
    jobs = [(c, s, args.staged, args.grid) for c in args.cases for s in args.steps]
    rows = []
    with multiprocessing.get_context("spawn").Pool(args.jobs, maxtasksperchild=1) as pool:
        for r in pool.imap(measure, jobs):
            rows.append(r)
            print(f"{r['case']:14s} track_step {r['step']:4.1f}  accuracy {r['accuracy']:.3f}  decided "
                  f"{r['decided_accuracy']:.3f}  EPE {r['epe']:.2f} (max {r['epe_max']:.1f})  {r['seconds']:.1f} s",
                  flush=True)  # fmt: skip
    for step in args.steps:
        mine = [r for r in rows if r["step"] == step]
        mean = {k: sum(r[k] for r in mine) / len(mine) for k in ("accuracy", "decided_accuracy", "epe", "seconds")}
        print(f"mean over {len(mine)} cases, track_step {step:.1f}: accuracy {mean['accuracy']:.4f}, decided "
              f"{mean['decided_accuracy']:.4f}, EPE {mean['epe']:.3f}, {mean['seconds']:.1f} s")  # fmt: skip
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
