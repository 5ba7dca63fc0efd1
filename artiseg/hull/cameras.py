"""Calibrated cameras and the projection of world points into their images.

Cameras follow OpenCV: ``K`` ``(C, 3, 3)`` intrinsics and ``Rt`` ``(C, 3, 4)`` world-to-camera extrinsics, so a
world point ``X`` (array-axis order, see :mod:`artiseg.core.grid`) lands in camera ``c`` at
``x = K_c (R_c X + t_c)``, pixel column ``u = x_0 / x_2`` and row ``v = x_1 / x_2`` (x right, y down, z forward);
pixel ``(row, col)`` covers ``[row - 0.5, row + 0.5) x [col - 0.5, col + 0.5)`` of the image plane.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import torch
from torch import Tensor

from ..checks import whole_number
from ..errors import InputError

log = logging.getLogger("artiseg")

__all__ = ["Cameras", "as_numbers", "project", "project_points", "grid_box"]


def as_numbers(value: object, name: str) -> Tensor:
    """``value`` as a float64 CPU tensor, refusing what is not real numbers (text, objects, complex, bool)."""
    try:
        x = value if isinstance(value, Tensor) else torch.as_tensor(np.asarray(value))
    except (TypeError, ValueError, RuntimeError):
        raise InputError(f"{name} must be an array of numbers, got {type(value).__name__} {value!r:.60}") from None
    if x.device.type == "meta":
        raise InputError(f"{name} is on the 'meta' device, which holds no values; pass CPU or CUDA tensors")
    if x.is_complex() or x.dtype == torch.bool:
        raise InputError(f"{name} must hold real numbers, got dtype {x.dtype}")
    return x.detach().cpu().double()


@dataclasses.dataclass(frozen=True)
class Cameras:
    """A calibrated camera set.

    Attributes:
        K: ``(C, 3, 3)`` intrinsics: focal lengths ``fx, fy > 0``, last row ``(0, 0, 1)``.
        Rt: ``(C, 3, 4)`` world-to-camera ``[R | t]``. An ``R`` within 2e-3 of a rotation (a calibration typed to
            3 decimals) is replaced by the nearest rotation; one farther off is refused.
        image_size: ``(H, W)`` pixels of every image.
        names: optional name of every camera, used in messages (a folder input's camera names).
    """

    K: Tensor
    Rt: Tensor
    image_size: tuple[int, int]
    names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        k, rt = as_numbers(self.K, "K"), as_numbers(self.Rt, "Rt")
        if k.ndim != 3 or k.shape[1:] != (3, 3):
            raise InputError(f"K must be (C, 3, 3) camera intrinsics, got shape {tuple(k.shape)}")
        if rt.ndim != 3 or rt.shape[1:] != (3, 4):
            raise InputError(f"Rt must be (C, 3, 4) world-to-camera extrinsics, got shape {tuple(rt.shape)}")
        if k.shape[0] != rt.shape[0]:
            raise InputError(
                f"{k.shape[0]} intrinsics (K) but {rt.shape[0]} extrinsics (Rt): give one of each per camera"
            )
        if k.shape[0] == 0:
            raise InputError("no cameras: K and Rt hold 0 cameras; carving needs at least one")
        names = None if self.names is None else tuple(str(n) for n in self.names)
        if names is not None and len(names) != k.shape[0]:
            raise InputError(f"{len(names)} camera names for {k.shape[0]} cameras")
        object.__setattr__(self, "names", names)
        for key, value in (("K", k), ("Rt", rt)):
            bad = torch.nonzero(~torch.isfinite(value).flatten(1).all(1)).flatten().tolist()
            if bad:
                raise InputError(f"{key} of {self.which(bad)} holds NaN or infinite values")
        bad = torch.nonzero((k[:, 2] - k.new_tensor([0.0, 0.0, 1.0])).abs().amax(-1) > 1e-9).flatten().tolist()
        if bad:
            raise InputError(f"K of {self.which(bad)} must end in the row (0, 0, 1), got {k[bad[0], 2].tolist()}; "
                             "divide K by K[2, 2] if it is scaled")  # fmt: skip
        bad = torch.nonzero((k[:, 0, 0] <= 0) | (k[:, 1, 1] <= 0)).flatten().tolist()
        if bad:
            fx, fy = float(k[bad[0], 0, 0]), float(k[bad[0], 1, 1])
            raise InputError(f"K of {self.which(bad)} has a focal length <= 0 (fx {fx:g}, fy {fy:g}), which mirrors or "
                             "flattens the image; OpenCV's K has fx, fy > 0 (x right, y down, z forward)")  # fmt: skip
        bad = torch.nonzero(torch.linalg.det(k).abs() < 1e-9).flatten().tolist()
        if bad:
            raise InputError(f"K of {self.which(bad)} is not invertible (determinant 0); check the focal lengths")
        rot = rt[:, :, :3]
        eye = torch.eye(3, dtype=torch.float64)
        off = (rot.transpose(-1, -2) @ rot - eye).abs().amax(dim=(-1, -2))
        bad = torch.nonzero((off > 2e-3) | (torch.linalg.det(rot) <= 0)).flatten().tolist()
        if bad:
            det = float(torch.linalg.det(rot[bad[0]]))
            raise InputError(
                f"R of {self.which(bad)} is not a rotation (|R^T R - I| up to {float(off[bad[0]]):.2g}, determinant "
                f"{det:.3g}; it must be orthonormal with determinant +1); check the calibration, or replace R by the "
                "nearest rotation, U V^T of its SVD, if it is only rounded"
            )
        u, _, vh = torch.linalg.svd(rot)
        rounded = (off > 1e-10)[:, None, None]  # the nearest rotation where R was rounded; exact ones kept as given
        rt = torch.cat([torch.where(rounded, u @ vh, rot), rt[:, :, 3:]], dim=2)
        size = self.image_size
        try:
            h, w = (whole_number(v) for v in size)  # type: ignore[union-attr]
        except (TypeError, ValueError):
            h = w = None
        if h is None or w is None or h < 1 or w < 1:
            raise InputError(f"image_size must be two whole numbers of pixels (H, W), got {size!r}")
        object.__setattr__(self, "K", k)
        object.__setattr__(self, "Rt", rt)
        object.__setattr__(self, "image_size", (h, w))

    @property
    def count(self) -> int:
        """C."""
        return int(self.K.shape[0])

    def which(self, index: list[int]) -> str:
        """The cameras ``index`` (0-based) in words, by name where they have names."""
        shown = ", ".join(repr(self.names[i]) if self.names else str(i) for i in index[:8])
        more = ", ..." if len(index) > 8 else ""
        return f"camera(s) {shown}{more}" + ("" if self.names else " (0-based, in the calibration's order)")


def project_points(points: Tensor, cameras: Cameras) -> tuple[Tensor, Tensor, Tensor]:
    """Project world points ``(N, 3)`` into every camera, without rounding to pixels (float64, on the points'
    device).

    Returns:
        ``row`` and ``col`` ``(C, N)`` continuous pixel coordinates (integers at pixel centres), and ``depth``
        ``(C, N)``: the third camera coordinate (> 0 in front of the camera; where it is not, row and col are
        meaningless).
    """
    k = cameras.K.to(points.device)
    rt = cameras.Rt.to(points.device)
    cam = torch.einsum("cij,nj->cni", rt[:, :, :3], points.double()) + rt[:, None, :, 3]
    pix = torch.einsum("cij,cnj->cni", k, cam)
    z = pix[..., 2]
    safe = torch.where(z.abs() > 1e-12, z, torch.ones_like(z))
    return pix[..., 1] / safe, pix[..., 0] / safe, z


def project(points: Tensor, cameras: Cameras) -> tuple[Tensor, Tensor, Tensor]:
    """Project world points ``(N, 3)`` into every camera.

    Returns:
        ``row`` and ``col`` ``(C, N)`` long pixel indices, and ``visible`` ``(C, N)`` bool (in front of the camera
        and inside its image).
    """
    row, col, z = project_points(points, cameras)
    col = torch.round(col)
    row = torch.round(row)
    h, w = cameras.image_size
    visible = (z > 1e-9) & (row >= 0) & (row < h) & (col >= 0) & (col < w)
    return row.clamp(0, h - 1).long(), col.clamp(0, w - 1).long(), visible


def grid_box(shape: tuple[int, int, int], spacing: Tensor, origin: Tensor) -> tuple[Tensor, Tensor]:
    """The ``bounds`` ``(2, 3)`` and ``resolution`` ``(3,)`` whose carve grid is the grid ``(shape, spacing, origin)``."""
    size = torch.tensor(shape, dtype=torch.float64)
    low = origin.double() - 0.5 * spacing.double()
    return torch.stack([low, low + size * spacing.double()]), size.long()
