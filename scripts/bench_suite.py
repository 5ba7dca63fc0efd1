#!/usr/bin/env python
"""The benchmark suite: artiseg over a table of cases, each as exact volumes and as hulls carved from a camera ring.

    python scripts/bench_suite.py                     # every case, 64^3
    python scripts/bench_suite.py --cases arm xarm6   # some of them
    python scripts/bench_suite.py --json suite.json --markdown suite.md
    python scripts/bench_suite.py --seeds 3            # also each robot scene with motion seeds 1, 2: the spread
    python scripts/bench_suite.py --cases creature20 insect31 creature50   # trees of many links (not by default)

Per case: parts, frames, grid, accuracy, mean IoU, Rand index, EPE (voxels), fit time and peak memory (each fit in
its own process, through scripts/bench.py), and what limits the case: the accuracy of the same EM started from the
true labels and poses (``from truth``: the start is not the limit when the two agree); the fraction of the object's
voxels that the data decide (their true motion fits them better than any other part's true motion, by
``artiseg.metrics.DECIDABLE_MARGIN``; the rest, such as a link turning about its own axis of symmetry, look the same
under a neighbour's motion) and the accuracy on those, of the fit and (in brackets) from the truth; and, for carved
hulls, the fraction of phantom voxels that label 0 took. ``object voxels right`` is the fraction of the true object's voxels
given the right part: accuracy with the phantom volume left out (see :mod:`artiseg.metrics`). Carved cases fit with the hull-consistency term, as ``artiseg fit``
does for silhouettes. Targets (issue 3, 2-core CPU, 64^3): carved arm >= 0.97 accuracy;
every robot >= 0.95 accuracy and EPE <= 1 voxel, exact and carved; each case fitted in under 2 minutes.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
CASES = {  # name: (bench.py arguments, frames)
    "arm": ([], 201),
    "xarm6": (["--robot", "xarm6"], 41),
    "panda": (["--robot", "panda"], 41),
    "a1": (["--robot", "a1"], 41),
    "mini_cheetah": (["--robot", "mini_cheetah"], 41),
    # procedural trees of many links (artiseg.scenes.trees); --seed varies their shapes and motion too
    "creature20": (["--tree", "creature", "--links", "20"], 41),
    "insect31": (["--tree", "insect", "--links", "31"], 41),
    "creature50": (["--tree", "creature", "--links", "50"], 41),
}
TREES = ("creature20", "insect31", "creature50")  # 20 to 50 parts: long fits, so asked for by name only


def run(args: list[str], from_truth: bool = True) -> dict:
    """One case in a process of its own; ``{"error": ...}`` (the exit status and the last line it printed) when it
    fails. Each run writes its JSON to a file of its own, so that two suites may run at once."""
    with tempfile.TemporaryDirectory(prefix="artiseg-suite-") as tmp:
        out = Path(tmp) / "case.json"
        proc = subprocess.run(
            [sys.executable, str(HERE / "bench.py"), *args, *(["--from-truth"] if from_truth else []),
             "--json", str(out)],
            capture_output=True,
            text=True,
        )  # fmt: skip
        if proc.returncode != 0 or not out.exists():
            said = (proc.stderr.strip() or proc.stdout.strip()).splitlines()
            return {"error": f"exit {proc.returncode}: {said[-1] if said else 'no output'}"}
        data = json.loads(out.read_text())
    return {"machine": data["machine"], **data["runs"]["default"]}


def _columns(header: str) -> int:
    """The number of columns of a markdown table's header row."""
    return header.count("|") - 1


def _rule(header: str) -> str:
    """The markdown rule under a header row: one ``---`` per column."""
    return "|" + " --- |" * _columns(header)


