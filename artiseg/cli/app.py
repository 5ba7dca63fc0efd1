"""The ``artiseg`` command line: it parses, calls one library function per command, and prints.

Each command lives in a module of its own (:mod:`~artiseg.cli.fit`, ``synth``, ``carve``, ``voxelize``, ``evaluate``, ``export``,
``demo``) with ``register`` (its flags) and ``run`` (the call). :func:`main` maps what goes wrong to one line on
stderr: exit 2 for bad input, a file that cannot be read or written and running out of memory, 130 / 143 for an
interrupt or a SIGTERM (which unwinds like Ctrl-C, so that no half-written file is left).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import warnings
from collections.abc import Sequence
from typing import Any, NoReturn

from .. import __version__
from ..errors import ArtisegError
from . import carve, demo, evaluate, export, fit, synth, voxelize
from .common import Parser

__all__ = ["main", "build_parser"]

COMMANDS = (fit, synth, carve, voxelize, evaluate, export, demo)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="artiseg", description="Rigid parts and their motions from a time series of 3D volumes.")
    parser.add_argument("--version", action="version", version=f"artiseg {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="log more (-v info, -vv debug)")
    # -v after the command too (artiseg fit ... -v); SUPPRESS keeps a -v given before it
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "-v", "--verbose", action="count", default=argparse.SUPPRESS, help="log more (-v info, -vv debug)"
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for command in COMMANDS:
        command.register(sub, common)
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
    import torch

    text = str(err)
    cuda_oom = getattr(torch, "OutOfMemoryError", torch.cuda.OutOfMemoryError)  # torch.OutOfMemoryError: 2.5 on
    return (
        isinstance(err, (MemoryError, cuda_oom)) or "can't allocate memory" in text or ("out of memory" in text.lower())
    )
