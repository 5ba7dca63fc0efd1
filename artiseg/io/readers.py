"""The one way in for every file artiseg reads: ``.npz`` archives, ``.npy`` arrays, TOML, JSON and images.

Every reader goes through :func:`reading`, which turns any failure of the decoding libraries (zipfile, zlib,
numpy's header parser, tomllib, json, Pillow) into one :class:`~artiseg.errors.ResultFileError` naming the file and
what is wrong, so that a damaged file is refused in one line instead of a traceback. Arrays come back normalised
(:func:`native`): in the machine's byte order, so that big-endian files with valid data load; bool arrays whose bytes
are not 0 or 1 (a damaged file: numpy reads any byte as a bool) are refused.
"""

from __future__ import annotations

import contextlib
import json
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ArtisegError, ResultFileError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["reading", "native", "read_npz", "read_npy", "read_toml", "read_json"]


@contextlib.contextmanager
def reading(path: str | Path, what: str) -> Iterator[None]:
    """Inside, a failure to read ``path`` (``what`` it should be: "an .npz archive", "a camera file", ...)
    becomes a :class:`~artiseg.errors.ResultFileError` naming the file: a missing or unreadable file by its
    ``OSError``, anything the decoders raise (a damaged or foreign file) by its message. artiseg's own errors
    and running out of memory pass through."""
    try:
        yield
    except (ArtisegError, MemoryError):  # artiseg's own messages, and the command line's out-of-memory line
        raise
    except FileNotFoundError:
        raise ResultFileError(f"{path} does not exist or is not a file") from None
    except IsADirectoryError:
        raise ResultFileError(f"{path} is a folder, not {what}") from None
    except PermissionError:
        raise ResultFileError(f"{path} cannot be read (permission denied)") from None
    except Exception as err:  # the decoders' many exception types: the file is damaged or of another kind
        detail = str(err).strip().splitlines()[0][:200] if str(err).strip() else type(err).__name__
        raise ResultFileError(f"{path} is not {what} that can be read ({type(err).__name__}: {detail})") from None


def native(array: np.ndarray, path: str | Path, key: str | None = None) -> np.ndarray:
    """``array`` in the machine's byte order (a big-endian file's valid data load); refuses a bool array whose
    bytes are not all 0 or 1 (numpy takes any byte as a bool, so a damaged byte would pass as True)."""
    name = f"{path}: {key}" if key else str(path)
    if array.dtype.kind == "b" and array.size and bool((array.view(np.uint8) > 1).any()):
        raise ResultFileError(f"{name} holds bytes that are not booleans (0 or 1): the file is damaged")
    if array.dtype.byteorder not in ("=", "|") and array.dtype.byteorder != _NATIVE:
        array = array.astype(array.dtype.newbyteorder("="))
    return array


_NATIVE = "<" if sys.byteorder == "little" else ">"


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file, normalised (:func:`native`); refuses what is not a readable archive of
    arrays (a missing file, an ``.npy``, a damaged zip, an encrypted or unknown-compression member, pickled
    objects) with one error naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ResultFileError(f"{path} does not exist or is not a file")
    with reading(path, "an .npz archive"):
        if not zipfile.is_zipfile(path):
            with open(path, "rb") as fh:
                single = fh.read(6) == b"\x93NUMPY"
            what = "holds a single array (.npy)" if single else "is not an .npz archive (a zip of named arrays)"
            raise ResultFileError(f"{path} {what}; artiseg reads the named arrays of an .npz file")
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):  # an .npy whose last bytes happen to look like a zip's
            raise ResultFileError(f"{path} holds a single array (.npy); artiseg reads the named arrays of an .npz file")
        with data:
            _check_directory(path, len(data.zip.infolist()))
            # Every member read to its end, so its CRC-32 is checked: numpy reads an array's bytes and stops, and a
            # damaged deflate stream that still decodes to that many bytes would pass unseen.
            damaged = data.zip.testzip()
            if damaged is not None:
                raise ResultFileError(f"{path}: its member {damaged!r} is damaged (its CRC-32 does not match); the "
                                      "file is corrupt")  # fmt: skip
            arrays = {k: data[k] for k in data.files}
    return {k: native(v, path, k) for k, v in arrays.items()}


def _check_directory(path: Path, listed: int) -> None:
    """Refuse a zip whose central directory lists fewer members than its end record counts: a damaged member
    header (a name length, say) makes Python's zipfile stop early and silently drop the members after it."""
    with open(path, "rb") as fh:
        fh.seek(0, 2)
        size = fh.tell()
        fh.seek(max(size - (65535 + 22), 0))
        tail = fh.read()
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or len(tail) < at + 22:
        return  # zipfile found a directory where this does not: leave the archive to it (zip64 and the like)
    total = int.from_bytes(tail[at + 10 : at + 12], "little")
    if total != 0xFFFF and total != listed:  # 0xffff: a zip64 archive counts its members elsewhere
        raise ResultFileError(f"{path}: its zip directory lists {listed} members but its end record counts {total}; "
                              "the file is damaged")  # fmt: skip


def read_npy(path: str | Path) -> np.ndarray:
    """The array of an ``.npy`` file, normalised (:func:`native`)."""
    path = Path(path)
    if not path.is_file():
        raise ResultFileError(f"{path} does not exist or is not a file")
    with reading(path, "an .npy array"):
        with open(path, "rb") as fh:
            head = fh.read(4)
        if head == b"PK\x03\x04":  # a zip's first bytes (as np.load decides; is_zipfile scans the tail)
            raise ResultFileError(f"{path} is a zip archive (an .npz of named arrays), not an .npy array: name it .npz")
        array = np.load(path, allow_pickle=False)
        if not isinstance(array, np.ndarray):  # pragma: no cover - np.load gives an NpzFile only for zips
            raise ResultFileError(f"{path} is not an .npy array")
    return native(array, path)


def read_toml(path: str | Path, what: str = "a TOML file") -> dict[str, Any]:
    """The table of a TOML file (UTF-8); a syntax error is named with its line."""
    with reading(path, what), open(path, "rb") as fh:
        try:
            return tomllib.load(fh)
        except tomllib.TOMLDecodeError as err:
            raise ResultFileError(f"{path} is not valid TOML: {err}") from None


def read_json(path: str | Path, what: str = "a JSON file") -> Any:
    """The value of a JSON file (UTF-8)."""
    with reading(path, what):
        return json.loads(Path(path).read_bytes().decode("utf-8"))
