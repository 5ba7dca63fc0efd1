#!/usr/bin/env python
"""Benchmark of the core fit on the paper's arm: accuracy, EPE, time, peak memory, and the raw warp cost.

    python scripts/bench.py                       # 64^3, 201 frames, default options
    python scripts/bench.py --compare             # also the alternatives (optimizers, start, model choices)
    python scripts/bench.py --grid 32 --frames 51 --json bench.json

Each fit runs in a fresh child process, so its peak memory (ru_maxrss) is its own. Targets (issue 2, 2-core
CPU): accuracy >= 0.98, mean EPE <= 0.5 voxel, fit <= 30 s, peak memory <= 2 GB.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

VARIANTS = {
    "default": [],
    "pose.optimizer=lbfgs": ["pose.optimizer=lbfgs"],
    "pose.optimizer=adam": ["pose.optimizer=adam", "pose.iterations=10", "pose.final_iterations=30"],
    "init.method=kmeans": ["init.method=kmeans"],
    "model.frame_outlier=0 (paper's plain Gaussian)": ["model.frame_outlier=0"],
    "model.evidence_frames=0 (raw sum over frames)": ["model.evidence_frames=0"],
    "em.frame_stride=1 (EM on every frame)": ["em.frame_stride=1"],
}


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import torch

    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__} ({torch.get_num_threads()} threads), Python {platform.python_version()}"


class RssPeak:
    """The resident set's peak, sampled every 20 ms while the block runs, the last ``artiseg`` log message (INFO)
    before it and the artiseg functions the main thread was in then (innermost last): which step of the fit holds
    the most memory."""

    def __init__(self) -> None:
        self.peak, self.message, self.stack, self._last = 0, "", [], "(before any log message)"
        self._main = threading.get_ident()

    def __enter__(self) -> RssPeak:
        import logging

        outer = self

        class Last(logging.Handler):
            def emit(self, record: logging.LogRecord) -> None:
                outer._last = record.getMessage()[:200]

        self._log = logging.getLogger("artiseg")
        self._handler, self._level = Last(logging.INFO), self._log.level
        self._log.addHandler(self._handler)
        self._log.setLevel(logging.INFO)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self) -> None:
        page = os.sysconf("SC_PAGE_SIZE")
        while not self._stop.wait(0.02):
            with open("/proc/self/statm") as fh:
                rss = int(fh.read().split()[1]) * page
            if rss > self.peak:
                frame = sys._current_frames().get(self._main)
                where = traceback.extract_stack(frame) if frame is not None else []
                self.peak, self.message = rss, self._last
                self.stack = [f"{Path(f.filename).stem}.{f.name}:{f.lineno}" for f in where if "artiseg" in f.filename]

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._log.removeHandler(self._handler)
        self._log.setLevel(self._level)


def child(path: str, overrides: list[str], device: str, from_truth: bool = False) -> dict:
    import numpy as np
    import torch

    import artiseg
    from artiseg.config.fit import apply_overrides
    from artiseg.core.distance import signed_distance
    from artiseg.core.grid import voxel_centres
    from artiseg.core.warp import sample_points, warp_volume
    from artiseg.metrics import evidence_margin

    data = dict(np.load(path))
    vol = torch.from_numpy(data["volumes"]).to(device)
    spacing, origin = torch.from_numpy(data["spacing"]), torch.from_numpy(data["origin"])
    parts = int(data["gt_poses"].shape[1])
    config = apply_overrides(artiseg.FitConfig(), overrides)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with RssPeak() as where:
        tic = time.perf_counter()
        result = artiseg.fit(vol, parts, spacing=spacing, origin=origin, config=config)
        if device == "cuda":
            torch.cuda.synchronize()
        wall = time.perf_counter() - tic
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # The fit's own figures first, to stderr: a failure in the scoring below (memory, on a long 128^3 sequence) says them
    print(json.dumps({"fit_s": wall, "peak_sampled_mb": where.peak / 2**20, "peak_in": where.stack[-4:],
                      "timings": result.timings}), file=sys.stderr, flush=True)  # fmt: skip
    gt, gt_poses = torch.from_numpy(data["gt_labels"]), torch.from_numpy(data["gt_poses"])
    # What the data decide: voxels whose true motion fits better than every other part's (artiseg.metrics)
    margin = evidence_margin(vol.cpu(), gt, gt_poses, spacing=spacing, origin=origin,
                             smooth=config.distance.final_smooth, band=config.distance.band)  # fmt: skip
    scores = artiseg.evaluate(result.labels.cpu(), gt, poses=result.poses.cpu(), true_poses=gt_poses,
                              spacing=spacing, origin=origin, margin=margin)  # fmt: skip
    out = {"wall_s": wall, "peak_rss_mb": peak / 1024, "peak_rss_over_start_mb": (peak - base) / 1024,
           "peak_sampled_mb": where.peak / 2**20, "peak_after_log": where.message, "peak_in": where.stack[-4:],
           "timings": result.timings, "em_iterations": len(result.history), **scores.as_dict()}  # fmt: skip
    if device == "cuda":
        out["cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    if from_truth:  # the same EM started from the true labels and poses: what the model reaches without the start
        truth = artiseg.fit(vol, parts, spacing=spacing, origin=origin, config=config, init_labels=gt,
                            init_poses=gt_poses)  # fmt: skip
        ts = artiseg.evaluate(truth.labels.cpu(), gt, poses=truth.poses.cpu(), true_poses=gt_poses, spacing=spacing,
                              origin=origin, margin=margin)  # fmt: skip
        out["from_truth"] = {"accuracy": ts.accuracy, "mean_iou": ts.mean_iou, "epe": ts.epe,
                             "object_accuracy": ts.object_accuracy, "decidable_accuracy": ts.decidable_accuracy}  # fmt: skip
    phantom = (vol[0].cpu() != 0) & (gt == 0)
    if bool(phantom.any()):  # carved hulls: how much phantom volume label 0 absorbed
        out["phantom_voxels"] = int(phantom.sum())
        out["phantom_absorbed"] = float((result.labels.cpu()[phantom] == 0).float().mean())
    # The raw work: one grid_sample pass over every (frame, part, frame-0 voxel), as one fit iteration needs, and the
    # alternative, warping the whole grid of every frame for every part; a chunk of frames at a time (about 4M
    # samples, or 4M grid voxels), the chunks' times summed, so that a long 128^3 sequence fits in memory.
    pts, _ = voxel_centres(vol[0].bool(), torch.ones(3, device=device), torch.zeros(3, device=device))
    unit, zero = torch.ones(3, device=device), torch.zeros(3, device=device)
    one = grad = whole = 0.0
    step = max(1, (1 << 22) // (parts * len(pts)))
    for s in range(0, vol.shape[0], step):
        fields = signed_distance(vol[s : s + step], 1.0, smooth=config.distance.smooth).to(device)
        moved = pts.expand(fields.shape[0], parts, -1, -1).contiguous()
        times = [[], []]
        for _ in range(3):
            tic = time.perf_counter()
            sample_points(fields, moved, unit, zero)
            _sync(device)
            times[0].append(time.perf_counter() - tic)
            m = moved.clone().requires_grad_(True)
            tic = time.perf_counter()
            sample_points(fields, m, unit, zero).sum().backward()
            _sync(device)
            times[1].append(time.perf_counter() - tic)
        one, grad = one + sorted(times[0])[1], grad + sorted(times[1])[1]
        if s == 0:  # the whole-grid warp of a few frames (one pass per part), scaled to all of them
            few = fields[: max(1, (1 << 22) // fields[0].numel())]
            eye = torch.eye(3, device=device).expand(len(few), 3, 3)
            tic = time.perf_counter()
            warp_volume(few, eye, torch.zeros(len(few), 3, device=device), unit, zero)
            _sync(device)
            whole = (time.perf_counter() - tic) * parts * vol.shape[0] / len(few)
        del fields, moved
    out.update(samples=int(vol.shape[0] * parts * len(pts)), grid_sample_s=one, grid_sample_fwd_bwd_s=grad,
               whole_grid_warp_s=whole)  # fmt: skip
    return out


def _sync(device: str) -> None:
    if device == "cuda":
        import torch

        torch.cuda.synchronize()


def run_child(path: Path, overrides: list[str], device: str, from_truth: bool = False) -> dict:
    cmd = [
        sys.executable,
        __file__,
        "--child",
        str(path),
        "--device",
        device,
        *(["--from-truth"] if from_truth else []),
    ]
    for item in overrides:
        cmd += ["--set", item]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"benchmark child failed (exit {proc.returncode}):\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid", type=int, default=64)
    parser.add_argument("--frames", type=int, default=201)
    parser.add_argument("--noise", type=float, default=0.0)
    parser.add_argument("--amplitude", type=float, default=1.0)
    parser.add_argument("--cameras", type=int, default=0, help="fit hulls carved from this many cameras' silhouettes")
    parser.add_argument("--robot", help="a robot scene instead of the arm: panda, xarm6, a1, mini_cheetah")
    parser.add_argument("--tree", help="a procedural tree instead of the arm: chain, hand, hexapod, insect, quadruped, "
                        "creature (artiseg.scenes.trees)")  # fmt: skip
    parser.add_argument("--links", type=int, help="tree: its link count (default: the kind's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--staggered", action="store_true", help="robot: each joint sweeps over its own stretch")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--compare", action="store_true", help="also run the alternatives")
    parser.add_argument("--set", action="append", default=[], help="option override for the default run")
    parser.add_argument("--json", help="write all figures here")
    parser.add_argument(
        "--from-truth",
        action="store_true",
        help="also fit started from the true labels and poses (what limits a case: start or data)",
    )
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.set, args.device, args.from_truth)))
        return 0

    import numpy as np

    from artiseg.scenes.arm import make_arm

    if args.robot and args.tree:
        parser.error("--robot and --tree: one scene at a time")
    if args.links is not None and not args.tree:
        parser.error("--links: with --tree only")
    if args.robot:
        from artiseg.scenes.robots import make_robot

        arm = make_robot(args.robot, frames=args.frames, grid=args.grid, seed=args.seed, staggered=args.staggered)
    elif args.tree:
        from artiseg.scenes.trees import make_tree

        arm = make_tree(args.tree, links=args.links, frames=args.frames, grid=args.grid, seed=args.seed,
                        amplitude=args.amplitude)  # fmt: skip
    else:
        arm = make_arm(frames=args.frames, grid=args.grid, noise=args.noise, seed=args.seed, amplitude=args.amplitude)
    if args.cameras:
        from artiseg.hull import carve_synthetic

        hull = carve_synthetic(arm, args.cameras)
        phantom = int((hull[0] & ~arm.volumes[0]).sum())
        print(f"carved from {args.cameras} cameras: {phantom} phantom voxels in frame 0 "
              f"({phantom / int(arm.volumes[0].sum()):.0%} of the object)")  # fmt: skip
        arm.volumes = hull
    print(f"machine: {machine()}")
    scene = args.robot or (f"{args.tree} tree" if args.tree else "arm")
    print(f"case: {scene} ({len(arm.part_names)} parts), {args.frames} frames of {args.grid}^3, noise {args.noise}, amplitude {args.amplitude}, "
          f"{int(arm.volumes[0].sum())} object voxels in frame 0, device {args.device}")  # fmt: skip
    variants = VARIANTS if args.compare else {"default": []}
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "arm.npz"
        np.savez(path, **arm.arrays())
        from artiseg.config import overrides_option

        if args.cameras and not overrides_option(args.set, "model.hull_penalty"):
            args.set.append("model.hull_penalty=1.0")  # carved hulls: what `artiseg fit` does for silhouettes
        for name, overrides in variants.items():
            default = name == "default"
            rows[name] = run_child(path, overrides + (args.set if default else []), args.device,
                                   args.from_truth and default)  # fmt: skip
            r = rows[name]
            print(f"{name:48s} acc {r['accuracy']:.4f}  mIoU {r['mean_iou']:.4f}  RI {r['rand_index']:.4f}  "
                  f"EPE {r['epe']:.3f} (max {r['epe_max']:.2f})  fit {r['wall_s']:.1f} s  "
                  f"peak {r['peak_rss_mb']:.0f} MB", flush=True)  # fmt: skip
            print(f"{'':48s} the fit's peak (sampled every 20 ms) {r['peak_sampled_mb']:.0f} MB, after the log line "
                  f"{r['peak_after_log']!r}, in {' > '.join(r['peak_in']) or '?'}")  # fmt: skip
            if "phantom_absorbed" in r:
                print(f"{'':48s} label 0 took {r['phantom_absorbed']:.0%} of the {r['phantom_voxels']} phantom voxels;"
                      f" {r['object_accuracy']:.4f} of the true object's voxels have the right part")  # fmt: skip
            print(f"{'':48s} the data decide {r['decidable_fraction']:.0%} of the object's voxels (their true motion "
                  f"fits them better than any other part's); accuracy on those {r['decidable_accuracy']:.4f}")  # fmt: skip
            if "from_truth" in r:
                ft = r["from_truth"]
                print(f"{'  started from the truth':48s} acc {ft['accuracy']:.4f}  mIoU {ft['mean_iou']:.4f}  "
                      f"EPE {ft['epe']:.3f}  on the decided voxels {ft['decidable_accuracy']:.4f}")  # fmt: skip
    d = rows["default"]
    print("timings (default): " + ", ".join(f"{k} {v:.2f} s" for k, v in d["timings"].items()))
    print(f"raw work: one grid_sample pass over {d['samples']:,} samples (T x R x P) takes {d['grid_sample_s']:.3f} s "
          f"({d['grid_sample_fwd_bwd_s']:.3f} s with its backward); the fit costs "
          f"{d['wall_s'] / d['grid_sample_fwd_bwd_s']:.0f} such passes with their backward (issue 17's bare passes; "
          f"{d['wall_s'] / d['grid_sample_s']:.0f} forward only). Warping the whole grid instead would take "
          f"{d['whole_grid_warp_s']:.2f} s a pass.")  # fmt: skip
    if not args.robot and not args.tree and not args.cameras:  # issue 2's targets are about the arm's exact volumes
        targets = {"accuracy >= 0.98": d["accuracy"] >= 0.98, "EPE <= 0.5 voxel": d["epe"] <= 0.5,
                   "fit <= 30 s": d["wall_s"] <= 30, "peak memory <= 2 GB": d["peak_rss_mb"] <= 2048}  # fmt: skip
        print(
            f"issue 2 targets (exact volumes of the arm; stated for 64^3, 201 frames; this run {args.grid}^3, "
            f"{args.frames} frames): " + ", ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in targets.items())
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine(), "args": vars(args), "runs": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
