"""Visual hulls: volumes carved from calibrated silhouettes, and the silhouette files they come from."""

from __future__ import annotations

from .carving import (
    Cameras,
    CarveOptions,
    OutsideImage,
    Unseen,
    arm_cameras,
    camera_ring,
    carve,
    carve_synthetic,
    grid_box,
    load_silhouettes,
    project,
    render_silhouettes,
)

__all__ = [
    "Cameras",
    "Unseen",
    "OutsideImage",
    "CarveOptions",
    "camera_ring",
    "project",
    "render_silhouettes",
    "carve",
    "grid_box",
    "load_silhouettes",
    "arm_cameras",
    "carve_synthetic",
]
