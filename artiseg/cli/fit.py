"""``artiseg fit``: segment frame 0 into parts and recover their motions."""

from __future__ import annotations

import argparse
import time

from ..config.fit import overrides_option, parse_value
from ..config.refine import RefineOptions, refine_options
from ..errors import InputError
from .common import (
    add_carve_options,
    add_fit_options,
    carve_options,
    check_out,
    fit_config,
    given_carve_flags,
    npz_path,
)


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("fit", parents=[common], help="segment frame 0 into parts and recover their motions")
    p.add_argument("input", help="volumes: .npz (key 'volumes', optional 'spacing', 'origin') or .npy (T, D, H, W); "
                   "or silhouettes (.npz with 'masks', or a folder with a camera file), carved first; or a folder of "
                   "meshes or point clouds, one a frame, voxelised first (grid 96; other grids: artiseg voxelize)")  # fmt: skip
    p.add_argument("--parts", "-R", type=_part_count, required=True, metavar="R|auto",
                   help="number of rigid parts R, or auto: as many as the motion tells apart (at most --max-parts)")  # fmt: skip
    p.add_argument("--max-parts", type=int, metavar="N", help="with --parts auto: start from N parts and merge what "
                   "the motion does not tell apart (default parts.max_parts, 16)")  # fmt: skip
    p.add_argument("--out", "-o", required=True, type=npz_path, help="result .npz")
    p.add_argument("--start", metavar="RESULT.npz", help="start EM from a previous result's labels (and poses, "
                   "if it has the same frames) instead of the automatic start")  # fmt: skip
    p.add_argument("--hulls", action="store_true", help="the volumes are visual hulls carved elsewhere: turn on the "
                   "hull-consistency term (model.hull_penalty=1; implied for silhouettes; only --set model.hull_penalty=... "
                   "overrides it)")  # fmt: skip
    p.add_argument("--no-refine-shape", action="store_true", help="silhouette input: keep frame 0's labelled hull "
                   "as the parts' shape (default: after the fit, every frame's silhouettes carve frame 0's voxels "
                   "through the parts' motions, artiseg.hull.refine_shape; the result stores the refined shape)")  # fmt: skip
    p.add_argument("--refine-set", action="append", metavar="OPTION=VALUE", help="one option of the shape "
                   "refinement (RefineOptions: threshold, clip, footprint, pose_margin, sigma_margin); repeatable")  # fmt: skip
    add_fit_options(p)
    add_carve_options(p)
    p.set_defaults(run=run)


def _part_count(text: str) -> int | str:
    if text.strip().lower() == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give a whole number of parts, or auto") from None


def run(args: argparse.Namespace) -> int:
    from ..checks import check_device
    from ..core.fit import fit
    from ..core.result import FitResult
    from ..hull.carving import carve as carve_hulls
    from ..hull.refine import refine_result
    from ..hull.silhouettes import is_silhouettes, load_sequence, load_silhouettes

    config = fit_config(args)
    device = check_device(args.device, "--device")
    check_out(args.out, args.input)  # --out may be --start: refining a result in place is safe (read first)
    silhouettes = is_silhouettes(args.input)
    if (args.hulls or silhouettes) and not overrides_option(args.set, "model.hull_penalty"):
        config = config.for_hulls()
    if args.max_parts is not None and args.parts != "auto":
        raise InputError(f"--max-parts is the ceiling of --parts auto, but --parts is {args.parts}; drop --max-parts")
    if args.start and args.parts == "auto":
        raise InputError("--parts auto chooses its own start; with --start give the count (--parts R)")
    start = None
    if args.start:  # checked before the (possibly long) carving
        start = FitResult.load(args.start)
        if start.parts != args.parts:
            raise InputError(f"--start {args.start} has {start.parts} parts but --parts is {args.parts}")
    given = given_carve_flags(args)
    if given and not silhouettes:
        raise InputError(f"{', '.join(given)}: carving options, but {args.input} holds volumes, not silhouettes; "
                         "drop them (carve elsewhere with artiseg carve)")  # fmt: skip
    refine = _refine_options(args, silhouettes)
    carve = carve_options(args)
    masks = cameras = None
    if silhouettes:  # carved here rather than by load_sequence: the refinement needs the masks and cameras too
        masks, cameras, bounds, resolution = load_silhouettes(args.input)
        masks = masks.to(device)
        seq = carve_hulls(masks, cameras, bounds, resolution, options=carve, progress=not args.quiet)
    else:
        seq, _ = load_sequence(args.input, carve=carve, device=device, progress=not args.quiet)
    init_labels = init_poses = None
    if start is not None:
        if not start.same_grid(seq):
            raise InputError(
                f"--start {args.start} is on another grid ({tuple(start.labels.shape)} voxels, spacing "
                f"{start.spacing.tolist()}, origin {start.origin.tolist()}) than the input "
                f"({tuple(seq.volumes.shape[1:])}, spacing {seq.spacing.tolist()}, origin {seq.origin.tolist()})"
            )
        init_labels = start.labels
        # its poses too when it covers the same frames; otherwise each part's motion is tracked from its voxels
        init_poses = start.poses if start.poses.shape[0] == seq.volumes.shape[0] else None
    result = fit(
        seq,
        args.parts,
        config=config,
        progress=not args.quiet,
        init_labels=init_labels,
        init_poses=init_poses,
        max_parts=args.max_parts,
    )
    if silhouettes:  # recorded, so that export --refine carves the same volumes
        result.carve = carve.as_dict()
    if refine is not None and masks is not None and cameras is not None:
        tic = time.perf_counter()
        result.refinement = refine_result(result, masks, cameras, options=refine)
        result.timings["refine"] = time.perf_counter() - tic
    out = result.save(args.out)
    print(f"wrote {out}: {result.parts} parts, {result.poses.shape[0]} frames, fit in {result.timings['total']:.1f} s")
    if result.part_count is not None:
        pc = result.part_count
        scores = list(pc.scores) + [None] * (len(pc.tried) - len(pc.scores))
        tried = ", ".join(f"{n} parts: least decided {'?' if s is None else f'{s:.2f}'}" for (n, _), s in
                          zip(pc.tried, scores, strict=True))  # fmt: skip
        need = "" if result.config is None else f"; a count needs {result.config.parts.decided_share:.2f}"
        print(f"parts: chose {pc.chosen} of at most {pc.max_parts} (fits: {tried}{need})")
    if result.confidence is not None:
        print(f"confidence: {result.confidence.summary()}")
    if result.refinement is not None:
        fitted, kept = int((result.labels > 0).sum()), int(result.refinement.shape.sum())
        print(f"shape refined against the silhouettes of every frame: {fitted - kept} of {fitted} labelled voxels "
              f"are phantom (label 0), in {result.timings['refine']:.1f} s")  # fmt: skip
    return 0


def _refine_options(args: argparse.Namespace, silhouettes: bool) -> RefineOptions | None:
    """The shape refinement's options (None: no refinement), checked before the work."""
    items = args.refine_set or []
    if not silhouettes or args.no_refine_shape:
        if items:
            why = "--no-refine-shape is given" if silhouettes else f"{args.input} holds volumes, not silhouettes"
            raise InputError(f"--refine-set: the shape refinement does not run ({why}); drop --refine-set")
        return None
    values = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--refine-set expects OPTION=VALUE (e.g. threshold=0.05), got {item!r}")
        values[key.strip()] = parse_value(text.strip())
    try:
        return refine_options(values)
    except ValueError as err:  # InputError and ConfigError
        raise InputError(f"--refine-set: {err}") from None
