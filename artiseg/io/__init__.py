"""Files: atomic writes and the readers of artiseg's own ``.npz`` formats."""

from __future__ import annotations

from .atomic import atomic_write, check_output_file, current_umask, save_npz_atomic
from .volumes import VolumeSequence, load_volumes, read_npz, save_volumes

__all__ = [
    "atomic_write",
    "check_output_file",
    "save_npz_atomic",
    "current_umask",
    "VolumeSequence",
    "load_volumes",
    "save_volumes",
    "read_npz",
]
