"""Visual hulls: volumes carved from calibrated silhouettes, and the silhouette files they come from.

- :mod:`~artiseg.hull.cameras`: OpenCV cameras and projection;
- :mod:`~artiseg.hull.carving`: the carve (volume intersection);
- :mod:`~artiseg.hull.camera_files`: the camera files of a folder (``cameras.json``, COLMAP text, NeRF
  ``transforms.json``) and their axis conventions;
- :mod:`~artiseg.hull.silhouettes`: silhouette files (an ``.npz``, or a folder of masks with a camera file);
- :mod:`~artiseg.hull.voxelize`: occupancy volumes from mesh and point-cloud sequences;
- :mod:`~artiseg.hull.rigs`: synthetic camera rings and silhouettes rendered from volumes (the carved scenes);
- :mod:`~artiseg.hull.refine`: frame 0's shape refined by the silhouettes of every frame (after a fit).
"""

from __future__ import annotations

from ..config.carve import CarveOptions, OutsideImage, Unseen
from ..config.voxelize import VoxelizeOptions
from .camera_files import CameraFormat, read_camera_file, write_camera_file
from .cameras import Cameras, grid_box, project, project_points
from .carving import carve
from .refine import refine_result, refine_shape, silhouette_distance
from .rigs import arm_cameras, camera_ring, carve_synthetic, render_silhouettes
from .silhouettes import is_silhouettes, load_sequence, load_silhouettes, save_silhouette_folder
from .voxelize import voxelize, voxelize_files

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
    "CameraFormat",
    "read_camera_file",
    "write_camera_file",
    "save_silhouette_folder",
    "VoxelizeOptions",
    "voxelize",
    "voxelize_files",
]
