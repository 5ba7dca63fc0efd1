#!/usr/bin/env python
"""Kinematic structure recovered from a fit, against the scene's true joints.

    python scripts/bench_kinematics.py                       # the arm, 64^3, 201 frames
    python scripts/bench_kinematics.py --cameras 8           # from hulls carved from 8 cameras
    python scripts/bench_kinematics.py --robot xarm6         # a robot scene of the benchmark suite (41 frames)
    python scripts/bench_kinematics.py --all --json kin.json # the arm and the four robots
    python scripts/bench_kinematics.py --all --from-truth    # the true labels and motions, no fit: the joint fits alone
    python scripts/bench_kinematics.py --all --refine        # also the tree refitted to the volumes (artiseg.articulate)

Fitted parts are matched to the true ones (Hungarian, as in artiseg.metrics). Per true joint: the type chosen for
the fitted joint between the matched parts (if the tree has one), the position error (voxels from the true joint
origin to the recovered hinge axis, or to the ball centre; none for sliders), the axis error (degrees) and the
residuals; per case: joint types right, the tree edit distance (true edges missing from the recovered tree, each
needing one edit). Targets (issue 4): types right, position <= 1 voxel, axis <= 2 degrees, edit distance 0.
With --refine, the same for the tree refitted to the volumes (artiseg.articulate), with its data term and the
end-point error (EPE, voxels, as in artiseg.metrics) of the free poses and of the refitted tree's motion.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

CASES = {"arm": 201, "xarm6": 41, "panda": 41, "a1": 41, "mini_cheetah": 41}


def joint_rows(tree, seq, true_of: dict[int, int]) -> list[dict]:  # type: ignore[no-untyped-def]
    """Per true joint of ``seq``: the recovered joint's type, position and axis errors and residuals."""
    from artiseg.kinematics import JointType

    fitted = {tuple(sorted((true_of[j.parent], true_of[j.child]))): j for j in tree.joints}
    voxel = float(seq.spacing.min())
    rows = []
    for tj in seq.joints:
        j = fitted.get(tuple(sorted((tj.parent, tj.child))))
        row = {"parent": tj.parent, "child": tj.child, "true_type": tj.type}
        if j is None:
            rows.append({**row, "type": None})
            continue
        off = (tj.point - j.point) / voxel
        if j.type is JointType.HINGE:
            pos = float((off - (off @ j.axis) * j.axis).norm())
        elif j.type is JointType.BALL:
            pos = float(off.norm())
        else:
            pos = float("nan")
        has_axis = j.type in (JointType.HINGE, JointType.SLIDER)  # rigid and ball joints have no axis
        ang = math.degrees(math.acos(min(1.0, abs(float(j.axis @ tj.axis))))) if has_axis else float("nan")
        rows.append({**row, "type": j.type.value, "position_voxel": pos, "axis_deg": ang, "residuals": j.residuals})
    return rows


def run_case(name: str, grid: int, frames: int, cameras: int, from_truth: bool = False, refine: bool = False) -> dict:
    import torch

    import artiseg
    from artiseg.kinematics import kinematic_tree
    from artiseg.metrics import match_parts

    if name == "arm":
        seq = artiseg.make_arm(frames=frames, grid=grid)
    else:
        from artiseg.scenes.robots import make_robot

        seq = make_robot(name, frames=frames, grid=grid)
    volumes, config = seq.volumes, artiseg.FitConfig()
    if cameras:
        from artiseg.hull import carve_synthetic

        volumes, config = carve_synthetic(seq, cameras), config.for_hulls()
    parts = int(seq.poses.shape[1])
    if from_truth:  # what the joint fits make of a perfect segmentation and perfect motions
        labels, poses = seq.labels, seq.poses
        posterior = torch.nn.functional.one_hot(labels, parts + 1).permute(3, 0, 1, 2).float()
    else:
        result = artiseg.fit(volumes, parts, spacing=seq.spacing, origin=seq.origin, config=config)
        labels, poses, posterior = result.labels, result.poses, result.posterior
    tic = time.perf_counter()
    try:
        tree = kinematic_tree(poses, labels, seq.spacing, seq.origin)
    except artiseg.InputError as err:  # e.g. a part the fit left without voxels: no tree, every joint missed
        rows = [{"parent": tj.parent, "child": tj.child, "true_type": tj.type, "type": None} for tj in seq.joints]
        return {"case": name, "cameras": cameras, "parts": parts, "frames": frames, "grid": grid,
                "from_truth": from_truth, "tree_edit_distance": len(rows), "types_right": 0, "joints": rows, "tree_s": 0.0,
                "error": str(err)}  # fmt: skip
    elapsed = time.perf_counter() - tic
    matching = match_parts(labels, seq.labels, parts)
    true_of = {p: j + 1 for j, p in enumerate(matching)}
    rows = joint_rows(tree, seq, true_of)
    missing = sum(r["type"] is None for r in rows)
    right = sum(r["type"] == r["true_type"] for r in rows)
    out = {"case": name, "cameras": cameras, "parts": parts, "frames": frames, "grid": grid, "from_truth": from_truth,
           "tree_edit_distance": missing, "types_right": right, "joints": rows, "tree_s": elapsed}  # fmt: skip
    if refine:  # the same tree, its joints and root motion refitted to the volumes
        from artiseg.kinematics.articulate import fit_articulated

        tic = time.perf_counter()
        try:
            art = fit_articulated(tree, volumes, posterior, seq.spacing, seq.origin, free_poses=poses,
                                  smooth=config.distance.final_smooth, band=config.distance.band)  # fmt: skip
        except artiseg.InputError as err:  # the case's other figures stand; say why there is no refit
            out["refine_error"] = str(err)
            return out
        elapsed = time.perf_counter() - tic
        # the motion itself: end-point error of the free poses and of the tree's forward kinematics
        epe = [artiseg.evaluate(labels, seq.labels, poses=p, true_poses=seq.poses, spacing=seq.spacing,
                                origin=seq.origin) for p in (poses, art.poses)]  # fmt: skip
        out["refined"] = {"joints": joint_rows(art.tree, seq, true_of), "loss_free": art.loss_free,
                          "loss_start": art.loss_start, "loss": art.loss, "refine_s": elapsed,
                          "epe_free": epe[0].epe, "epe_max_free": epe[0].epe_max, "epe": epe[1].epe,
                          "epe_max": epe[1].epe_max}  # fmt: skip
    return out


