"""``artiseg demo``: the paper's arm generated, fitted and scored; result, picture and meshes written."""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

from .. import __version__
from ..errors import InputError
from ..io.atomic import save_npz_atomic
from ..io.staging import staged_folder
from .common import add_fit_options, check_out, fit_config, folder_path

_FILES = ("result.npz", "input.npz", "segmentation.png", "part_1.ply", "part_2.ply", "part_3.ply")


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "demo", parents=[common], help="generate the arm, fit it, print the scores, write result, picture and meshes"
    )
    p.add_argument("--out", "-o", default="demo_out", type=folder_path, help="output folder (default demo_out)")
    p.add_argument("--frames", type=int, default=201, help="frames T (default 201)")
    p.add_argument("--grid", type=int, default=64, help="voxels along each axis of the cubic grid (default 64)")
    p.add_argument("--noise", type=float, default=0.0, help="surface noise of each frame, voxels (default 0)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the noise (default 0)")
    add_fit_options(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from ..checks import check_device
    from ..core.fit import fit
    from ..export.figures import save_png, segmentation_figure
    from ..export.meshes import part_meshes, save_meshes
    from ..metrics import evaluate
    from ..scenes.arm import make_arm
    from .evaluate import print_scores

    device = check_device(args.device, "--device")
    config = fit_config(args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {args.out} is a file; the demo writes a folder: give a folder name")
    for name in _FILES:
        check_out(str(out / name))  # before the fit: a folder in the way, or a folder this process cannot write
    print(f"artiseg {__version__} demo: the paper's 3-part arm, {args.frames} frames of {args.grid}^3, on {device}")
    tic = time.perf_counter()
    arm = make_arm(frames=args.frames, grid=args.grid, seed=args.seed, noise=args.noise)
    print(f"generated in {time.perf_counter() - tic:.1f} s ({int(arm.volumes[0].sum())} object voxels in frame 0)")
    result = fit(arm.volumes.to(device), 3, spacing=arm.spacing, origin=arm.origin, config=config,
                 progress=not args.quiet)  # fmt: skip
    scores = evaluate(result.labels.cpu(), arm.labels, poses=result.poses.cpu(), true_poses=arm.poses,
                      spacing=arm.spacing, origin=arm.origin)  # fmt: skip
    print_scores(scores.as_dict())
    print("timings         " + ", ".join(f"{k} {v:.2f} s" for k, v in result.timings.items()))
    print(f"machine         {platform.machine()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}")
    result = result.to("cpu")
    # the files of an earlier demo of the same names are replaced; anything else in the folder stays
    with staged_folder(out, replace="names", label="demo") as stage:
        result.save(stage / "result.npz")
        save_npz_atomic(stage / "input.npz", arm.arrays())
        save_png(segmentation_figure(result.labels, result.poses, result.spacing, result.origin),
                 stage / "segmentation.png")  # fmt: skip
        save_meshes(part_meshes(result.posterior, result.spacing, result.origin), stage)
        names = sorted(p.name for p in stage.iterdir())
    print("wrote " + ", ".join(str(out / n) for n in names))
    return 0
