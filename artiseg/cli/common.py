"""What the commands share: the parser that fails in one line, output checks, and the options several take."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import NoReturn

from ..config.carve import CarveOptions, OutsideImage, Unseen
from ..config.fit import FitConfig, apply_overrides, load_config
from ..errors import InputError
from ..io.atomic import check_output_file

__all__ = [
    "Parser", "check_out", "npz_path", "folder_path", "fit_config", "add_fit_options", "add_carve_options",
    "carve_options", "given_carve_flags",
]  # fmt: skip

_CARVE_DEFAULTS = CarveOptions()


class Parser(argparse.ArgumentParser):
    """argparse with errors of one line and exit code 2 (argparse prints the usage too)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"artiseg: error: {message} (see {self.prog} --help)\n")  # the prefix of every error


def check_out(out: str, *inputs: str | None) -> None:
    """Before the work: the output file can be written, and it is none of the inputs (which it would replace)."""
    target = Path(out).resolve()
    for given in inputs:
        if given and Path(given).exists() and Path(given).resolve() == target:
            raise InputError(
                f"--out {out} is the input {given}: writing it would replace the input; choose another name"
            )
    check_output_file(out)


def npz_path(text: str) -> str:
    if Path(text).suffix.lower() != ".npz":
        raise argparse.ArgumentTypeError(f"{text!r}: the output is an .npz archive, so its name must end in .npz")
    return text


def folder_path(text: str) -> str:
    if not text.strip():  # "" resolves to the working directory, which --overwrite would empty
        raise argparse.ArgumentTypeError("the output folder is empty text; name a folder (an unset shell variable?)")
    return text


def fit_config(args: argparse.Namespace) -> FitConfig:
    """The options of a fit: ``--config`` (default: the defaults) with the ``--set`` items applied."""
    return apply_overrides(load_config(args.config) if args.config else FitConfig(), args.set)


def add_fit_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="TOML file of options (see configs/default.toml)")
    p.add_argument("--set", action="append", metavar="SECTION.OPTION=VALUE", help="override one option")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_carve_options(p: argparse.ArgumentParser) -> None:
    """The carving flags, their defaults :class:`~artiseg.config.carve.CarveOptions`'."""
    what = "; silhouette input only" if p.prog.endswith(" fit") else ""
    d = _CARVE_DEFAULTS
    p.add_argument("--tolerance", type=int, default=d.tolerance,
                   help=f"cameras that may disagree, for noisy silhouettes (default {d.tolerance}{what})")  # fmt: skip
    p.add_argument("--unseen", default=d.unseen.value, choices=[m.value for m in Unseen],
                   help=f"voxels no camera sees (default {d.unseen.value}{what})")  # fmt: skip
    p.add_argument("--outside-image", default=d.outside_image.value, choices=[m.value for m in OutsideImage],
                   help=f"how a camera votes on voxels outside its image (default {d.outside_image.value}{what})")  # fmt: skip
    p.add_argument("--subsamples", type=int, default=d.subsamples,
                   help=f"test s^3 points per voxel, for thin parts (default {d.subsamples}{what})")  # fmt: skip


def carve_options(args: argparse.Namespace) -> CarveOptions:
    """The carving flags as options, checked under the flags' names."""
    if args.subsamples < 1:  # the flags' names, not CarveOptions' fields
        raise InputError(f"--subsamples must be >= 1 (points per voxel edge), got {args.subsamples}")
    if args.tolerance < 0:
        raise InputError(f"--tolerance must be >= 0 cameras that may disagree, got {args.tolerance}")
    return CarveOptions(unseen=args.unseen, outside_image=args.outside_image, tolerance=args.tolerance,
                        subsamples=args.subsamples)  # fmt: skip


def given_carve_flags(args: argparse.Namespace) -> list[str]:
    """The carving flags given other values than their defaults."""
    d = _CARVE_DEFAULTS
    return [flag for flag, value, default in (
        ("--tolerance", args.tolerance, d.tolerance), ("--unseen", args.unseen, d.unseen.value),
        ("--outside-image", args.outside_image, d.outside_image.value), ("--subsamples", args.subsamples, d.subsamples),
    ) if value != default]  # fmt: skip