def _line(row: dict) -> str:
    truth = row.get("from_truth", {})
    phantom = row.get("phantom_absorbed")
    ft = "" if not truth else f"{truth['accuracy']:.4f} ({truth['decidable_accuracy']:.4f})"
    return (f"| {row['case']} | {row['parts']} | {row['frames']} | {row['grid']} | {row['accuracy']:.4f} | "
            f"{row['object_accuracy']:.4f} | "
            f"{row['mean_iou']:.4f} | {row['rand_index']:.4f} | {row['epe']:.3f} | {row['wall_s']:.1f} | "
            f"{row['peak_rss_mb']:.0f} | {row['decidable_fraction']:.0%} | {row['decidable_accuracy']:.4f} | {ft} | "
            f"{'' if phantom is None else f'{phantom:.0%}'} |")  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", nargs="*", default=[c for c in CASES if c not in TREES], choices=list(CASES),
                        help="default: the arm and the robots; the trees of many links by name")  # fmt: skip
    parser.add_argument("--grid", type=int, default=64)
    parser.add_argument("--frames", type=int, help="every case with this many frames (default: the case's own)")
    parser.add_argument("--cameras", type=int, default=8, help="the carved rows' camera count (0: exact volumes only)")
    parser.add_argument("--seeds", type=int, default=1, help="robot scenes with motion seeds 0..N-1 (default 1): "
                        "how much the figures move with the scene (the arm's motion has no seed)")  # fmt: skip
    parser.add_argument("--json")
    parser.add_argument("--markdown")
    args = parser.parse_args()
    rows = []
    header = ("| case | parts | frames | grid | accuracy | object voxels right | mean IoU | Rand index | EPE (voxel) "
              "| fit (s) | peak (MB) | decided by the data | accuracy there | from truth: accuracy (there) "
              "| phantom to label 0 |")  # fmt: skip
    print(header + "\n" + _rule(header), flush=True)
    machine = ""
    for name in args.cases:
        extra, frames = CASES[name]
        frames = args.frames or frames
        for carved in (False, True) if args.cameras else (False,):
            label = f"{name}, {'carved from ' + str(args.cameras) + ' cameras' if carved else 'exact volumes'}"
            r = run(
                [
                    *extra,
                    "--frames",
                    str(frames),
                    "--grid",
                    str(args.grid),
                    *(["--cameras", str(args.cameras)] if carved else []),
                ]
            )
            machine = r.get("machine", machine)
            parts = len(r.get("epe_per_part", [])) or "?"
            row = {"case": label, "parts": parts, "frames": frames, "grid": args.grid, **r}
            rows.append(row)
            if "error" in r:
                cells = [label, "", str(frames), str(args.grid), f"error: {r['error']}"]
                line = "| " + " | ".join(cells + [""] * (_columns(header) - len(cells))) + " |"
            else:
                line = _line(row)
            print(line, flush=True)
    spread = _spread(rows, args) if args.seeds > 1 else []
    print(f"machine: {machine}")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine, "rows": rows, "seeds": spread}, indent=2))
    if args.markdown:
        lines = [header, _rule(header)]
        lines += [_line(row) for row in rows if "error" not in row]
        if spread:
            lines += ["", SPREAD_HEADER, _rule(SPREAD_HEADER), *(_spread_line(r) for r in spread)]
        Path(args.markdown).write_text("\n".join(lines) + f"\n\nMachine: {machine}\n")
    return 0


SPREAD_HEADER = (
    "| case | motion seeds | accuracy: mean (min-max) | object voxels right: mean | EPE (voxel): mean (min-max) "
    "| decided by the data: mean | accuracy there: mean |"
)


def _spread(rows: list[dict], args: argparse.Namespace) -> list[dict]:
    """Every robot case again with motion seeds 1..N-1 (seed 0 is the table's row), and the spread of all N."""
    print("\n" + SPREAD_HEADER + "\n" + _rule(SPREAD_HEADER), flush=True)
    out = []
    for row in rows:
        name = row["case"].split(",")[0]
        if name == "arm" or "error" in row:
            continue
        extra, frames = CASES[name]
        carved = "carved" in row["case"]
        runs, errors = [row], []
        for seed in range(1, args.seeds):
            r = run([*extra, "--frames", str(row["frames"]), "--grid", str(args.grid), "--seed", str(seed),
                     *(["--cameras", str(args.cameras)] if carved else [])], from_truth=False)  # fmt: skip
            if "error" in r:
                errors.append(f"seed {seed}: {r['error']}")
            else:
                runs.append(r)
        summary = {"case": row["case"], "seeds": len(runs), "errors": errors}
        for key in ("accuracy", "object_accuracy", "epe", "decidable_fraction", "decidable_accuracy"):
            values = [float(r[key]) for r in runs]
            finite = [v for v in values if not math.isnan(v)] or [float("nan")]  # NaN: a score the case lacks
            summary[key] = {"mean": sum(finite) / len(finite), "min": min(finite), "max": max(finite), "all": values}
        out.append(summary)
        print(_spread_line(summary), flush=True)
        for e in errors:  # a seed left out is said, not only counted
            print(f"  {row['case']}: {e}", flush=True)
    return out


def _spread_line(r: dict) -> str:
    a, o, e = r["accuracy"], r["object_accuracy"], r["epe"]
    return (f"| {r['case']} | {r['seeds']} | {a['mean']:.3f} ({a['min']:.3f}-{a['max']:.3f}) | {o['mean']:.3f} | "
            f"{e['mean']:.2f} ({e['min']:.2f}-{e['max']:.2f}) | {r['decidable_fraction']['mean']:.0%} | "
            f"{r['decidable_accuracy']['mean']:.3f} |")  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
