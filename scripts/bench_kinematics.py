#!/usr/bin/env python
"""Kinematic structure recovered from a fit of the arm, against the arm's true joints.

    python scripts/bench_kinematics.py                 # 64^3, 201 frames
    python scripts/bench_kinematics.py --cameras 8     # from hulls carved from 8 cameras

Reports, per joint: the chosen type (true: hinge), the joint position error (distance in voxels from the true
joint centre to the recovered hinge axis, or to the ball centre), the hinge axis error in degrees, and whether
the recovered tree equals the true one (upper arm - forearm - hand). Targets (issue 4): type right, position
<= 1 voxel, axis <= 2 degrees, tree edit distance 0.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import torch


def main() -> int:
    import artiseg
    from artiseg.kinematics import JointType, kinematic_tree
    from artiseg.metrics import match_parts
    from artiseg.synthetic import _AXES, _JOINTS

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid", type=int, default=64)
    parser.add_argument("--frames", type=int, default=201)
    parser.add_argument("--noise", type=float, default=0.0)
    parser.add_argument("--cameras", type=int, default=0)
    args = parser.parse_args()
    arm = artiseg.make_arm(frames=args.frames, grid=args.grid, noise=args.noise)
    volumes = arm.volumes
    if args.cameras:
        from artiseg.hull import arm_cameras, carve, grid_box, render_silhouettes

        cams = arm_cameras(arm, args.cameras)
        bounds, resolution = grid_box(tuple(arm.labels.shape), arm.spacing, arm.origin)
        volumes = carve(
            render_silhouettes(arm.volumes, arm.spacing, arm.origin, cams), cams, bounds, resolution
        ).volumes
    result = artiseg.fit(volumes, 3, spacing=arm.spacing, origin=arm.origin)
    tic = time.perf_counter()
    tree = kinematic_tree(result.poses, result.labels, result.spacing, result.origin)
    elapsed = time.perf_counter() - tic
    matching = match_parts(result.labels, arm.labels, 3)
    true_of = {p: j + 1 for j, p in enumerate(matching)}
    edges = sorted(tuple(sorted((true_of[j.parent], true_of[j.child]))) for j in tree.joints)
    print(
        f"arm {args.frames} frames of {args.grid}^3, noise {args.noise}, cameras {args.cameras or 'none (exact volumes)'}"
    )
    print(f"tree: root = true part {true_of[tree.root]}, edges {edges} (true [(1, 2), (2, 3)]): "
          f"{'equal, edit distance 0' if edges == [(1, 2), (2, 3)] else 'DIFFERENT'}; fitted in {elapsed:.2f} s")  # fmt: skip
    scale = args.grid / 64
    for j in tree.joints:
        a, b = sorted((true_of[j.parent], true_of[j.child]))
        if (a, b) not in ((1, 2), (2, 3)):
            print(f"joint {a}-{b}: not a true joint")
            continue
        k = b - 1  # 1: elbow, 2: wrist
        axis = torch.tensor(_AXES[k], dtype=torch.float64)
        axis = axis / axis.norm()
        centre = torch.tensor(_JOINTS[k], dtype=torch.float64) * scale * arm.spacing
        off = (centre - j.point) / arm.spacing
        if j.type is JointType.HINGE:
            pos = float((off - (off @ j.axis) * j.axis).norm())
            ang = math.degrees(math.acos(min(1.0, abs(float(j.axis @ axis)))))
        else:
            pos, ang = float(off.norm()), float("nan")
        name = {1: "elbow", 2: "wrist"}[k]
        print(f"{name}: type {j.type.value} (true hinge), position error {pos:.3f} voxel, axis error {ang:.2f} deg, "
              f"residuals " + ", ".join(f"{t} {v:.3f}" for t, v in j.residuals.items()))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
