"""Synthetic camera rigs, and silhouettes rendered from volumes through them: the carved test scenes."""

from __future__ import annotations

import logging
import math

import torch
from torch import Tensor

from ..checks import whole_number
from ..core.grid import voxel_centres
from ..errors import InputError
from .cameras import Cameras, grid_box, project
from .carving import carve, subpoints

__all__ = ["camera_ring", "arm_cameras", "carve_synthetic", "render_silhouettes"]

log = logging.getLogger("artiseg")


def camera_ring(
    count: int, *, centre: Tensor, radius: float, image_size: tuple[int, int], focal: float, elevation: float = 20.0,
    up_axis: int = 0,
) -> Cameras:  # fmt: skip
    """``count`` cameras evenly on a ring around ``centre``, each looking at it, alternately above and below.

    Args:
        count: C.
        centre: ``(3,)`` world point the cameras look at.
        radius: distance of each camera from ``centre``.
        image_size: ``(H, W)``.
        focal: focal length in pixels.
        elevation: degrees above (even cameras) or below (odd) the ring's plane.
        up_axis: the world axis the ring turns about.
    """
    if count < 1:
        raise InputError(f"need at least one camera, got {count}")
    centre = torch.as_tensor(centre, dtype=torch.float64)
    h, w = image_size
    k = torch.tensor([[focal, 0.0, (w - 1) / 2], [0.0, focal, (h - 1) / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    a, b = [i for i in range(3) if i != up_axis]
    rts = []
    for c in range(count):
        phi = 2 * math.pi * c / count
        el = math.radians(elevation if c % 2 == 0 else -elevation)
        pos = centre.clone()
        pos[a] += radius * math.cos(phi) * math.cos(el)
        pos[b] += radius * math.sin(phi) * math.cos(el)
        pos[up_axis] += radius * math.sin(el)
        z = centre - pos
        z = z / z.norm()
        up = torch.zeros(3, dtype=torch.float64)
        up[up_axis] = 1.0
        x = torch.linalg.cross(z, up)
        x = x / x.norm()
        y = torch.linalg.cross(z, x)  # x right, y down, z forward
        rot = torch.stack([x, y, z])
        rts.append(torch.cat([rot, (-rot @ pos)[:, None]], dim=1))
    return Cameras(k.expand(count, 3, 3).clone(), torch.stack(rts), (int(h), int(w)))


def arm_cameras(sequence: object, count: int, image_size: int = 256) -> Cameras:
    """A ring of ``count`` cameras around a synthetic sequence's grid (square images of ``image_size`` pixels)
    that frames the whole grid, ring about array axis 2 (world z: the robots' up, the arm's length)."""
    checked = []
    for what, value, low in (("image_size", image_size, 8), ("the camera count", count, 1)):
        number = whole_number(value)
        if number is None or number < low:
            unit = " of pixels" if what == "image_size" else ""
            raise InputError(f"{what} must be a whole number{unit} >= {low}, got {value!r}")
        checked.append(number)
    image_size, count = checked
    shape = torch.tensor(sequence.labels.shape, dtype=torch.float64)  # type: ignore[attr-defined]
    spacing = sequence.spacing.double()  # type: ignore[attr-defined]
    centre = sequence.origin.double() + spacing * (shape - 1) / 2  # type: ignore[attr-defined]
    extent = float((shape * spacing).norm())
    radius = 2.0 * extent
    focal = 0.9 * image_size * radius / extent
    return camera_ring(count, centre=centre, radius=radius, image_size=(image_size, image_size), focal=focal, up_axis=2)


def carve_synthetic(sequence: object, count: int, image_size: int = 256) -> Tensor:
    """The visual hulls ``(T, D, H, W)`` of a synthetic sequence seen by :func:`arm_cameras`, carved on its own grid
    (so that its ground truth still applies)."""
    cams = arm_cameras(sequence, count, image_size)
    shape = tuple(sequence.labels.shape)  # type: ignore[attr-defined]
    spacing, origin = sequence.spacing, sequence.origin  # type: ignore[attr-defined]
    bounds, resolution = grid_box(shape, spacing, origin)
    masks = render_silhouettes(sequence.volumes, spacing, origin, cams)  # type: ignore[attr-defined]
    return carve(masks, cams, bounds, resolution).volumes


def render_silhouettes(
    volumes: Tensor, spacing: Tensor, origin: Tensor, cameras: Cameras, *, subsamples: int = 4
) -> Tensor:
    """Silhouettes ``(T, C, H, W)`` bool of occupancy volumes ``(T, D, H, W)``, by splatting sub-voxel points.

    With ``subsamples`` s, each occupied voxel is drawn as s^3 points; choose s so that a sub-voxel spans less
    than a pixel (no holes). Runs on the volumes' device; the silhouettes are returned there.
    """
    t = volumes.shape[0]
    h, w = cameras.image_size
    home = volumes.device
    dev = torch.device("cpu") if home.type == "mps" else home  # no float64 on mps: render on the CPU
    out = torch.zeros(t, cameras.count, h * w, dtype=torch.bool, device=dev)
    spacing, origin = spacing.double().to(dev), origin.double().to(dev)
    for f in range(t):
        pts, _ = voxel_centres(volumes[f].bool().to(dev), spacing, origin)
        sub = subpoints(pts, spacing, subsamples).reshape(-1, 3)
        row, col, vis = project(sub, cameras)
        for c in range(cameras.count):
            out[f, c, (row[c] * w + col[c])[vis[c]]] = True
    return out.reshape(t, cameras.count, h, w).to(home)
