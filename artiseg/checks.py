"""Checks of public inputs, run once at the door (never inside the EM loop).

Each check raises an :class:`~artiseg.errors.InputError` whose message says what was expected, what came,
and how to fix the call.
"""

from __future__ import annotations

import operator
import os
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from .errors import InputError, InputTypeError
from .scalars import SEED_LIMIT, check_number, check_seed, whole_number

__all__ = [
    "check_device", "machine_memory",
    "check_volumes", "check_vector3", "check_number", "check_parts", "check_initial", "check_poses", "check_rigid",
    "check_seed", "is_occupancy", "not_rotations", "whole_number", "SEED_LIMIT",
]  # fmt: skip


def is_occupancy(volumes: Tensor) -> bool:
    """True for occupancy input (bool or integer dtype), False for float distance fields."""
    return volumes.dtype == torch.bool or not (volumes.is_floating_point() or volumes.is_complex())


def check_volumes(volumes: object, *, frames: int = 2) -> Tensor:
    """Check a volume sequence ``(T, D, H, W)``: occupancy (bool/uint8) or non-negative float distances.

    Returns the input as a tensor. Raises :class:`InputError` for a wrong number of dimensions, fewer than
    ``frames`` frames (a fit needs two to see motion; a sequence of hulls may hold one), NaN/inf, negative
    distances, or a frame that is empty or completely full.
    """
    if isinstance(volumes, (list, tuple)):
        shapes = {tuple(getattr(v, "shape", ())) for v in volumes}
        if len(shapes) > 1:
            raise InputError(
                f"frames have different shapes {sorted(shapes)}; every frame must be the same (D, H, W) grid"
            )
        volumes = torch.stack([torch.as_tensor(_contiguous(v)) for v in volumes])
    if not isinstance(volumes, Tensor):
        try:
            volumes = torch.as_tensor(_contiguous(volumes))
        except (TypeError, ValueError, RuntimeError):
            raise InputTypeError(
                f"volumes must be a tensor or array (T, D, H, W), got {type(volumes).__name__}"
            ) from None
    if volumes.device.type == "meta":
        raise InputError("volumes are on the 'meta' device, which holds no values; pass a CPU or CUDA tensor")
    if volumes.dtype == torch.bfloat16:  # numpy, which computes the distances, has no bfloat16
        volumes = volumes.float()
    if volumes.ndim != 4:
        hint = " (a single volume: stack at least two frames)" if volumes.ndim == 3 else ""
        raise InputError(f"volumes must have 4 dimensions (T, D, H, W), got shape {tuple(volumes.shape)}{hint}")
    if volumes.shape[0] == 0:
        raise InputError("volumes hold no frames (T = 0)")
    if volumes.shape[0] < frames:
        raise InputError(f"need at least {frames} frames to see any motion, got T={volumes.shape[0]}")
    if min(volumes.shape[1:]) < 3:
        raise InputError(f"each frame must be at least 3 voxels along every axis, got {tuple(volumes.shape[1:])}")
    if volumes.is_complex():
        raise InputError("volumes must be real (occupancy or distances), got a complex tensor")
    if volumes.dtype in (torch.uint16, torch.uint32, torch.uint64):  # few torch ops take them; occupancy is 0/1
        volumes = volumes.to(torch.int64)  # a uint64 above 2^63 turns negative: refused below, as it should be
    if volumes.is_floating_point():
        finite = torch.isfinite(volumes)
        if not bool(finite.all()):
            bad = int((~finite).sum())
            raise InputError(f"volumes hold {bad} NaN or infinite values; replace them (0 = outside the object)")
        if bool((volumes < 0).any()):
            raise InputError(
                "float volumes are read as distances to the hull surface (0 outside) and must be >= 0, "
                f"but the minimum is {float(volumes.min()):.4g}; pass occupancy (bool) or clamp the distances"
            )
        occupied = volumes > 0
    elif volumes.dtype == torch.bool:  # 0 and 1 by its type: nothing to check or convert
        occupied = volumes
    else:
        if bool((volumes < 0).any()) or bool((volumes > 1).any()):
            raise InputError(
                "integer volumes are read as occupancy and must hold only 0 and 1; "
                "threshold them (volumes > level) or pass float distances"
            )
        occupied = volumes != 0
    # any/all, not a count: a sum of bool widens to int64 first, 3.4 GB for 200 frames at 128^3
    flat = occupied.flatten(1)
    empty = torch.nonzero(~flat.any(1)).flatten().tolist()
    if empty:
        raise InputError(f"frame(s) {_short(empty)} hold no object voxel; drop them or check the threshold")
    full = torch.nonzero(flat.all(1)).flatten().tolist()
    if full:
        raise InputError(
            f"frame(s) {_short(full)} are completely full, so there is no surface to measure distances from; "
            "pad the grid with empty voxels around the object"
        )
    return volumes


