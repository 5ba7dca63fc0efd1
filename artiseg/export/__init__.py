"""What a fit becomes for other tools: part meshes, pictures, the motion as CSV, glTF and URDF."""

from __future__ import annotations

from .figures import (
    PALETTE,
    joint_plot,
    motion_gif,
    part_colours,
    projection,
    save_png,
    segmentation_figure,
)
from .formats import (
    ball_euler,
    ball_euler_path,
    joint_range,
    joint_units,
    joint_values,
    motion_table,
    write_glb,
    write_motion_csv,
    write_motion_npz,
    write_urdf,
)
from .meshes import decimate, part_meshes, save_meshes

__all__ = [
    "decimate",
    "part_meshes",
    "save_meshes",
    "PALETTE",
    "part_colours",
    "projection",
    "segmentation_figure",
    "joint_plot",
    "motion_gif",
    "save_png",
    "motion_table",
    "write_motion_csv",
    "write_motion_npz",
    "write_glb",
    "joint_values",
    "joint_range",
    "joint_units",
    "write_urdf",
    "ball_euler",
    "ball_euler_path",
]
