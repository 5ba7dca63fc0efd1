"""Folders of outputs written whole or not at all: every file is made in a hidden staging folder on the target's
file system, then moved into place by renames only.

:func:`staged_folder` serves both ways the command line writes a folder:

- ``replace="all"`` (``artiseg export``): the folder's whole content becomes the new files. A new folder is the
  stage renamed (one step); an existing one has its old entries moved into a hidden folder, then the new ones moved
  in; if anything fails on the way, the new entries leave and the old ones come back. The old entries are deleted
  only once the new ones are all in place.
- ``replace="names"`` (``artiseg demo``): the new files replace those of the same names; anything else in the folder
  stays. A failure while making the files leaves the folder as it was (a rename failing half way, which a full disk
  cannot cause, would leave old and new files mixed).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from .atomic import current_umask, signals_held

__all__ = ["staged_folder"]

log = logging.getLogger("artiseg")


@contextlib.contextmanager
def staged_folder(out: str | Path, *, replace: str = "all", label: str = "stage") -> Iterator[Path]:
    """A hidden folder to write ``out``'s files into; they are published into ``out`` when the block ends without
    an exception, and the staging folder is removed however it ends.

    Args:
        out: the output folder (made if missing, with its parents).
        replace: ``"all"``: the new files become ``out``'s whole content; ``"names"``: they replace only the entries
            of the same names.
        label: names the staging folder inside an existing ``out`` (``.artiseg-<label>.XXXX``), for whoever finds
            one left by a killed process.

    Raises:
        ValueError: an unknown ``replace``.
        IsADirectoryError: (``"names"``) a folder stands where a new file goes; nothing is replaced.
    """
    if replace not in ("all", "names"):
        raise ValueError(f"replace must be 'all' or 'names', got {replace!r}")
    out = Path(out).resolve()
    stage = None
    try:
        if out.is_dir() or replace == "names":
            out.mkdir(parents=True, exist_ok=True)
            where, prefix = out, f".artiseg-{label}."  # inside: ``out`` may be a mount point or the working directory
        else:
            out.parent.mkdir(parents=True, exist_ok=True)
            where, prefix = out.parent, f".{out.name}."
        with signals_held():  # made and known to the cleanup below with no signal in between
            stage = Path(tempfile.mkdtemp(prefix=prefix, dir=where))
        yield stage
        if replace == "names":
            _replace_names(stage, out)
        else:
            _replace_all(stage, out)
    finally:
        if stage is not None:
            with signals_held():  # a signal waits until the cleanup is done
                shutil.rmtree(stage, ignore_errors=True)  # gone already when ``out`` was new


def _replace_names(stage: Path, out: Path) -> None:
    names = sorted(p.name for p in stage.iterdir())
    for name in names:
        if (out / name).is_dir():
            raise IsADirectoryError(errno.EISDIR, "a folder is in the way of the output file", str(out / name))
    for name in names:
        os.replace(stage / name, out / name)


def _replace_all(stage: Path, out: Path) -> None:
    if not out.exists():
        stage.chmod(0o777 & ~current_umask())  # mkdtemp makes it private
        os.replace(stage, out)
        return
    old = None
    moved: list[str] = []
    placed: list[str] = []
    try:
        with signals_held():
            old = Path(tempfile.mkdtemp(prefix=".artiseg-old.", dir=out))
        for entry in sorted(out.iterdir()):
            if entry not in (stage, old):
                with signals_held():  # a move is recorded with no signal in between, so that it can be undone
                    os.replace(entry, old / entry.name)
                    moved.append(entry.name)
        for entry in sorted(stage.iterdir()):
            with signals_held():
                os.replace(entry, out / entry.name)
                placed.append(entry.name)
    except BaseException:
        for name in placed:
            os.replace(out / name, stage / name)
        for name in moved:
            os.replace(old / name, out / name)
        if old is not None:
            old.rmdir()  # left in place, with whatever it still holds, if a step above failed
        raise
    try:
        with signals_held():  # the new content is in place: a signal now waits until the old is gone
            shutil.rmtree(old)
    except OSError as err:  # the new export is complete; only the old content could not all be deleted
        log.warning("the export is in place, but the old content moved to %s could not all be deleted (%s); "
                    "delete it by hand", old, err)  # fmt: skip
