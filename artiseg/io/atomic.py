"""Atomic file writes: a result is either written whole or not at all."""

from __future__ import annotations

import contextlib
import errno
import os
import signal
import tempfile
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["atomic_write", "check_output_file", "save_npz_atomic", "current_umask", "signals_held"]


def current_umask() -> int:
    """The process's file-creation mask (reading it means setting it, so it is set back at once)."""
    umask = os.umask(0)
    os.umask(umask)
    return umask


_HELD = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """Hold off SIGINT, SIGTERM and SIGHUP while a temporary file is made and its name recorded: a signal that comes
    in between (whose handler raises, as Ctrl-C's and the command line's SIGTERM handler do) would leave a file
    nobody knows to remove. A signal that arrives is kept and its handler run as the block ends.

    Python runs signal handlers in the main thread only, so elsewhere (and for signals whose action is the
    operating system's own, which no Python code can delay) this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    held = {}
    for signum in _HELD:
        handler = signal.getsignal(signum)
        if callable(handler):
            held[signum] = handler
            signal.signal(signum, lambda number, frame: pending.append(number))
    try:
        yield
    finally:
        for signum, handler in held.items():
            signal.signal(signum, handler)
        for signum in pending[:1]:  # the first raises, as it would have
            held[signum](signum, None)


def check_output_file(path: str | Path) -> Path:
    """Check, before any work, that a file can be written at ``path``, without making anything: no folder in its
    place, the nearest existing folder above it is a folder, and this process can write there (a probe file, made
    and removed: the one sure test of permissions, mount options and file system). Missing folders are made only
    when the file is written (:func:`atomic_write`). Raises ``OSError`` naming ``path`` or what is in its way."""
    path = Path(path)
    above = _nearest_folder(path)
    with signals_held():  # made and removed with no signal in between
        try:
            fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=above)
        except OSError as err:
            raise type(err)(err.errno, f"cannot write in the output's folder ({err.strerror})", str(path)) from None
        os.close(fd)
        os.unlink(probe)
    return path


def _nearest_folder(path: Path) -> Path:
    """The nearest existing folder above ``path``, checking that nothing is in the way of ``path``."""
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "a folder is in the way of the output file", str(path))
    above = next(p for p in [path.parent, *path.parent.parents] if p.exists() or p == p.parent)
    if not above.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, f"{above} is a file, not a folder, so it cannot hold", str(path))
    return above


def _make_folder(folder: Path, target: Path) -> None:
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
    path = Path(path)
    _nearest_folder(path)
    _make_folder(path.parent, path)
    tmp, fd = None, -1
    try:
        with signals_held():  # the file exists only once its name is known to the cleanup below
            try:
                fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
            except OSError as err:
                raise type(err)(err.errno, f"cannot write beside the output ({err.strerror})", str(path)) from None
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp makes 0600; a result should get the usual permissions
        with os.fdopen(fd, mode) as fh:
            fd = -1  # the file object closes it now
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        try:
            os.replace(tmp, path)
        except OSError as err:
            raise type(err)(err.errno, f"cannot put the output in place ({err.strerror})", str(path)) from None
    except BaseException:
        if fd >= 0:
            os.close(fd)
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        raise


def save_npz_atomic(path: str | Path, arrays: Mapping[str, Any], *, compress: bool = True) -> Path:
    """Write ``arrays`` to an ``.npz`` file atomically and return its path."""
    path = Path(path)
    with atomic_write(path) as fh:
        (np.savez_compressed if compress else np.savez)(fh, **{k: np.asarray(v) for k, v in arrays.items()})
    return path
