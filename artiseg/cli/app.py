"""The ``artiseg`` command line: thin, it parses, loads, calls the library and saves.

Every user error prints one line ``artiseg: error: ...`` on stderr and exits with code 2; nothing is written
(results go through atomic writes). Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
import math
import os
import platform
import shutil
import signal
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import torch

from .. import __version__
from ..checks import check_number, check_poses, check_vector3
from ..config.fit import FitConfig, apply_overrides, load_config
from ..errors import ArtisegError, InputError

log = logging.getLogger("artiseg")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, exit 2 (argparse prints the usage too)
        self.exit(2, f"artiseg: error: {message} (see {self.prog} --help)\n")  # the prefix of every error


def _device(name: str) -> torch.device:
    try:
        device = torch.device(name)
    except RuntimeError:
        raise InputError(f"unknown device {name!r}; use cpu or cuda") from None
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise InputError(f"--device {name} was asked for but CUDA is not available here; use --device cpu")
        if device.index is not None and device.index >= count:
            raise InputError(f"--device {name}: this machine has {count} CUDA device(s), cuda:0..cuda:{count - 1}")
    elif device.type == "meta":
        raise InputError("--device meta holds no data; use cpu or cuda")
    elif device.type != "cpu":
        try:
            torch.empty(0, device=device)
        except (RuntimeError, AssertionError):
            raise InputError(f"--device {name} is not usable here; use cpu or cuda") from None
    return device


def _config(args: argparse.Namespace) -> FitConfig:
    return apply_overrides(load_config(args.config) if args.config else FitConfig(), args.set)


def _overrides(items: list[str] | None, key: str) -> bool:
    """Whether ``--set`` items (``section.option=value``) set ``key``."""
    return any(item.partition("=")[0].strip() == key for item in items or [])


def _is_silhouettes(path: str) -> bool:
    p = Path(path)
    if p.is_dir():
        return True
    if p.suffix.lower() == ".npz" and p.is_file():
        import zipfile

        try:
            with zipfile.ZipFile(p) as z:
                return "masks.npy" in z.namelist()
        except zipfile.BadZipFile:
            return False
    return False


def _check_out(out: str, *inputs: str | None) -> None:
    """Before the work: the output file can be written, and it is none of the inputs (which it would replace)."""
    from ..io.atomic import check_output_file

    target = Path(out).resolve()
    for given in inputs:
        if given and Path(given).exists() and Path(given).resolve() == target:
            raise InputError(
                f"--out {out} is the input {given}: writing it would replace the input; choose another name"
            )
    check_output_file(out)


def _carve_options(args: argparse.Namespace) -> Any:
    from ..config.carve import CarveOptions

    if args.subsamples < 1:  # the flags' names, not CarveOptions' fields
        raise InputError(f"--subsamples must be >= 1 (points per voxel edge), got {args.subsamples}")
    if args.tolerance < 0:
        raise InputError(f"--tolerance must be >= 0 cameras that may disagree, got {args.tolerance}")
    return CarveOptions(unseen=args.unseen, outside_image=args.outside_image, tolerance=args.tolerance,
                        subsamples=args.subsamples)  # fmt: skip


def _carve(path: str, args: argparse.Namespace, device: torch.device) -> Any:
    from ..hull.carving import carve, load_silhouettes

    masks, cameras, bounds, resolution = load_silhouettes(path)
    return carve(masks.to(device), cameras, bounds, resolution, options=_carve_options(args),
                 progress=not args.quiet)  # fmt: skip


def _load_input(path: str, args: argparse.Namespace, device: torch.device) -> Any:
    from ..io.volumes import load_volumes

    if _is_silhouettes(path):
        return _carve(path, args, device)
    seq = load_volumes(path)
    seq.volumes = seq.volumes.to(device)
    return seq


def _same_grid(result: Any, seq: Any) -> bool:
    """Whether a result's labels lie on the grid of a volume sequence (shape, spacing, origin)."""
    return (
        tuple(result.labels.shape) == tuple(seq.volumes.shape[1:])
        and torch.allclose(result.spacing.double(), seq.spacing.double().cpu())
        and torch.allclose(result.origin.double(), seq.origin.double().cpu())
    )


