"""``artiseg carve``: visual hulls carved from calibrated silhouettes."""

from __future__ import annotations

import argparse

from .common import add_carve_options, carve_options, check_out, npz_path


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("carve", parents=[common], help="carve visual hulls from calibrated silhouettes")
    p.add_argument("silhouettes", help=".npz with masks, K, Rt, bounds, resolution; or a folder with cameras.json")
    p.add_argument("--out", "-o", required=True, type=npz_path, help="volumes .npz")
    add_carve_options(p)
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda: where the carving runs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from ..checks import check_device
    from ..hull import carve, load_silhouettes
    from ..io.volumes import save_volumes

    device = check_device(args.device, "--device")
    check_out(args.out, args.silhouettes)
    masks, cameras, bounds, resolution = load_silhouettes(args.silhouettes)
    seq = carve(masks.to(device), cameras, bounds, resolution, options=carve_options(args), progress=not args.quiet)
    out = save_volumes(args.out, seq)
    print(f"wrote {out}: {seq.frames} visual hulls of {'x'.join(map(str, seq.shape))} voxels")
    return 0
