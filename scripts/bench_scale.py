#!/usr/bin/env python
"""How a fit's time and peak memory grow: a grid of cases, a table, and a log-log plot with the fitted slopes.

    python scripts/bench_scale.py                         # the default set (minutes on 2 cores)
    python scripts/bench_scale.py --set-of full           # grids 32-160, frames 20-400, parts 3-40 (hours)
    python scripts/bench_scale.py --device cuda --out docs/scaling_cuda.png

Each case is fitted once, with default options, in a fresh child process (``scripts/bench.py``'s child, so its
peak resident memory is its own; on CUDA also the allocator's peak). The work of a case is ``T x R x P``: frames x
parts x frame-0 object voxels, what one pass of the likelihood samples. The slopes are least-squares fits of
``log time`` and ``log memory`` against ``log work``: 1 is linear in the work (the target: at most 1.1); a slope
in grid volume or in parts squared would show as a larger one. Writes ``--out`` (PNG) and ``--table``
(Markdown), and prints the table.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench import machine, run_child  # noqa: E402  (the child that fits and measures one case)

SETS = {  # (scene, grid, frames, links): scene "arm" (3 parts) or a tree kind (artiseg.scenes.trees)
    "default": [
        ("arm", 32, 41, None), ("arm", 48, 41, None), ("arm", 64, 41, None), ("arm", 64, 101, None),
        ("arm", 64, 201, None), ("arm", 96, 101, None), ("chain", 64, 41, 8), ("creature", 64, 41, 20),
    ],
    "full": [
        *[("arm", g, 101, None) for g in (32, 48, 64, 96, 128, 160)],
        *[("arm", 64, t, None) for t in (20, 50, 100, 200, 400)],
        *[("creature", 96, 60, n) for n in (3, 10, 20, 30, 40)],
        ("insect", 128, 60, 31),
    ],
}  # fmt: skip


def scene(kind: str, grid: int, frames: int, links: int | None):
    if kind == "arm":
        from artiseg.scenes.arm import make_arm

        return make_arm(frames=frames, grid=grid)
    from artiseg.scenes.trees import make_tree

    return make_tree(kind, links=links, frames=frames, grid=grid)


def slope(x: list[float], y: list[float]) -> float:
    """Least-squares slope of ``log y`` against ``log x``."""
    lx, ly = [math.log(v) for v in x], [math.log(v) for v in y]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    sxx = sum((a - mx) ** 2 for a in lx)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly, strict=True)) / sxx if sxx > 0 else float("nan")


def plot(rows: list[dict], path: Path, title: str) -> None:
    """A log-log plot of time (s) and peak memory (MB) against the work, drawn with PIL (no matplotlib needed)."""
    from PIL import Image, ImageDraw

    width, height, pad = 900, 420, 60
    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)
    panels = [("time", "fit_s", "s"), ("peak memory", "peak_mb", "MB")]
    pw = (width - 3 * pad) // 2
    work = [r["work"] for r in rows]
    for k, (name, key, unit) in enumerate(panels):
        x0, y0 = pad + k * (pw + pad), 40
        ph = height - y0 - pad
        ys = [r[key] for r in rows]
        lx = [math.log10(v) for v in work]
        ly = [math.log10(v) for v in ys]
        xa, xb = math.floor(min(lx)), math.ceil(max(lx))
        ya, yb = math.floor(min(ly)), math.ceil(max(ly))
        xb, yb = max(xb, xa + 1), max(yb, ya + 1)

        def at(u: float, v: float, xa=xa, xb=xb, ya=ya, yb=yb, x0=x0, y0=y0, ph=ph) -> tuple[float, float]:
            return x0 + (u - xa) / (xb - xa) * pw, y0 + ph - (v - ya) / (yb - ya) * ph

        draw.rectangle([x0, y0, x0 + pw, y0 + ph], outline=(0, 0, 0))
        for e in range(xa, xb + 1):
            x, _ = at(e, ya)
            draw.line([x, y0 + ph, x, y0 + ph + 4], fill=(0, 0, 0))
            draw.text((x - 10, y0 + ph + 6), f"1e{e}", fill=(0, 0, 0))
        for e in range(ya, yb + 1):
            _, y = at(xa, e)
            draw.line([x0 - 4, y, x0, y], fill=(0, 0, 0))
            draw.text((x0 - 40, y - 6), f"1e{e}", fill=(0, 0, 0))
        b = slope(work, ys)
        mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
        draw.line([at(xa, my + b * (xa - mx)), at(xb, my + b * (xb - mx))], fill=(60, 140, 230), width=2)
        for u, v, r in zip(lx, ly, rows, strict=True):
            x, y = at(u, v)
            colour = (230, 80, 60) if r["scene"] == "arm" else (90, 190, 90)
            draw.ellipse([x - 4, y - 4, x + 4, y + 4], fill=colour)
        draw.text((x0, y0 - 28), f"{name} ({unit}) against T x R x P: slope {b:.2f}", fill=(0, 0, 0))
        draw.text((x0 + pw // 2 - 60, y0 + ph + 22), "work T x R x P (samples)", fill=(0, 0, 0))
    draw.text((pad, height - 16), f"{title}; red: the 3-part arm, green: trees", fill=(90, 90, 90))
    image.save(path)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--set-of", choices=list(SETS), default="default", help="which cases (default: default)")
    parser.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    parser.add_argument("--out", default="docs/scaling.png", help="the plot (PNG)")
    parser.add_argument("--table", default="docs/scaling.md", help="the table (Markdown)")
    parser.add_argument("--json", help="all figures as JSON")
    args = parser.parse_args()

    import numpy as np

    where = machine()
    print(f"machine: {where}, device {args.device}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind, grid, frames, links in SETS[args.set_of]:
            seq = scene(kind, grid, frames, links)
            path = Path(tmp) / "case.npz"
            np.savez(path, **seq.arrays())
            r = run_child(path, [], args.device)
            parts = len(seq.part_names)
            object_voxels = int(seq.volumes[0].sum())
            row = {
                "scene": kind, "grid": grid, "frames": frames, "parts": parts, "object_voxels": object_voxels,
                "work": frames * parts * object_voxels, "fit_s": r["wall_s"], "peak_mb": r["peak_rss_mb"],
                "cuda_peak_mb": r.get("cuda_peak_mb"), "passes": r["wall_s"] / r["grid_sample_fwd_bwd_s"],
                "distance_s": r["timings"].get("distance", float("nan")), "accuracy": r["accuracy"],
            }  # fmt: skip
            rows.append(row)
            print(f"{kind:9s} {grid:4d}^3 {frames:4d} frames {parts:3d} parts {object_voxels:7d} voxels: fit "
                  f"{row['fit_s']:7.1f} s ({row['passes']:.0f} passes; distance {row['distance_s']:.1f} s), peak "
                  f"{row['peak_mb']:6.0f} MB, accuracy {row['accuracy']:.3f}", flush=True)  # fmt: skip
    work = [r["work"] for r in rows]
    t_slope, m_slope = slope(work, [r["fit_s"] for r in rows]), slope(work, [r["peak_mb"] for r in rows])
    lines = [
        f"Measured on {where}, device {args.device} (`python scripts/bench_scale.py --set-of {args.set_of}`).",
        "",
        "| scene | grid | frames T | parts R | object voxels P | T x R x P | fit (s) | bare passes | distance (s) | "
        "peak RSS (MB) | accuracy |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        *[f"| {r['scene']} | {r['grid']}^3 | {r['frames']} | {r['parts']} | {r['object_voxels']:,} | {r['work']:.3g} | "
          f"{r['fit_s']:.1f} | {r['passes']:.0f} | {r['distance_s']:.1f} | {r['peak_mb']:.0f} | {r['accuracy']:.3f} |"
          for r in rows],
        "",
        f"Fitted slopes against T x R x P (log-log): time {t_slope:.2f}, peak memory {m_slope:.2f}.",
    ]  # fmt: skip
    text = "\n".join(lines) + "\n"
    print(text)
    Path(args.table).parent.mkdir(parents=True, exist_ok=True)
    Path(args.table).write_text(text)
    plot(rows, Path(args.out), f"{where}, {args.device}")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": where, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