def _refine_input(path: str, result: Any) -> torch.Tensor:
    """The volumes ``(T, D, H, W)`` of ``export --refine``: the input ``result`` was fitted on, checked against it.
    Silhouettes are carved with the options the result records (the defaults for a result that records none)."""
    from ..hull.carving import carve, load_silhouettes
    from ..io.volumes import load_volumes

    if _is_silhouettes(path):
        masks, cameras, bounds, resolution = load_silhouettes(path)
        seq = carve(masks, cameras, bounds, resolution, options=result.carve_options())
    else:
        seq = load_volumes(path)
    grid = tuple(seq.volumes.shape[1:])
    if not _same_grid(result, seq):
        raise InputError(f"--refine {path}: its grid ({grid}, spacing {seq.spacing.tolist()}, origin "
                         f"{seq.origin.tolist()}) is not the result's ({tuple(result.labels.shape)}, spacing "
                         f"{result.spacing.tolist()}, origin {result.origin.tolist()}); give the input the result was "
                         "fitted on")  # fmt: skip
    if seq.volumes.shape[0] != result.poses.shape[0]:
        raise InputError(f"--refine {path} holds {seq.volumes.shape[0]} frames but the result {result.poses.shape[0]}; "
                         "give the input the result was fitted on")  # fmt: skip
    return seq.volumes


def _cmd_fit(args: argparse.Namespace) -> int:
    from ..core.fit import fit

    config = _config(args)
    device = _device(args.device)
    _check_out(args.out, args.input)  # --out may be --start: refining a result in place is safe (read first)
    hulls = args.hulls or _is_silhouettes(args.input)
    if hulls and not _overrides(args.set, "model.hull_penalty"):
        config = config.for_hulls()
    start = None
    if args.start:  # checked before the (possibly long) carving
        from ..core.result import FitResult

        start = FitResult.load(args.start)
        if start.parts != args.parts:
            raise InputError(f"--start {args.start} has {start.parts} parts but --parts is {args.parts}")
    if not _is_silhouettes(args.input):
        given = [flag for flag, value, default in (
            ("--tolerance", args.tolerance, 0), ("--unseen", args.unseen, "carve"),
            ("--outside-image", args.outside_image, "ignore"), ("--subsamples", args.subsamples, 1),
        ) if value != default]  # fmt: skip
        if given:
            raise InputError(f"{', '.join(given)}: carving options, but {args.input} holds volumes, not silhouettes; "
                             "drop them (carve elsewhere with artiseg carve)")  # fmt: skip
    seq = _load_input(args.input, args, device)
    init_labels = init_poses = None
    if start is not None:
        grid = tuple(seq.volumes.shape[1:])
        if not _same_grid(start, seq):
            raise InputError(
                f"--start {args.start} is on another grid ({tuple(start.labels.shape)} voxels, spacing "
                f"{start.spacing.tolist()}, origin {start.origin.tolist()}) than the input ({grid}, spacing "
                f"{seq.spacing.tolist()}, origin {seq.origin.tolist()})"
            )
        init_labels = start.labels
        # its poses too when it covers the same frames; otherwise each part's motion is tracked from its voxels
        init_poses = start.poses if start.poses.shape[0] == seq.volumes.shape[0] else None
    result = fit(
        seq, args.parts, config=config, progress=not args.quiet, init_labels=init_labels, init_poses=init_poses
    )
    if _is_silhouettes(args.input):  # recorded, so that export --refine carves the same volumes
        result.carve = _carve_options(args).as_dict()
    out = result.save(args.out)
    t = result.timings
    print(f"wrote {out}: {result.parts} parts, {result.poses.shape[0]} frames, fit in {t['total']:.1f} s")
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from ..io.atomic import save_npz_atomic
    from ..scenes.arm import make_arm

    _check_out(args.out)
    if args.image_size is not None and not args.cameras:
        raise InputError("--image-size: the size of the cameras' images, but no --cameras were asked for; add "
                         "--cameras N or drop it")  # fmt: skip
    image_size = 256 if args.image_size is None else args.image_size
    if not 8 <= image_size <= 8192:  # before the scene is made: 8192 pixels square is 64 MiB a mask already
        raise InputError(f"--image-size must be 8 to 8192 pixels, got {image_size}")
    if args.kind == "robot":
        from ..scenes.robots import ROBOTS, make_robot

        if not args.name:
            raise InputError(f"synth robot needs a robot: one of {', '.join(ROBOTS)}, or a .urdf file")
        unused = [flag for flag, value in (("--noise", args.noise), ("--spacing", args.spacing)) if value is not None]
        if unused:
            raise InputError(f"{' and '.join(unused)}: synth arm only; a robot keeps its URDF's units (metres) "
                             "and has exact volumes")  # fmt: skip
        arm = make_robot(args.name, frames=args.frames, grid=args.grid, amplitude=args.amplitude, seed=args.seed,
                         staggered=args.staggered)  # fmt: skip
    else:
        if args.staggered:
            raise InputError("--staggered: synth robot only; the arm's joints follow the paper's motion")
        if args.name:
            from ..scenes.robots import ROBOTS

            robot = args.name in ROBOTS or args.name.lower().endswith(".urdf")
            hint = f"for a robot: synth robot {args.name}" if robot else f"robots: {', '.join(ROBOTS)}"
            raise InputError(f"synth arm takes no name (got {args.name!r}); {hint}")
        arm = make_arm(frames=args.frames, grid=args.grid, amplitude=args.amplitude, noise=args.noise or 0.0,
                       spacing=1.0 if args.spacing is None else args.spacing, seed=args.seed)  # fmt: skip
    arrays = arm.arrays()
    what = "volumes"
    if args.cameras:
        from ..hull.carving import arm_cameras, grid_box, render_silhouettes

        cams = arm_cameras(arm, args.cameras, image_size)
        bounds, resolution = grid_box(tuple(arm.labels.shape), arm.spacing, arm.origin)
        masks = render_silhouettes(arm.volumes, arm.spacing, arm.origin, cams)
        arrays.update(masks=masks.numpy(), K=cams.K.numpy(), Rt=cams.Rt.numpy(), bounds=bounds.numpy(),
                      resolution=resolution.numpy())  # fmt: skip
        what = f"volumes and silhouettes from {args.cameras} cameras"
    out = save_npz_atomic(args.out, arrays)
    print(f"wrote {out}: {args.name or 'arm'} {what}, {args.frames} frames of {args.grid}^3, "
          f"{len(arm.part_names)} parts: {', '.join(arm.part_names)}")  # fmt: skip
    return 0