def _contiguous(value: object) -> object:
    """A numpy array torch can take (a flipped view has negative strides, which torch refuses)."""
    return np.ascontiguousarray(value) if isinstance(value, np.ndarray) else value


def _is_boolean(value: object) -> bool:
    """Whether ``value`` is a bool, or an array, tensor or sequence of them (True is 1 to torch, not a size)."""
    if isinstance(value, (bool, np.bool_)):
        return True
    if isinstance(value, (np.ndarray, Tensor)):
        return value.dtype in (np.bool_, torch.bool)
    if isinstance(value, (list, tuple)):
        return len(value) > 0 and all(isinstance(v, (bool, np.bool_)) for v in value)
    return False


def check_vector3(value: object, name: str, *, positive: bool = False) -> Tensor:
    """Check a ``(3,)`` vector of finite numbers (a scalar is repeated); a float64 CPU copy, detached (a caller's
    later in-place change, or its autograd graph, does not reach what holds it)."""
    if isinstance(value, np.ndarray) and value.dtype.byteorder not in ("=", "|"):
        value = value.astype(value.dtype.newbyteorder("="))  # torch reads only the machine's byte order
    if _is_boolean(value):
        raise InputTypeError(f"{name} must be 3 numbers, got booleans {value!r}")
    try:
        out = torch.as_tensor(value.detach() if isinstance(value, Tensor) else value, dtype=torch.float64).cpu().clone()
    except (TypeError, ValueError, RuntimeError):
        raise InputTypeError(f"{name} must be 3 numbers, got {value!r}") from None
    if out.ndim == 0:
        out = out.expand(3).clone()
    if out.shape != (3,):
        raise InputError(f"{name} must be 3 numbers (one per array axis), got shape {tuple(out.shape)}")
    if not bool(torch.isfinite(out).all()):
        raise InputError(f"{name} must be finite, got {out.tolist()}")
    if positive and not bool((out > 0).all()):
        raise InputError(f"{name} must be positive along every axis, got {out.tolist()}")
    return out


