"""Volume sequences and their files.

A :class:`VolumeSequence` is a ``(T, D, H, W)`` tensor with ``spacing`` and ``origin`` (see
:mod:`artiseg.core.grid` for the conventions). Files:

``.npz``
    key ``volumes`` ``(T, D, H, W)`` (bool/uint8 occupancy or float distances), optional ``spacing`` (3,) and
    ``origin`` (3,). Other keys (e.g. ground truth ``gt_labels``, ``gt_poses``) are kept in ``extras``.
``.npy``
    a plain ``(T, D, H, W)`` stack; spacing 1 and origin 0.
"""

from __future__ import annotations

import dataclasses
import difflib
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..checks import check_vector3, check_volumes
from ..errors import InputError
from .atomic import save_npz_atomic
from .readers import read_npy, read_npz

__all__ = ["VolumeSequence", "load_volumes", "save_volumes"]


@dataclasses.dataclass(repr=False)
class VolumeSequence:
    """A time series of volumes on one grid.

    Attributes:
        volumes: ``(T, D, H, W)`` occupancy (bool) or distances (float, 0 outside).
        spacing: ``(3,)`` float64 voxel size, array-axis order.
        origin: ``(3,)`` float64 world point of voxel ``(0, 0, 0)``.
        extras: other arrays found in the file (ground truth, ...), as numpy arrays.
    """

    volumes: Tensor
    spacing: Tensor = dataclasses.field(default_factory=lambda: torch.ones(3, dtype=torch.float64))
    origin: Tensor = dataclasses.field(default_factory=lambda: torch.zeros(3, dtype=torch.float64))
    extras: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        self.volumes = check_volumes(self.volumes, frames=1)  # a fit asks for two
        self.spacing = check_vector3(self.spacing, "spacing", positive=True)
        self.origin = check_vector3(self.origin, "origin")

    def __repr__(self) -> str:  # a summary: the volumes themselves would print hundreds of lines
        extras = f", extras={sorted(self.extras)}" if self.extras else ""
        return (f"VolumeSequence(frames={self.frames}, grid={'x'.join(map(str, self.shape))}, "
                f"dtype={self.volumes.dtype}, device={self.volumes.device}, spacing={self.spacing.tolist()}, "
                f"origin={self.origin.tolist()}{extras})")  # fmt: skip

    @property
    def shape(self) -> tuple[int, int, int]:
        """The grid ``(D, H, W)``."""
        d, h, w = self.volumes.shape[1:]
        return int(d), int(h), int(w)

    @property
    def frames(self) -> int:
        """The number of frames T."""
        return int(self.volumes.shape[0])


def _require(arrays: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    if key in arrays:
        return arrays[key]
    close = difflib.get_close_matches(key, list(arrays), n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    found = ", ".join(sorted(arrays)) or "none"
    raise InputError(f"{path} has no key {key!r} (found: {found}){hint}")


def _volume_tensor(array: np.ndarray, path: Path) -> Tensor:
    """The volumes of a file as a tensor: bool, integer (unsigned ones widened: torch lacks most of them) or float."""
    if array.dtype.kind not in "biuf":
        raise InputError(f"{path}: 'volumes' must be a numeric or bool array, got dtype {array.dtype}")
    if array.dtype.kind == "u" and array.dtype.itemsize > 1:
        array = array.astype(np.int64)
    return torch.from_numpy(array if array.flags.c_contiguous else array.copy(order="C"))  # keeps a 0-d array 0-d


def load_volumes(path: str | Path) -> VolumeSequence:
    """Load a volume sequence from ``.npz`` (keys above) or ``.npy``."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        array = read_npy(path)
        return VolumeSequence(_volume_tensor(array, path))
    if path.suffix.lower() != ".npz":
        raise InputError(f"{path}: expected a .npz or .npy file, got suffix {path.suffix!r}")
    arrays = read_npz(path)
    volumes = _volume_tensor(_require(arrays, "volumes", path), path)
    spacing = arrays.get("spacing", np.ones(3))
    origin = arrays.get("origin", np.zeros(3))
    extras = {k: v for k, v in arrays.items() if k not in ("volumes", "spacing", "origin")}
    return VolumeSequence(volumes, spacing, origin, extras)


def save_volumes(path: str | Path, sequence: VolumeSequence) -> Path:
    """Write a volume sequence (and its extras) to ``.npz``, atomically."""
    arrays = {
        "volumes": sequence.volumes.detach().cpu().numpy(),
        "spacing": sequence.spacing.numpy(),
        "origin": sequence.origin.numpy(),
        **sequence.extras,
    }
    return save_npz_atomic(path, arrays)
