"""Visual hulls: volumes carved from calibrated silhouettes, and the silhouette files they come from.

- :mod:`~artiseg.hull.cameras`: OpenCV cameras and projection;
- :mod:`~artiseg.hull.carving`: the carve (volume intersection);
- :mod:`~artiseg.hull.silhouettes`: silhouette files (an ``.npz``, or a folder of masks with ``cameras.json``);
- :mod:`~artiseg.hull.rigs`: synthetic camera rings and silhouettes rendered from volumes (the carved scenes);
- :mod:`~artiseg.hull.refine`: frame 0's shape refined by the silhouettes of every frame (after a fit).
"""

from __future__ import annotations

from ..config.carve import CarveOptions, OutsideImage, Unseen
from .cameras import Cameras, grid_box, project, project_points
from .carving import carve
from .refine import refine_result, refine_shape, silhouette_distance
from .rigs import arm_cameras, camera_ring, carve_synthetic, render_silhouettes
from .silhouettes import is_silhouettes, load_sequence, load_silhouettes

__all__ = [
    "Cameras",
    "Unseen",
    "OutsideImage",
    "CarveOptions",
    "camera_ring",
    "project",
    "project_points",
    "refine_shape",
    "refine_result",
    "silhouette_distance",
    "render_silhouettes",
    "carve",
    "grid_box",
    "load_silhouettes",
    "is_silhouettes",
    "load_sequence",
    "arm_cameras",
    "carve_synthetic",
]