def machine_memory(device: torch.device | str = "cpu") -> int | None:
    """Bytes of memory a computation on ``device`` can have at most: the CUDA device's total, else this machine's
    physical memory (None where the system does not say)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return int(torch.cuda.mem_get_info(dev)[1])
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def check_device(device: object, what: str) -> torch.device:
    """A device that this machine has and torch can use (``cpu``, an existing ``cuda:N``, ``mps`` where usable);
    ``what`` names the option in messages. Refuses the ``meta`` device, which holds no data."""
    try:
        dev = torch.device(device)  # type: ignore[call-overload]
    except (RuntimeError, TypeError):
        raise InputTypeError(f"{what}: unknown device {device!r}; use cpu or cuda") from None
    if dev.type == "meta":
        raise InputError(f"{what}: the 'meta' device holds no data; use cpu or cuda")
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0 or (dev.index is not None and dev.index >= count):
            others = f" or cuda:0..cuda:{count - 1}" if count else ""
            raise InputError(f"{what}: {dev} was asked for, but this machine has {count} CUDA device(s) for torch; "
                             f"use cpu{others}")  # fmt: skip
    elif dev.type != "cpu":
        try:
            torch.empty(0, device=dev)
        except (RuntimeError, AssertionError):
            raise InputError(f"{what}: {dev} is not usable here; use cpu or cuda") from None
    return dev


def check_parts(parts: object, n_voxels: int | None = None, *, min_voxels: int = 8) -> int:
    """Check the number of parts R: an integer >= 1 that the object's ``n_voxels`` frame-0 voxels can hold (not
    checked when ``None``). Returns it as a Python int."""
    try:  # any integer: Python, numpy or a one-element integer tensor; not a bool
        if isinstance(parts, (bool, np.bool_)) or (isinstance(parts, Tensor) and parts.dtype == torch.bool):
            raise TypeError
        parts = operator.index(parts)  # type: ignore[call-overload]
    except (TypeError, ValueError, RuntimeError):
        raise InputTypeError(f"parts must be an integer >= 1, got {parts!r}") from None
    if parts < 1:
        raise InputError(f"parts must be >= 1, got {parts}")
    if n_voxels is not None and parts * min_voxels > n_voxels:
        raise InputError(
            f"{parts} parts need at least {parts * min_voxels} object voxels in frame 0 "
            f"({min_voxels} each), but it has {n_voxels}; use fewer parts or a finer grid"
        )
    return parts


def not_rotations(rot: Tensor, tol: float = 1e-4) -> Tensor:
    """``(...,)`` bool: which of the matrices ``(..., 3, 3)`` are not rotations (orthonormal within ``tol``,
    determinant +1)."""
    rot = rot.double()
    eye = torch.eye(3, dtype=torch.float64, device=rot.device)
    return ((rot.transpose(-1, -2) @ rot - eye).abs().amax(dim=(-1, -2)) > tol) | (torch.linalg.det(rot) <= 0)


def _short(items: Sequence[int]) -> str:
    return ", ".join(map(str, items[:8])) + (", ..." if len(items) > 8 else "")


def check_rigid(poses: Tensor, name: str, *, tol: float = 1e-4, row_tol: float = 0.0, error: type[Exception] = InputError,
                hint: str = "") -> None:  # fmt: skip
    """Refuse matrices ``(..., 4, 4)`` that are not finite rigid motions: a rotation block (orthonormal within
    ``tol``, determinant +1) and the last row ``(0, 0, 0, 1)`` within ``row_tol``. The message names the first bad
    index (``name[t, r]``) and ends in ``hint``; ``error`` is the exception raised."""
    poses = poses.double()
    if not bool(torch.isfinite(poses).all()):
        raise error(f"{name} holds NaN or infinite values{hint}")
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64, device=poses.device)
    for bad, what in ((not_rotations(poses[..., :3, :3], tol=tol), "its 3x3 block is not a rotation (orthonormal, "
                       "determinant +1)"), ((poses[..., 3, :] - bottom).abs().amax(-1) > row_tol, "its last row is not "
                       "(0, 0, 0, 1)")):  # fmt: skip
        if bool(bad.any()):
            index = ", ".join(str(int(i)) for i in torch.nonzero(bad)[0])
            raise error(f"{name}[{index}] is not a rigid motion: {what}{hint}")


def check_poses(
    poses: object, frames: int, parts: int, name: str, *, tol: float = 1e-4, row_tol: float = 0.0
) -> Tensor:
    """Check ``frame_from_ref`` poses ``(T, R, 4, 4)`` of ``frames`` frames and ``parts`` parts: finite rigid
    motions (:func:`check_rigid`'s ``tol`` and ``row_tol``), the identity in frame 0; returns them as float64 on
    the CPU."""
    poses = torch.as_tensor(poses).double().cpu()
    if tuple(poses.shape) != (frames, parts, 4, 4):
        raise InputError(f"{name} must be (T, R, 4, 4) = {(frames, parts, 4, 4)}, got {tuple(poses.shape)}")
    check_rigid(poses, name, tol=tol, row_tol=row_tol)
    if not torch.allclose(poses[0], torch.eye(4, dtype=torch.float64).expand(parts, 4, 4), atol=1e-6):
        raise InputError(f"{name}[0] must be the identity for every part: poses map frame 0 to frame t, so frame 0 "
                         "does not move; divide by frame 0 (poses @ inverse(poses[0])) if yours start elsewhere")  # fmt: skip
    return poses


def check_initial(
    labels: Tensor | None, poses: Tensor | None, occupied: Tensor, frames: int, parts: int
) -> tuple[Tensor | None, Tensor | None]:
    """Check a fit's start: labels ``(D, H, W)`` of 0..R on the grid of frame 0's object voxels ``occupied``
    (bool, ``(D, H, W)``), every part with some of them, and optional ``frame_from_ref`` poses ``(T, R, 4, 4)`` of
    the ``frames`` frames; returns the labels as long and the poses as float64, or ``(None, None)``."""
    shape = (frames, *occupied.shape)
    if labels is None:
        if poses is not None:
            raise InputError("init_poses needs init_labels: which voxels each pose moves")
        return None, None
    labels = torch.as_tensor(labels)
    if tuple(labels.shape) != tuple(shape[1:]):
        raise InputError(f"init_labels must be one label per voxel {tuple(shape[1:])}, got {tuple(labels.shape)}")
    if labels.is_floating_point() or labels.dtype == torch.bool:
        raise InputError(f"init_labels must be integers 0..{parts}, got {labels.dtype}")
    if int(labels.min()) < 0 or int(labels.max()) > parts:
        raise InputError(f"init_labels must lie in 0..{parts}, got {int(labels.min())}..{int(labels.max())}")
    counts = torch.bincount(labels.long().to(occupied.device)[occupied], minlength=parts + 1)
    empty = [i for i in range(1, parts + 1) if int(counts[i]) == 0]
    if empty:
        raise InputError(f"init_labels gives part(s) {empty} no voxel of frame 0's object; every part needs some")
    if poses is None:
        return labels.long(), None
    return labels.long(), check_poses(poses, shape[0], parts, "init_poses")
