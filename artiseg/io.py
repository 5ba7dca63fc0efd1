"""Atomic file writes: a result is either written whole or not at all."""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["atomic_write", "check_output_file", "save_npz_atomic", "current_umask"]


def current_umask() -> int:
    """The process's file-creation mask (reading it means setting it, so it is set back at once)."""
    umask = os.umask(0)
    os.umask(umask)
    return umask


def check_output_file(path: str | Path) -> Path:
    """Check, before any work, that a file can be written at ``path``: no folder in its place, and its folder is a
    folder (made if missing, as ``mkdir -p``) that this process may write in. Raises ``OSError`` naming ``path``
    or the part of it that is in the way."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "a folder is in the way of the output file", str(path))
    _make_folder(path.parent, path)
    try:  # the one sure test of a folder's permissions, mount options and file system: write a file there
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=path.parent)
    except OSError as err:
        raise type(err)(err.errno, f"cannot write in the output's folder ({err.strerror})", str(path)) from None
    os.close(fd)
    os.unlink(probe)
    return path


def _make_folder(folder: Path, target: Path) -> None:
    for above in [folder, *folder.parents]:  # the nearest existing ancestor must be a folder
        if above.exists():
            if not above.is_dir():
                raise NotADirectoryError(
                    errno.ENOTDIR, f"{above} is a file, not a folder, so it cannot hold", str(target)
                )
            break
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:  # name the output, not the folder mkdir tripped on
        raise type(err)(err.errno, f"cannot make the output's folder {folder} ({err.strerror})", str(target)) from None


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; on success it replaces ``path`` in one step.

    If the block raises (or the process dies), ``path`` is untouched and the temporary file is removed. A missing
    folder is made; errors name ``path``, not the temporary file.
    """
    path = check_output_file(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    except OSError as err:
        raise type(err)(err.errno, f"cannot write beside the output ({err.strerror})", str(path)) from None
    os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp makes 0600; a result should get the usual permissions
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        try:
            os.replace(tmp, path)
        except OSError as err:
            raise type(err)(err.errno, f"cannot put the output in place ({err.strerror})", str(path)) from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def save_npz_atomic(path: str | Path, arrays: Mapping[str, Any], *, compress: bool = True) -> Path:
    """Write ``arrays`` to an ``.npz`` file atomically and return its path."""
    path = Path(path)
    with atomic_write(path) as fh:
        (np.savez_compressed if compress else np.savez)(fh, **{k: np.asarray(v) for k, v in arrays.items()})
    return path
