"""``artiseg synth``: a synthetic sequence with ground truth (the paper's arm, a robot from a URDF, or a procedural
tree of many links)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError
from ..io.atomic import save_npz_atomic
from .common import check_out, folder_path, npz_path

MAX_CAMERAS = 256
CAMERA_FORMATS = ("json", "colmap", "nerf")  # artiseg.hull.CameraFormat's values, here so that --help needs no torch
TREE_KINDS = ("chain", "hand", "hexapod", "insect", "quadruped", "creature")  # artiseg.scenes.trees.TREE_KINDS


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("synth", parents=[common], help="generate a synthetic sequence with ground truth")
    p.add_argument(
        "kind",
        choices=["arm", "robot", "tree"],
        help="the paper's arm, a robot from a URDF (needs artiseg[scenes]), or a procedural tree of 2 to 60 links",
    )
    p.add_argument("name", nargs="?", help="robot: panda, xarm6, a1, mini_cheetah, or a .urdf file (its path, or one in "
                   f"pybullet_data); tree: {', '.join(TREE_KINDS)}")  # fmt: skip
    p.add_argument("--out", "-o", required=True, type=npz_path, help="sequence .npz")
    p.add_argument("--frames", type=int, help="frames T (default 201; a tree 60)")
    p.add_argument("--links", type=int, help="tree: the link count where the kind allows it (chain, creature: 2 to 60; "
                   "hexapod 1+6k, insect 27+2a, quadruped 3+4k; hand 16)")  # fmt: skip
    p.add_argument("--fixed-root", action="store_true", help="tree: the root link stays still")
    p.add_argument("--grid", type=int, default=64, help="voxels along each axis of the cubic grid (default 64)")
    p.add_argument("--amplitude", type=float, default=1.0, help="scale of the joint angles (default 1)")
    p.add_argument("--noise", type=float, help="arm: surface noise, voxels (default 0)")
    p.add_argument("--spacing", type=float, help="arm: voxel size in world units (default 1)")
    p.add_argument("--staggered", action="store_true", help="robot: each joint sweeps over its own stretch of the "
                   "sequence instead of all in step")  # fmt: skip
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="random seed: the arm's noise, a robot's joint directions, a tree's shapes and motion (default 0)",
    )
    p.add_argument("--cameras", type=int, help=f"also render silhouettes from a ring of this many cameras, 1 to "
                   f"{MAX_CAMERAS}")  # fmt: skip
    p.add_argument(
        "--image-size", type=int, help="with --cameras: images of this many pixels square, 8 to 8192 (default 256)"
    )
    p.add_argument("--silhouettes", type=folder_path, metavar="FOLDER", help="with --cameras: also write the "
                   "silhouettes as a folder of PNG masks, one subfolder per camera, and a camera file (a new or empty "
                   "folder)")  # fmt: skip
    p.add_argument("--camera-format", choices=CAMERA_FORMATS, help="the camera file of --silhouettes: "
                   "json (cameras.json, default), colmap (sparse/0/cameras.txt + images.txt, grid.json) or nerf "
                   "(transforms.json)")  # fmt: skip
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..hull import arm_cameras, grid_box, render_silhouettes, save_silhouette_folder
    from ..hull.silhouettes import check_output_folder
    from ..scenes.arm import make_arm
    from ..scenes.trees import make_tree

    check_out(args.out)
    if args.cameras is not None and not 1 <= args.cameras <= MAX_CAMERAS:
        raise InputError(f"--cameras must be 1 to {MAX_CAMERAS} cameras, got {args.cameras}; leave it out for volumes "
                         "alone")  # fmt: skip
    if args.image_size is not None and not args.cameras:
        raise InputError("--image-size: the size of the cameras' images, but no --cameras were asked for; add "
                         "--cameras N or drop it")  # fmt: skip
    if args.silhouettes is not None and not args.cameras:
        raise InputError("--silhouettes: a folder of the cameras' silhouettes, but no --cameras were asked for; add "
                         "--cameras N or drop it")  # fmt: skip
    if args.camera_format is not None and args.silhouettes is None:
        raise InputError("--camera-format: the camera file of the --silhouettes folder, but no --silhouettes folder "
                         "was given; add --silhouettes FOLDER or drop it")  # fmt: skip
    if args.silhouettes is not None:
        if Path(args.silhouettes).resolve() == Path(args.out).resolve():
            raise InputError(f"--silhouettes {args.silhouettes} is --out too; give the folder another name")
        check_output_folder(args.silhouettes)
    image_size = 256 if args.image_size is None else args.image_size
    if not 8 <= image_size <= 8192:  # before the scene is made: 8192 pixels square is 64 MiB a mask already
        raise InputError(f"--image-size must be 8 to 8192 pixels, got {image_size}")
    if args.frames is None:
        args.frames = 60 if args.kind == "tree" else 201
    if args.kind != "tree" and args.links is not None:
        raise InputError("--links: synth tree only; the arm has 3 parts, and a robot the parts of its URDF")
    if args.kind != "tree" and args.fixed_root:
        raise InputError("--fixed-root: synth tree only (a robot's base moves unless make_robot(moving_base=False))")
    if args.kind == "tree":
        if not args.name:
            raise InputError(f"synth tree needs a kind: one of {', '.join(TREE_KINDS)}")
        unused = [flag for flag, value in (("--noise", args.noise), ("--spacing", args.spacing),
                                           ("--staggered", args.staggered or None)) if value is not None]  # fmt: skip
        if unused:
            raise InputError(f"{' and '.join(unused)}: not for a tree, whose volumes are exact, whose grid is fitted "
                             "around its motion and whose joints each move on a swing of their own")  # fmt: skip
        scene = make_tree(args.name, links=args.links, frames=args.frames, grid=args.grid, seed=args.seed,
                          amplitude=args.amplitude, moving_root=not args.fixed_root)  # fmt: skip
    elif args.kind == "robot":
        from ..scenes.robots import ROBOTS, make_robot  # the optional extra artiseg[scenes]

        if not args.name:
            raise InputError(f"synth robot needs a robot: one of {', '.join(ROBOTS)}, or a .urdf file")
        unused = [flag for flag, value in (("--noise", args.noise), ("--spacing", args.spacing)) if value is not None]
        if unused:
            raise InputError(f"{' and '.join(unused)}: synth arm only; a robot keeps its URDF's units (metres) "
                             "and has exact volumes")  # fmt: skip
        scene = make_robot(args.name, frames=args.frames, grid=args.grid, amplitude=args.amplitude, seed=args.seed,
                           staggered=args.staggered)  # fmt: skip
    else:
        if args.staggered:
            raise InputError("--staggered: synth robot only; the arm's joints follow the paper's motion")
        if args.name:
            from ..scenes.robots import ROBOTS

            robot = args.name in ROBOTS or args.name.lower().endswith(".urdf")
            hint = f"for a robot: synth robot {args.name}" if robot else f"robots: {', '.join(ROBOTS)}"
            raise InputError(f"synth arm takes no name (got {args.name!r}); {hint}")
        scene = make_arm(frames=args.frames, grid=args.grid, amplitude=args.amplitude, noise=args.noise or 0.0,
                         spacing=1.0 if args.spacing is None else args.spacing, seed=args.seed)  # fmt: skip
    arrays = scene.arrays()
    what = "volumes"
    if args.cameras:
        cams = arm_cameras(scene, args.cameras, image_size)
        bounds, resolution = grid_box(tuple(scene.labels.shape), scene.spacing, scene.origin)
        masks = render_silhouettes(scene.volumes, scene.spacing, scene.origin, cams)
        arrays.update(masks=masks.numpy(), K=cams.K.numpy(), Rt=cams.Rt.numpy(), bounds=bounds.numpy(),
                      resolution=resolution.numpy())  # fmt: skip
        what = f"volumes and silhouettes from {args.cameras} cameras"
    if args.silhouettes is not None:
        fmt = args.camera_format or "json"
        save_silhouette_folder(args.silhouettes, masks, cams, bounds, resolution, camera_format=fmt)
        print(f"wrote {args.silhouettes}: the silhouettes of {args.cameras} cameras, camera file {fmt}")
    out = save_npz_atomic(args.out, arrays)
    name = f"{args.name} tree" if args.kind == "tree" else args.name or "arm"
    print(f"wrote {out}: {name} {what}, {args.frames} frames of {args.grid}^3, "
          f"{len(scene.part_names)} parts: {', '.join(scene.part_names)}")  # fmt: skip
    return 0
