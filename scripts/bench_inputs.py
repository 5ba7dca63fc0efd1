#!/usr/bin/env python
"""Fits from mesh and point-cloud sequences against the exact volumes, on the arm and xarm6.

    python scripts/bench_inputs.py                          # 48^3, 41 frames, arm and xarm6
    python scripts/bench_inputs.py --grid 32 --frames 21 --scenes arm

Each scene is written to a temporary folder as a mesh sequence (marching cubes of every frame, ``.ply``) and as
point clouds (surface samples, 0.2 voxel of noise, 6 missing patches of 1.5 voxel radius, 20000 +- 30 % points a
frame, no normals), read back and voxelised (:func:`artiseg.hull.voxelize_files`) either onto the scene's own grid
(``--like``) or onto a grid of their own (``--grid`` N voxels along the longest axis), then fitted with the true
part count. A fit on its own grid is scored against the true labels read at its voxel centres
(:func:`artiseg.scenes.labels_on_grid`); "decided" is the accuracy on the voxels the volumes decide
(:func:`artiseg.metrics.evidence_margin` on the fitted volumes).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

import artiseg
from artiseg.config.voxelize import VoxelizeOptions
from artiseg.hull import voxelize_files
from artiseg.io import VolumeSequence
from artiseg.metrics import evidence_margin
from artiseg.scenes.surfaces import labels_on_grid, save_surfaces, scene_meshes, scene_points


def scene(name: str, frames: int, grid: int):
    if name == "arm":
        return artiseg.make_arm(frames=frames, grid=grid)
    from artiseg.scenes.robots import make_robot

    return make_robot(name, frames=frames, grid=grid)


def score(seq: VolumeSequence, truth, label: str, parts: int, prep: float) -> dict:
    true = truth.labels if seq.shape == tuple(truth.labels.shape) else labels_on_grid(
        truth.labels, truth.spacing, truth.origin, seq)  # fmt: skip
    tic = time.perf_counter()
    result = artiseg.fit(seq, parts)
    wall = time.perf_counter() - tic
    config = artiseg.FitConfig()
    margin = evidence_margin(seq.volumes, true, truth.poses, spacing=seq.spacing, origin=seq.origin,
                             smooth=config.distance.final_smooth, band=config.distance.band)  # fmt: skip
    s = artiseg.evaluate(result.labels, true, poses=result.poses, true_poses=truth.poses, spacing=seq.spacing,
                         origin=seq.origin, margin=margin)  # fmt: skip
    vox = "x".join(map(str, seq.shape))
    iou = float("nan")
    if seq.shape == tuple(truth.labels.shape):
        a, b = seq.volumes, truth.volumes
        iou = float((a & b).sum()) / float((a | b).sum())
    print(f"| {label} | {vox} | {iou:.3f} | {s.accuracy:.3f} | {s.decidable_accuracy:.3f} | {s.epe:.2f} | "
          f"{prep:.1f} | {wall:.1f} |", flush=True)  # fmt: skip
    return {"case": label, "accuracy": s.accuracy, "decided": s.decidable_accuracy, "epe": s.epe}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--grid", type=int, default=48)
    ap.add_argument("--frames", type=int, default=41)
    ap.add_argument("--scenes", nargs="+", default=["arm", "xarm6"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    print("| case | grid | IoU with exact | accuracy | decided | EPE (voxel) | voxelise (s) | fit (s) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in args.scenes:
        truth = scene(name, args.frames, args.grid)
        parts = int(truth.poses.shape[1])
        exact = VolumeSequence(truth.volumes, truth.spacing, truth.origin)
        score(exact, truth, f"{name}, exact volumes", parts, 0.0)
        h = float(truth.spacing.min())
        with tempfile.TemporaryDirectory() as tmp:
            meshes = scene_meshes(truth.volumes, truth.spacing, truth.origin)
            save_surfaces(Path(tmp) / "meshes", meshes)
            clouds = scene_points(meshes, count=20000, count_spread=0.3, noise=0.2 * h, holes=6, hole_radius=1.5 * h,
                                  seed=args.seed)  # fmt: skip
            save_surfaces(Path(tmp) / "points", clouds, normals=False)
            for kind in ("meshes", "points"):
                for grid_like, where in ((exact, "scene's grid"), (None, f"own grid {args.grid}")):
                    tic = time.perf_counter()
                    try:
                        seq = voxelize_files(Path(tmp) / kind, grid_like=grid_like,
                                             options=VoxelizeOptions(grid=args.grid))  # fmt: skip
                    except artiseg.errors.InputError as err:  # a refused frame is a result too
                        print(f"| {name}, {kind}, {where} | refused: {err} |", flush=True)
                        continue
                    score(seq, truth, f"{name}, {kind}, {where}", parts, time.perf_counter() - tic)


if __name__ == "__main__":
    main()
