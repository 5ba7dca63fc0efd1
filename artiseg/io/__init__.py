"""Files: the guarded readers every file goes through (:mod:`~artiseg.io.readers`), atomic writes
(:mod:`~artiseg.io.atomic`), folders written whole (:mod:`~artiseg.io.staging`) and volume files
(:mod:`~artiseg.io.volumes`)."""

from __future__ import annotations

from .atomic import atomic_write, check_output_file, current_umask, save_npz_atomic
from .readers import native, read_json, read_npy, read_npz, read_toml, reading
from .staging import staged_folder
from .volumes import VolumeSequence, load_volumes, save_volumes

__all__ = [
    "atomic_write",
    "check_output_file",
    "save_npz_atomic",
    "current_umask",
    "reading",
    "native",
    "read_npz",
    "read_npy",
    "read_toml",
    "read_json",
    "staged_folder",
    "VolumeSequence",
    "load_volumes",
    "save_volumes",
]
