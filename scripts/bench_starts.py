#!/usr/bin/env python
"""Benchmark of the choice of start (``init.method=best``, :func:`artiseg.core.em.run_em`).

    python scripts/bench_starts.py                   # every scene below, 2 processes of one thread each
    python scripts/bench_starts.py --cases hex7 xarm6 --jobs 1 --json starts.json --markdown starts.md
    python scripts/bench_starts.py --set parts.moves=0   # without the split-and-merge moves (artiseg.core.moves)

``best`` runs the staged and the cluster start, each to convergence, and keeps the one whose fit decides the larger
share of the object's voxels (``EMEngine.decided_share``). Per scene this fits once with ``best`` (its log line gives
both starts' decided shares and guesses) and once with the start that lost (``init.method=staged`` or
``clusters``), and scores both fits against the truth: accuracy on all voxels and on the voxels the true motions
decide (``artiseg.metrics.evidence_margin``), EPE, and each fit's expected log-likelihood (the earlier judge). It then
prints what each rule would have scored over the scenes: the decided share (the default), the likelihood, judging
only after the staged start guessed, either start alone, and the better start of each scene. One thread a process
(``torch.set_num_threads(1)``): the figures are the same from run to run on one machine.

Scenes: ``NAME`` or ``NAME@SEED`` (motion seed) and ``NAME_c`` (hulls carved from 8 cameras, fitted with the hull
term as ``artiseg fit --hulls`` does).
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import multiprocessing
import re
import sys
import warnings

SCENES = {  # name: (constructor, arguments) at motion seed 0
    "hex7": ("tree", {"kind": "hexapod", "links": 7, "frames": 15, "grid": 44}),
    "insect31": ("tree", {"kind": "insect", "links": 31, "frames": 30, "grid": 64}),
    "cre20": ("tree", {"kind": "creature", "links": 20, "frames": 41, "grid": 64}),
    "hand16": ("tree", {"kind": "hand", "links": 16, "frames": 41, "grid": 64}),
    "hand16s": ("tree", {"kind": "hand", "links": 16, "frames": 21, "grid": 40}),
    "chain3": ("tree", {"kind": "chain", "links": 3, "frames": 25, "grid": 36}),
    "chain4": ("tree", {"kind": "chain", "links": 4, "frames": 21, "grid": 40}),
    "chain8": ("tree", {"kind": "chain", "links": 8, "frames": 41, "grid": 64}),
    "quad7": ("tree", {"kind": "quadruped", "links": 7, "frames": 21, "grid": 48}),
    "arm24": ("arm", {"frames": 9, "grid": 24}),
    "arm32": ("arm", {"frames": 31, "grid": 32}),
    "arm48": ("arm", {"frames": 61, "grid": 48}),
    "arm64": ("arm", {"frames": 201, "grid": 64}),
    **{r: ("robot", {"name": r, "frames": 41, "grid": 64}) for r in ("xarm6", "panda", "a1", "mini_cheetah")},
}
DEFAULT = [
    "hex7", "hex7@1", "hex7@2", "insect31", "insect31_c", "cre20", "cre20_c", "hand16", "hand16s", "chain3",
    "chain3@1", "chain3@2", "chain4", "chain4@1", "chain4@2", "chain8", "quad7", "quad7@1", "arm24", "arm32", "arm48",
    "arm64", "xarm6", "xarm6@1", "xarm6@2", "xarm6_c", "panda", "panda@1", "panda@2", "panda_c", "a1", "a1@1",
    "a1@2", "a1_c", "mini_cheetah", "mini_cheetah@1", "mini_cheetah@2", "mini_cheetah_c",
]  # fmt: skip
_LINE = re.compile(r"start staged \((\d+) parts guessed\): ([0-9.]+) of the voxels decided; start clusters: ([0-9.]+)")


def scene(name: str):
    """The synthetic sequence of a scene name, and the option overrides it is fitted with."""
    import artiseg
    from artiseg.scenes import make_robot, make_tree

    base, carved = (name[:-2], True) if name.endswith("_c") else (name, False)
    key, _, seed = base.partition("@")
    kind, args = SCENES[key]
    args = {**args, "seed": int(seed or 0)}
    if kind == "tree":
        seq = make_tree(args.pop("kind"), **args)
    elif kind == "robot":
        seq = make_robot(args.pop("name"), **args)
    else:
        seq = artiseg.make_arm(**args)  # the arm has one motion: its seed is the noise's
    overrides = []
    if carved:
        from artiseg.hull import carve_synthetic

        seq.volumes = carve_synthetic(seq, 8)
        overrides.append("model.hull_penalty=1.0")
    return seq, overrides


def measure(name: str, extra: tuple[str, ...] = ()) -> dict:
    """Both starts' fits of one scene, scored (a process of its own: one thread); ``extra``: option overrides."""
    import torch

    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    import artiseg
    from artiseg.config.fit import apply_overrides
    from artiseg.metrics import evidence_margin

    seq, overrides = scene(name)
    said: list[str] = []

    class Catch(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            said.append(record.getMessage())

    log = logging.getLogger("artiseg")
    log.addHandler(Catch(logging.INFO))
    log.setLevel(logging.INFO)
    arr = seq.arrays()
    vol, gt, gtp = (torch.from_numpy(arr[k]) for k in ("volumes", "gt_labels", "gt_poses"))
    sp, org = torch.from_numpy(arr["spacing"]), torch.from_numpy(arr["origin"])
    parts = int(gtp.shape[1])
    config = apply_overrides(artiseg.FitConfig(), [*overrides, *extra])
    margin = evidence_margin(vol, gt, gtp, spacing=sp, origin=org, smooth=config.distance.final_smooth,
                             band=config.distance.band)  # fmt: skip
    best = artiseg.fit(vol, parts, spacing=sp, origin=org, config=config)
    found = [m for m in map(_LINE.search, said) if m]
    guessed, shares = int(found[-1].group(1)), (float(found[-1].group(2)), float(found[-1].group(3)))
    winner = "clusters" if shares[1] > shares[0] else "staged"
    loser = "staged" if winner == "clusters" else "clusters"
    other = artiseg.fit(vol, parts, spacing=sp, origin=org, config=apply_overrides(config, [f"init.method={loser}"]))
    row = {"scene": name, "parts": parts, "voxels": int((gt > 0).sum()), "guessed": guessed, "winner": winner}
    for method, result, share in (
        (winner, best, shares[winner == "clusters"]),
        (loser, other, shares[loser == "clusters"]),
    ):
        s = artiseg.evaluate(result.labels, gt, poses=result.poses, true_poses=gtp, spacing=sp, origin=org,
                             margin=margin)  # fmt: skip
        row[method] = {"accuracy": s.accuracy, "decided_accuracy": s.decidable_accuracy, "epe": s.epe,
                       "decided_share": share, "loglik": result.history[-1].expected_loglik}  # fmt: skip
    return row


RULES = {  # name: the start a rule keeps, from a scene's row
    "decided share (default)": lambda r: r["winner"],
    "decided share, after a guess": lambda r: r["winner"] if r["guessed"] >= 1 else "staged",
    "decided share, after two guesses": lambda r: r["winner"] if r["guessed"] >= 2 else "staged",
    "likelihood, after two guesses (the earlier rule)": lambda r: "clusters"
    if r["guessed"] >= 2 and r["clusters"]["loglik"] > r["staged"]["loglik"] else "staged",
    "likelihood": lambda r: "clusters" if r["clusters"]["loglik"] > r["staged"]["loglik"] else "staged",
    "staged alone": lambda r: "staged",
    "clusters alone": lambda r: "clusters",
    "the better of each scene": lambda r: "clusters"
    if r["clusters"]["decided_accuracy"] > r["staged"]["decided_accuracy"] else "staged",
}  # fmt: skip


def markdown(rows: list[dict]) -> str:
    out = ["| scene | parts | guesses | staged: all (decided) | clusters: all (decided) | decided share, staged / "
           "clusters | kept | EPE kept (voxel) |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for r in rows:
        better = RULES["the better of each scene"](r)
        cell = {m: f"{r[m]['accuracy']:.3f} ({r[m]['decided_accuracy']:.3f})" for m in ("staged", "clusters")}
        cell[better] = f"**{cell[better]}**"
        out.append(f"| {r['scene']} | {r['parts']} | {r['guessed']} | {cell['staged']} | {cell['clusters']} | "
                   f"{r['staged']['decided_share']:.3f} / {r['clusters']['decided_share']:.3f} | {r['winner']} | "
                   f"{r[r['winner']]['epe']:.2f} |")  # fmt: skip
    out += ["", "| rule | accuracy on decided voxels, mean | all voxels, mean | picks the better start |",
            "| --- | --- | --- | --- |"]  # fmt: skip
    for name, rule in RULES.items():
        kept = [r[rule(r)] for r in rows]
        right = sum(rule(r) == RULES["the better of each scene"](r) for r in rows)
        dec = sum(k["decided_accuracy"] for k in kept) / len(rows)
        acc = sum(k["accuracy"] for k in kept) / len(rows)
        out.append(f"| {name} | {dec:.4f} | {acc:.4f} | {right} of {len(rows)} |")
    return "\n".join(out)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", nargs="*", default=DEFAULT)
    parser.add_argument("--jobs", type=int, default=2, help="processes at once (each one thread)")
    parser.add_argument("--json", help="write the rows here")
    parser.add_argument("--markdown", help="write the tables here")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.OPTION=VALUE",
        help="an option override for every fit (e.g. parts.moves=0: without the split-and-merge moves)",
    )
    args = parser.parse_args()
    for name in args.cases:
        key = name.removesuffix("_c").partition("@")[0]
        if key not in SCENES:
            parser.error(f"unknown scene {name!r}: one of {', '.join(SCENES)} (with @SEED and/or _c)")
    with multiprocessing.get_context("spawn").Pool(args.jobs, maxtasksperchild=1) as pool:
        rows = []
        for row in pool.imap(functools.partial(measure, extra=tuple(args.set)), args.cases):
            rows.append(row)
            w, o = row[row["winner"]], row["staged" if row["winner"] == "clusters" else "clusters"]
            print(f"{row['scene']:16s} guessed {row['guessed']}  kept {row['winner']:8s} "
                  f"{w['accuracy']:.3f} ({w['decided_accuracy']:.3f})  other {o['accuracy']:.3f} "
                  f"({o['decided_accuracy']:.3f})", flush=True)  # fmt: skip
    table = markdown(rows)
    print(table)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    if args.markdown:
        with open(args.markdown, "w") as fh:
            fh.write(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