def _cmd_carve(args: argparse.Namespace) -> int:
    from ..io.volumes import save_volumes

    device = _device(args.device)
    _check_out(args.out, args.silhouettes)
    seq = _carve(args.silhouettes, args, device)
    out = save_volumes(args.out, seq)
    print(f"wrote {out}: {seq.frames} visual hulls of {'x'.join(map(str, seq.shape))} voxels")
    return 0


def _scores(result_path: str, truth_path: str) -> dict[str, Any]:
    from ..core.result import FitResult
    from ..io.volumes import read_npz
    from ..metrics import evaluate, evidence_margin

    result = FitResult.load(result_path)
    truth = read_npz(truth_path)
    if "gt_labels" not in truth:
        raise InputError(f"{truth_path} has no key 'gt_labels' (found: {', '.join(sorted(truth))})")
    raw = truth["gt_labels"]
    if raw.dtype.kind not in "iub":
        raise InputError(f"{truth_path}: gt_labels must be integer part labels, got {raw.dtype}")
    gt_labels = torch.from_numpy(raw.astype(np.int64))
    if gt_labels.numel() and int(gt_labels.min()) < 0:
        raise InputError(f"{truth_path}: gt_labels holds negative labels (down to {int(gt_labels.min())}); "
                         "0 is no part, 1..R the parts")  # fmt: skip
    if "gt_poses" in truth and truth["gt_poses"].dtype.kind not in "iuf":
        raise InputError(f"{truth_path}: gt_poses must hold numbers, got dtype {truth['gt_poses'].dtype}")
    gt_poses = torch.from_numpy(truth["gt_poses"]).double() if "gt_poses" in truth else None
    if gt_labels.shape != result.labels.shape:
        raise InputError(
            f"ground truth grid {tuple(gt_labels.shape)} differs from the result's {tuple(result.labels.shape)}"
        )
    for key, mine in (("spacing", result.spacing), ("origin", result.origin)):
        if key in truth:  # the same voxels must be the same places, or the scores compare different worlds
            theirs = check_vector3(truth[key], f"{truth_path}: {key}", positive=key == "spacing")  # as load_volumes
            if not torch.allclose(theirs, mine.double().cpu(), rtol=1e-6, atol=1e-9):
                raise InputError(f"{truth_path} has {key} {theirs.tolist()} but the result {mine.tolist()}: "
                                 "they are not on the same grid (was the result fitted from this file?)")  # fmt: skip
    note = None  # why there is no EPE
    (t, r), g = result.poses.shape[:2], tuple(gt_poses.shape) if gt_poses is not None else ()
    if gt_poses is None:
        note = f"{truth_path} has no gt_poses"
    elif len(g) != 4 or g[2:] != (4, 4):
        note = f"the ground truth's gt_poses has shape {g}, not (frames, parts, 4, 4)"
        gt_poses = None
    else:  # NaN or non-rigid truth would give an EPE (and a margin) of nothing
        gt_poses = check_poses(gt_poses, g[0], g[1], f"{truth_path}: gt_poses", tol=1e-3, row_tol=1e-6)
        if g[:2] != (t, r):  # other part or frame counts: the labels can still be scored, and the margin is the truth's
            note = f"the result has {r} parts and {t} frames, the ground truth {g[1]} parts and {g[0]} frames"
    margin, why = None, note if gt_poses is None else f"{truth_path} has no volumes"
    if gt_poses is not None and "volumes" in truth:  # a scene file (artiseg synth): what its volumes can decide
        try:
            margin = evidence_margin(torch.from_numpy(truth["volumes"]), gt_labels, gt_poses, spacing=result.spacing,
                                     origin=result.origin)  # fmt: skip
        except InputError as err:
            why = f"{truth_path}: {err}"
    epe = note is None
    scores = evaluate(result.labels, gt_labels, poses=result.poses if epe else None,
                      true_poses=gt_poses if epe else None, spacing=result.spacing, origin=result.origin,
                      margin=margin).as_dict()  # fmt: skip
    if note:
        scores["epe_not_computed"] = note
    if margin is None:
        scores["decidable_not_computed"] = why
    return scores