def report(r: dict) -> None:
    print(f"{r['case']} ({r['parts']} parts, {r['frames']} frames of {r['grid']}^3, "
          f"{'carved from ' + str(r['cameras']) + ' cameras' if r['cameras'] else 'exact volumes'}"
          f"{', true labels and motions' if r.get('from_truth') else ''}): "
          f"types right {r['types_right']}/{len(r['joints'])}, tree edit distance {r['tree_edit_distance']}, "
          f"tree in {r['tree_s']:.2f} s" + (f"; no tree: {r['error']}" if "error" in r else "")
          + (f"; no refit: {r['refine_error']}" if "refine_error" in r else ""))  # fmt: skip
    refined = {(j["parent"], j["child"]): j for j in r["refined"]["joints"]} if "refined" in r else {}
    for row in r["joints"]:
        head = f"  joint {row['parent']}-{row['child']} (true {row['true_type']}): "
        if row["type"] is None:
            print(head + "not in the recovered tree")
            continue
        print(head + f"{row['type']}, position error {row['position_voxel']:.2f} voxel, axis error "
              f"{row['axis_deg']:.2f} deg, residuals " + ", ".join(f"{t} {v:.2f}" for t, v in row["residuals"].items()))  # fmt: skip
        if refined:
            ref = refined[(row["parent"], row["child"])]
            print(
                f"    refitted: position error {ref['position_voxel']:.2f} voxel, axis error {ref['axis_deg']:.2f} deg"
            )
    if "refined" in r:
        f = r["refined"]
        print(f"  refit in {f['refine_s']:.1f} s; data term (voxel^2): free poses {f['loss_free']:.4f}, "
              f"tree as fitted {f['loss_start']:.4f}, refitted {f['loss']:.4f}; EPE (voxel): free poses "
              f"{f['epe_free']:.3f} (max {f['epe_max_free']:.2f}), refitted {f['epe']:.3f} (max {f['epe_max']:.2f})")  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robot", choices=[c for c in CASES if c != "arm"])
    parser.add_argument("--all", action="store_true", help="the arm and every robot")
    parser.add_argument("--grid", type=int, default=64)
    parser.add_argument("--frames", type=int, help="default: 201 for the arm, 41 for a robot")
    parser.add_argument("--cameras", type=int, default=0)
    parser.add_argument("--from-truth", action="store_true", help="no fit: the joints of the true labels and motions")
    parser.add_argument("--refine", action="store_true", help="also refit the tree to the volumes (artiseg.articulate)")
    parser.add_argument("--json")
    args = parser.parse_args()
    if args.from_truth and args.cameras:
        parser.error("--from-truth uses the true labels and motions, not the volumes: leave out --cameras")
    names = list(CASES) if args.all else [args.robot or "arm"]
    out = []
    for name in names:
        r = run_case(name, args.grid, args.frames or CASES[name], args.cameras, args.from_truth, args.refine)
        report(r)
        out.append(r)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
