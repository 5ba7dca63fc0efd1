"""``artiseg voxelize``: occupancy volumes from a mesh or point-cloud sequence."""

from __future__ import annotations

import argparse

from ..config.voxelize import VoxelizeOptions
from ..errors import InputError
from .common import check_out, npz_path

_DEFAULTS = VoxelizeOptions()


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("voxelize", parents=[common], help="voxelise a mesh or point-cloud sequence onto one grid")
    p.add_argument("inputs", nargs="+", metavar="FOLDER|FILES", help="a folder of one mesh (.ply .obj .off .stl) or "
                   "point cloud (.ply without faces, .xyz, .npy (P, 3) or (P, 6)) a frame, in the order of the numbers "
                   "in their names; or the files in frame order")  # fmt: skip
    p.add_argument("--out", "-o", required=True, type=npz_path, help="volumes .npz (volumes, spacing, origin)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--grid", type=int, default=None,
                      help=f"voxels along the longest axis, padding included (default {_DEFAULTS.grid})")  # fmt: skip
    size.add_argument("--voxel-size", type=float, default=None, help="the voxels' edge, in the input's units")
    p.add_argument("--padding", type=int, default=None,
                   help=f"empty voxels around the frames' bounds (default {_DEFAULTS.padding})")  # fmt: skip
    p.add_argument("--like", metavar="VOLUMES.npz", help="voxelise onto this volume file's grid (its shape, spacing "
                   "and origin) instead of one fitted to the frames")  # fmt: skip
    p.add_argument("--closing", type=int, default=_DEFAULTS.closing, help="radius in voxels of the closing that "
                   f"seals holes in a point cloud's (or open mesh's) shell (default {_DEFAULTS.closing})")  # fmt: skip
    p.add_argument("--splat", type=float, default=_DEFAULTS.splat, help="radius of each point's shell, in median "
                   f"nearest-neighbour spacings, at least 1 voxel (default {_DEFAULTS.splat:g})")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..hull.voxelize import voxelize_files
    from ..io.volumes import load_volumes, save_volumes

    given = [flag for flag, value in (("--grid", args.grid), ("--voxel-size", args.voxel_size),
                                      ("--padding", args.padding)) if value is not None]  # fmt: skip
    if args.like and given:
        raise InputError(f"{', '.join(given)} and --like both choose the grid; give one of them")
    options = VoxelizeOptions(
        grid=_DEFAULTS.grid if args.grid is None else args.grid, voxel_size=args.voxel_size,
        padding=_DEFAULTS.padding if args.padding is None else args.padding, closing=args.closing, splat=args.splat,
    )  # fmt: skip
    check_out(args.out, *args.inputs, args.like)
    like = load_volumes(args.like) if args.like else None
    source = args.inputs[0] if len(args.inputs) == 1 else args.inputs
    seq = voxelize_files(source, options=options, grid_like=like, progress=not args.quiet)
    out = save_volumes(args.out, seq)
    print(f"wrote {out}: {seq.frames} frames of {'x'.join(map(str, seq.shape))} voxels, voxel "
          f"{seq.spacing[0].item():.6g}")  # fmt: skip
    return 0
