"""``artiseg export``: part meshes, the kinematic structure (URDF), an animated glTF, CSV and pictures."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from ..config.export import ExportOptions
from ..errors import InputError
from .common import folder_path

_FLAGS = {"mesh_formats": "--mesh-format", "smooth": "--smooth", "decimate": "--decimate", "fps": "--fps",
          "tolerance": "--tolerance", "root": "--root", "joints": "--joint"}  # fmt: skip


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "export", parents=[common], help="part meshes, kinematic structure (URDF), animated glTF, CSV and pictures"
    )
    d = ExportOptions()
    p.add_argument("result", help="result .npz from 'artiseg fit'")
    p.add_argument("--out", "-o", required=True, type=folder_path, help="output folder")
    p.add_argument("--mesh-format", default=",".join(d.mesh_formats),
                   help="comma-separated: ply, obj, glb, stl (default ply)")  # fmt: skip
    p.add_argument("--smooth", type=int, default=d.smooth, help="Taubin smoothing iterations of the meshes, 0 to "
                   "1000 (default 0)")  # fmt: skip
    p.add_argument("--joint", action="append", metavar="PART=TYPE",
                   help="force the type (rigid, slider, hinge, ball) of the joint ending in PART; repeatable")  # fmt: skip
    p.add_argument("--root", type=int, help="root part of the kinematic tree (default: the largest)")
    p.add_argument("--decimate", type=float, default=d.decimate, metavar="KEEP",
                   help="keep this fraction of each mesh's faces (quadric decimation; 1 = none)")  # fmt: skip
    p.add_argument("--fps", type=float, default=d.fps, help="frames per second of the animation (up to 1000)")
    p.add_argument("--refine", metavar="INPUT",
                   help="refit the joints (one axis and point each for all frames) and the root's motion to INPUT, the "
                   "volumes or silhouettes the result was fitted on (carved, and turned into distance fields, with the "
                   "options the result records; the defaults for results written before artiseg recorded them); "
                   "the motion written is then the tree's forward kinematics (artiseg.kinematics.fit_articulated)")  # fmt: skip
    p.add_argument("--fitted-shape", action="store_true", help="draw the parts from the fitted labels even where the "
                   "result holds a shape refined against the silhouettes (artiseg fit on silhouettes makes one)")  # fmt: skip
    p.add_argument("--overwrite", action="store_true",
                   help="replace the content of a non-empty --out folder: every file in it is deleted")  # fmt: skip
    p.add_argument("--tolerance", type=float, default=d.tolerance,
                   help="voxels by which a simpler joint may fit worse than the best one and still win (default 0.5; "
                   "not the carving option of fit and carve, which counts cameras)")  # fmt: skip
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..core.result import FitResult
    from ..export.model import export_model, refine_volumes

    result = FitResult.load(args.result)
    options = _options(args)
    out = Path(args.out).resolve()
    if options.overwrite and out.is_dir() and Path(args.result).resolve().is_relative_to(out):
        raise InputError(f"{args.result} lies inside --out {args.out}, whose old content --overwrite deletes; "
                         "export to another folder")  # fmt: skip
    refine = None
    if args.refine:  # the costly check, last
        try:
            volumes, carve_record = refine_volumes(args.refine, result)
        except InputError as err:
            raise InputError(f"--refine {err}") from None
        refine = (volumes, carve_record, args.refine)
    report = export_model(result, args.out, options, refine=refine)
    for j in report.tree.joints:
        print(f"joint {j.parent}-{j.child}: {j.type.value} (residual {j.residuals[j.type.value]:.3f} voxel)")
    if report.refit is not None:
        d = report.refit["data_term_voxel2"]
        print(f"joints refitted to {args.refine}: data term {d['tree_as_fitted']:.4f} -> {d['refitted']:.4f} voxel^2 "
              f"(the free poses: {d['free_poses']:.4f}); the residuals above are of the free poses")  # fmt: skip
    print(f"wrote {len(report.files)} files to {report.out}: {', '.join(report.files)}")
    return 0


def _options(args: argparse.Namespace) -> ExportOptions:
    """The flags as :class:`ExportOptions`; a refused option is named by its flag."""
    joints: dict[int, str] = {}
    for item in args.joint or []:
        part, sep, kind = item.partition("=")
        if not sep or not part.strip().isdigit():
            raise InputError(f"--joint expects PART=TYPE (e.g. 2=hinge), got {item!r}")
        if int(part) in joints:
            raise InputError(f"--joint names part {int(part)} twice; give one type per part")
        joints[int(part)] = kind
    values = {"mesh_formats": tuple(f for f in args.mesh_format.split(",") if f.strip()), "smooth": args.smooth,
              "decimate": args.decimate, "fps": args.fps, "tolerance": args.tolerance, "root": args.root,
              "joints": joints, "overwrite": args.overwrite, "refined_shape": not args.fitted_shape}  # fmt: skip
    try:
        return ExportOptions(**values)
    except InputError as err:
        text = str(err)
        for field in dataclasses.fields(ExportOptions):
            if text.startswith(field.name) and field.name in _FLAGS:
                text = _FLAGS[field.name] + text[len(field.name) :]
                break
        raise InputError(text) from None