def _print_scores(scores: dict[str, Any]) -> None:
    print(f"voxel accuracy  {scores['accuracy']:.4f}")
    print(f"mean IoU        {scores['mean_iou']:.4f}")
    print(f"Rand index      {scores['rand_index']:.4f}")
    print(f"object voxels   {scores['object_accuracy']:.4f} with the right part (of the true object's voxels)")
    if "decidable_not_computed" in scores:
        print(f"decided voxels  not computed: {scores['decidable_not_computed']}")
    elif math.isfinite(scores["decidable_accuracy"]):
        print(f"decided voxels  {scores['decidable_accuracy']:.4f} with the right part, of the "
              f"{scores['decidable_fraction']:.0%} of the object that the volumes decide (their true motion fits them "
              "better than any other part's; artiseg.metrics.evidence_margin)")  # fmt: skip
    if "epe_not_computed" in scores:
        print(f"mean EPE        not computed: {scores['epe_not_computed']}")
        return
    print(f"mean EPE        {scores['epe']:.3f} voxel (per part: {', '.join(f'{e:.3f}' for e in scores['epe_per_part'])};"
          f" max {scores['epe_max']:.2f})")  # fmt: skip


def _no_nan(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _no_nan(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_no_nan(v) for v in value]
    return value


def _cmd_eval(args: argparse.Namespace) -> int:
    scores = _scores(args.result, args.truth)
    if args.json:  # strict JSON: a score that could not be computed (NaN) is null
        print(json.dumps(_no_nan(scores), indent=2, allow_nan=False))
    else:
        _print_scores(scores)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from ..core.fit import fit
    from ..export.figures import save_png, segmentation_figure
    from ..export.meshes import part_meshes, save_meshes
    from ..metrics import evaluate
    from ..scenes.arm import make_arm

    device = _device(args.device)
    config = _config(args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {args.out} is a file; the demo writes a folder: give a folder name")
    for name in ("result.npz", "input.npz", "segmentation.png", "part_1.ply", "part_2.ply", "part_3.ply"):
        _check_out(str(out / name))  # before the fit: a folder in the way, or a folder this process cannot write
    print(f"artiseg {__version__} demo: the paper's 3-part arm, {args.frames} frames of {args.grid}^3, on {device}")
    tic = time.perf_counter()
    arm = make_arm(frames=args.frames, grid=args.grid, seed=args.seed, noise=args.noise)
    print(f"generated in {time.perf_counter() - tic:.1f} s ({int(arm.volumes[0].sum())} object voxels in frame 0)")
    result = fit(arm.volumes.to(device), 3, spacing=arm.spacing, origin=arm.origin, config=config,
                 progress=not args.quiet)  # fmt: skip
    scores = evaluate(result.labels.cpu(), arm.labels, poses=result.poses.cpu(), true_poses=arm.poses,
                      spacing=arm.spacing, origin=arm.origin)  # fmt: skip
    _print_scores(scores.as_dict())
    t = result.timings
    print("timings         " + ", ".join(f"{k} {v:.2f} s" for k, v in t.items()))
    print(f"machine         {platform.machine()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}")
    from ..io.atomic import save_npz_atomic

    # Every file is made in a hidden folder inside ``out`` first, then renamed into place: a failure while making
    # them leaves ``out`` as it was. The renames at the end replace the files of an earlier demo of the same names
    # (a rename failing half way, which a full disk cannot cause, would leave old and new files mixed).
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".artiseg-demo.", dir=out))
    try:
        result.save(stage / "result.npz")
        save_npz_atomic(stage / "input.npz", arm.arrays())
        save_png(segmentation_figure(result.labels.cpu(), result.poses.cpu(), result.spacing, result.origin),
                 stage / "segmentation.png")  # fmt: skip
        save_meshes(part_meshes(result.posterior.cpu(), result.spacing, result.origin), stage)
        names = sorted(p.name for p in stage.iterdir())
        for name in names:
            if (out / name).is_dir():
                raise IsADirectoryError(errno.EISDIR, "a folder is in the way of the output file", str(out / name))
        for name in names:
            os.replace(stage / name, out / name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    print("wrote " + ", ".join(str(out / n) for n in names))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from ..core.result import FitResult
    from ..export.figures import joint_plot, motion_gif, save_png, segmentation_figure
    from ..export.formats import (
        joint_range,
        joint_units,
        joint_values,
        write_glb,
        write_motion_csv,
        write_motion_npz,
        write_urdf,
    )
    from ..export.meshes import part_meshes, save_meshes
    from ..io.atomic import atomic_write, check_output_file
    from ..kinematics.tree import JointType, check_tree_options, default_root, kinematic_tree

    result = FitResult.load(args.result)
    formats = [f.strip().lower() for f in args.mesh_format.split(",") if f.strip()]
    bad = sorted(set(formats) - {"ply", "obj", "glb", "stl"})
    if bad:
        raise InputError(f"unknown mesh format(s) {', '.join(bad)}; choose from ply, obj, glb, stl")
    prefer = {}
    for item in args.joint or []:
        part, sep, kind = item.partition("=")
        if not sep or not part.strip().isdigit():
            raise InputError(f"--joint expects PART=TYPE (e.g. 2=hinge), got {item!r}")
        if int(part) in prefer:
            raise InputError(f"--joint names part {int(part)} twice; give one type per part")
        try:
            prefer[int(part)] = JointType(kind.strip().lower())
        except ValueError:
            valid = ", ".join(t.value for t in JointType)
            raise InputError(f"--joint {item!r}: unknown joint type {kind.strip()!r}; choose one of {valid}") from None
    try:  # before the meshes are built
        root = args.root if args.root is not None else default_root(result.labels, result.parts)
        check_tree_options(result.parts, root, prefer)
    except InputError as err:
        raise InputError(f"{err} (--root, --joint)") from None
    empty = [i for i in range(1, result.parts + 1) if int((result.labels == i).sum()) == 0]
    if empty:
        raise InputError(f"part(s) {empty} have no voxels in the result; refit with fewer parts")
    check_number(args.fps, "--fps", low=0.0, strict=True, unit="frames per second")  # before the work
    check_number(args.tolerance, "--tolerance", low=0.0, unit="voxels")
    if args.smooth < 0:
        raise InputError(f"--smooth must be >= 0 smoothing iterations, got {args.smooth}")
    if not 0.0 < args.decimate <= 1.0:
        raise InputError(f"--decimate must be the fraction of faces to keep, in (0, 1], got {args.decimate}")
    if not formats:
        raise InputError(f"--mesh-format {args.mesh_format!r} names no format; choose from ply, obj, glb, stl")
    out = Path(args.out).resolve()
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {args.out} is a file; the export writes a folder: give a folder name")
    check_output_file(out / "kinematics.json")  # a file in the way above it, or a folder this process cannot write
    if out.is_dir() and any(out.iterdir()):
        if not args.overwrite:
            raise InputError(f"--out {args.out} is a folder that is not empty; choose a new folder or pass --overwrite")
        if Path(args.result).resolve().is_relative_to(out):
            raise InputError(f"{args.result} lies inside --out {args.out}, whose old content --overwrite deletes; "
                             "export to another folder")  # fmt: skip
    refine_on = _refine_input(args.refine, result) if args.refine else None  # the costly check, last
    # Build everything in a hidden folder on the target's file system (inside it if it exists: it may be a mount
    # point or the working directory), then move it in: an interrupted export changes nothing.
    if out.is_dir():
        stage = Path(tempfile.mkdtemp(prefix=".artiseg-export.", dir=out))
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        meshes = part_meshes(result.posterior, result.spacing, result.origin, smooth=args.smooth, keep=args.decimate)
        for fmt in formats:
            save_meshes(meshes, stage, file_type=fmt)
        tree = kinematic_tree(result.poses, result.labels, result.spacing, result.origin, tolerance=args.tolerance,
                              root=root, prefer=prefer)  # fmt: skip
        poses, refit = result.poses, None
        if refine_on is not None:
            from ..kinematics.articulate import fit_articulated

            # the distance fields as the fit's final step made them (the defaults for a result that records none)
            distance = (result.config or FitConfig()).distance
            art = fit_articulated(tree, refine_on, result.posterior, result.spacing, result.origin,
                                  free_poses=result.poses, smooth=distance.final_smooth, band=distance.band)  # fmt: skip
            tree, poses = art.tree, art.poses
            refit = {"input": str(args.refine), "data_term_voxel2": {
                "free_poses": art.loss_free, "tree_as_fitted": art.loss_start, "refitted": art.loss},
                "residuals_voxel": "of the joint fits to the free poses, before the refit",
                "distance": {"smooth": distance.final_smooth, "band": distance.band,
                             "from": "the result" if result.config is not None else "the defaults"},
                "carve": None if not _is_silhouettes(args.refine) else {
                    "options": result.carve_options().as_dict(),
                    "from": "the result" if result.carve is not None else "the defaults"}}  # fmt: skip
        write_urdf(stage, tree, meshes)
        write_glb(stage / "motion.glb", meshes, poses, fps=args.fps)
        write_motion_csv(stage / "motion.csv", poses)
        write_motion_npz(stage / "motion.npz", poses, tree)
        summary = {
            "root": tree.root,
            "refit": refit,
            "joints": [
                {"parent": j.parent, "child": j.child, "type": j.type.value, "residuals_voxel": j.residuals,
                 "point": j.point.tolist(), "axis": j.axis.tolist(), "contact_voxels": j.contact,
                 "range": joint_range(j)}
                for j in tree.joints
            ],
        }  # fmt: skip
        with atomic_write(stage / "kinematics.json", "w") as fh:
            json.dump(summary, fh, indent=2)
        save_png(segmentation_figure(result.labels, poses, result.spacing, result.origin), stage / "segmentation.png")
        save_png(joint_plot(joint_values(tree), units=joint_units(tree)), stage / "joints.png")
        motion_gif(result.labels, poses, result.spacing, result.origin, stage / "motion.gif", fps=args.fps)
        names = sorted(p.name for p in stage.iterdir())
        _publish(stage, out)
    finally:
        shutil.rmtree(stage, ignore_errors=True)  # gone already when ``out`` was new
    for j in tree.joints:
        print(f"joint {j.parent}-{j.child}: {j.type.value} (residual {j.residuals[j.type.value]:.3f} voxel)")
    if refit is not None:
        d = refit["data_term_voxel2"]
        print(f"joints refitted to {args.refine}: data term {d['tree_as_fitted']:.4f} -> {d['refitted']:.4f} voxel^2 "
              f"(the free poses: {d['free_poses']:.4f}); the residuals above are of the free poses")  # fmt: skip
    print(f"wrote {len(names)} files to {out}: {', '.join(names)}")
    return 0


def _publish(stage: Path, out: Path) -> None:
    """Put the content of the folder ``stage`` in the place of ``out``'s, by renames only.

    A new ``out`` is ``stage`` renamed (one step). An existing one (``stage`` lies inside it) has its old entries
    moved into a hidden folder, then the new ones moved in; if anything fails on the way, the new entries leave and
    the old ones come back. The old entries are deleted only once the new ones are all in place.
    """
    from ..io.atomic import current_umask

    if not out.exists():
        stage.chmod(0o777 & ~current_umask())  # mkdtemp makes it private
        os.replace(stage, out)
        return
    old = Path(tempfile.mkdtemp(prefix=".artiseg-old.", dir=out))
    moved: list[str] = []
    placed: list[str] = []
    try:
        for entry in sorted(out.iterdir()):
            if entry not in (stage, old):
                os.replace(entry, old / entry.name)
                moved.append(entry.name)
        for entry in sorted(stage.iterdir()):
            os.replace(entry, out / entry.name)
            placed.append(entry.name)
    except BaseException:
        for name in placed:
            os.replace(out / name, stage / name)
        for name in moved:
            os.replace(old / name, out / name)
        old.rmdir()  # left in place, with whatever it still holds, if a step above failed
        raise
    try:
        shutil.rmtree(old)
    except OSError as err:  # the new export is complete; only the old content could not all be deleted
        log.warning("the export is in place, but the old content moved to %s could not all be deleted (%s); "
                    "delete it by hand", old, err)  # fmt: skip


def _npz_path(text: str) -> str:
    if Path(text).suffix.lower() != ".npz":
        raise argparse.ArgumentTypeError(f"{text!r}: the output is an .npz archive, so its name must end in .npz")
    return text


def _folder_path(text: str) -> str:
    if not text.strip():  # "" resolves to the working directory, which --overwrite would empty
        raise argparse.ArgumentTypeError("the output folder is empty text; name a folder (an unset shell variable?)")
    return text


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="artiseg", description="Rigid parts and their motions from a time series of 3D volumes.")
    parser.add_argument("--version", action="version", version=f"artiseg {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="log more (-v info, -vv debug)")
    # -v after the command too (artiseg fit ... -v); SUPPRESS keeps a -v given before it
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "-v", "--verbose", action="count", default=argparse.SUPPRESS, help="log more (-v info, -vv debug)"
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def add_carve_options(p: argparse.ArgumentParser) -> None:
        what = "; silhouette input only" if p.prog.endswith(" fit") else ""
        p.add_argument("--tolerance", type=int, default=0,
                       help=f"cameras that may disagree, for noisy silhouettes (default 0{what})")  # fmt: skip
        p.add_argument("--unseen", default="carve", choices=["carve", "keep"],
                       help=f"voxels no camera sees (default carve{what})")  # fmt: skip
        p.add_argument("--outside-image", default="ignore", choices=["ignore", "carve"],
                       help=f"how a camera votes on voxels outside its image (default ignore{what})")  # fmt: skip
        p.add_argument("--subsamples", type=int, default=1,
                       help=f"test s^3 points per voxel, for thin parts (default 1{what})")  # fmt: skip

    def add_fit_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", help="TOML file of options (see configs/default.toml)")
        p.add_argument("--set", action="append", metavar="SECTION.OPTION=VALUE", help="override one option")
        p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
        p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = sub.add_parser("fit", parents=[common], help="segment frame 0 into parts and recover their motions")
    p.add_argument("input", help="volumes: .npz (key 'volumes', optional 'spacing', 'origin') or .npy (T, D, H, W); "
                   "or silhouettes (.npz with 'masks', or a folder with cameras.json), carved first")  # fmt: skip
    p.add_argument("--parts", "-R", type=int, required=True, help="number of rigid parts R")
    p.add_argument("--out", "-o", required=True, type=_npz_path, help="result .npz")
    p.add_argument("--start", metavar="RESULT.npz", help="start EM from a previous result's labels (and poses, "
                   "if it has the same frames) instead of the automatic start")  # fmt: skip
    p.add_argument("--hulls", action="store_true", help="the volumes are visual hulls carved elsewhere: turn on the "
                   "hull-consistency term (model.hull_penalty=1; implied for silhouettes; only --set model.hull_penalty=... "
                   "overrides it)")  # fmt: skip
    add_fit_options(p)
    add_carve_options(p)
    p.set_defaults(run=_cmd_fit)

    p = sub.add_parser("synth", parents=[common], help="generate a synthetic sequence with ground truth")
    p.add_argument(
        "kind", choices=["arm", "robot"], help="the paper's arm, or a robot from a URDF (needs artiseg[scenes])"
    )
    p.add_argument("name", nargs="?", help="robot: panda, xarm6, a1, mini_cheetah, or a .urdf file (its path, or one in "
                   "pybullet_data)")  # fmt: skip
    p.add_argument("--out", "-o", required=True, type=_npz_path, help="sequence .npz")
    p.add_argument("--frames", type=int, default=201, help="frames T (default 201)")
    p.add_argument("--grid", type=int, default=64, help="voxels along each axis of the cubic grid (default 64)")
    p.add_argument("--amplitude", type=float, default=1.0, help="scale of the joint angles (default 1)")
    p.add_argument("--noise", type=float, help="arm: surface noise, voxels (default 0)")
    p.add_argument("--spacing", type=float, help="arm: voxel size in world units (default 1)")
    p.add_argument("--staggered", action="store_true", help="robot: each joint sweeps over its own stretch of the "
                   "sequence instead of all in step")  # fmt: skip
    p.add_argument(
        "--seed", type=int, default=0, help="random seed: the arm's noise, a robot's joint directions (default 0)"
    )
    p.add_argument("--cameras", type=int, default=0, help="also render silhouettes from a ring of this many cameras")
    p.add_argument(
        "--image-size", type=int, help="with --cameras: images of this many pixels square, 8 to 8192 (default 256)"
    )
    p.set_defaults(run=_cmd_synth)

    p = sub.add_parser("carve", parents=[common], help="carve visual hulls from calibrated silhouettes")
    p.add_argument("silhouettes", help=".npz with masks, K, Rt, bounds, resolution; or a folder with cameras.json")
    p.add_argument("--out", "-o", required=True, type=_npz_path, help="volumes .npz")
    add_carve_options(p)
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda: where the carving runs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_cmd_carve)

    p = sub.add_parser("eval", parents=[common], help="score a result against ground truth")
    p.add_argument("result", help="result .npz from 'artiseg fit'")
    p.add_argument("truth", help=".npz with gt_labels (and gt_poses), e.g. from 'artiseg synth'")
    p.add_argument("--json", action="store_true", help="print the scores as JSON (null where not computed)")
    p.set_defaults(run=_cmd_eval)

    p = sub.add_parser(
        "export", parents=[common], help="part meshes, kinematic structure (URDF), animated glTF, CSV and pictures"
    )
    p.add_argument("result", help="result .npz from 'artiseg fit'")
    p.add_argument("--out", "-o", required=True, type=_folder_path, help="output folder")
    p.add_argument("--mesh-format", default="ply", help="comma-separated: ply, obj, glb, stl (default ply)")
    p.add_argument("--smooth", type=int, default=0, help="Taubin smoothing iterations of the meshes (default 0)")
    p.add_argument(
        "--joint",
        action="append",
        metavar="PART=TYPE",
        help="force the type (rigid, slider, hinge, ball) of the joint ending in PART; repeatable",
    )
    p.add_argument("--root", type=int, help="root part of the kinematic tree (default: the largest)")
    p.add_argument("--decimate", type=float, default=1.0, metavar="KEEP",
                   help="keep this fraction of each mesh's faces (quadric decimation; 1 = none)")  # fmt: skip
    p.add_argument("--fps", type=float, default=25.0, help="frames per second of the animation")
    p.add_argument("--refine", metavar="INPUT",
                   help="refit the joints (one axis and point each for all frames) and the root's motion to INPUT, the "
                   "volumes or silhouettes the result was fitted on (carved, and turned into distance fields, with the "
                   "options the result records; the defaults for results written before artiseg recorded them); "
                   "the motion written is then the tree's forward kinematics (artiseg.articulate)")  # fmt: skip
    p.add_argument("--overwrite", action="store_true",
                   help="replace the content of a non-empty --out folder: every file in it is deleted")  # fmt: skip
    p.add_argument(
        "--tolerance",
        type=float,
        default=0.5,
        help="voxels by which a simpler joint may fit worse than the best one and still win (default 0.5; not the "
        "carving option of fit and carve, which counts cameras)",
    )
    p.set_defaults(run=_cmd_export)

    p = sub.add_parser(
        "demo", parents=[common], help="generate the arm, fit it, print the scores, write result, picture and meshes"
    )
    p.add_argument("--out", "-o", default="demo_out", type=_folder_path, help="output folder (default demo_out)")
    p.add_argument("--frames", type=int, default=201, help="frames T (default 201)")
    p.add_argument("--grid", type=int, default=64, help="voxels along each axis of the cubic grid (default 64)")
    p.add_argument("--noise", type=float, default=0.0, help="surface noise of each frame, voxels (default 0)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the noise (default 0)")
    add_fit_options(p)
    p.set_defaults(run=_cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = logging.StreamHandler(sys.stderr)  # on artiseg's logger: a host's logging setup stays as it is
    handler.setFormatter(_OneLine())
    logger = logging.getLogger("artiseg")
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel([logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)])
    shown = warnings.showwarning
    warnings.showwarning = _one_line_warning
    # A `kill` (SIGTERM) unwinds like Ctrl-C, so that the half-built outputs in temporary files are removed too;
    # only where SIGTERM has its default action (a host program's own handler, or an ignored SIGTERM, stays).
    ours = threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    if ours:
        signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(args.run(args))
    except ArtisegError as err:
        print(f"artiseg: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a path that cannot be read or written: say which, without a traceback
        where = f": {err.filename}" if err.filename else ""
        print(f"artiseg: error: {err.strerror or err}{where}", file=sys.stderr)
        return 2
    except (MemoryError, RuntimeError) as err:
        if not _out_of_memory(err):
            raise
        print("artiseg: error: out of memory: the grid and frames need more memory than this machine has; use a "
              "coarser resolution, fewer frames or another device (no file is left half written)", file=sys.stderr)  # fmt: skip
        return 2
    except KeyboardInterrupt as err:
        how = "terminated" if isinstance(err, _Terminated) else "interrupted"
        print(f"artiseg: {how}; no file is left half written", file=sys.stderr)
        return 143 if isinstance(err, _Terminated) else 130
    finally:
        if ours:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
        warnings.showwarning = shown
        logger.removeHandler(handler)
        logger.setLevel(level)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the command runs so that every ``finally`` cleans up as for Ctrl-C."""


def _terminate(signum: int, frame: Any) -> NoReturn:
    raise _Terminated


class _OneLine(logging.Formatter):
    """``artiseg: warning: ...`` for logged warnings and errors (as for ``warnings.warn``), ``artiseg: ...`` for
    the -v progress lines."""

    def format(self, record: logging.LogRecord) -> str:
        level = f"{record.levelname.lower()}: " if record.levelno >= logging.WARNING else ""
        return f"artiseg: {level}{record.getMessage()}"


def _one_line_warning(message: Warning | str, category: type[Warning], *_: Any, **__: Any) -> None:
    """A library warning on the command line: one line, without the Python source line it came from."""
    print(f"artiseg: warning: {message}", file=sys.stderr)


def _out_of_memory(err: BaseException) -> bool:
    """An allocation failure (numpy's MemoryError, torch's CPU allocator or CUDA out of memory)."""
    text = str(err)
    cuda_oom = getattr(torch, "OutOfMemoryError", torch.cuda.OutOfMemoryError)  # torch.OutOfMemoryError: 2.5 on
    return (
        isinstance(err, (MemoryError, cuda_oom)) or "can't allocate memory" in text or ("out of memory" in text.lower())
    )
