"""What a fit becomes for other tools: part meshes, pictures, the motion as CSV, glTF and URDF.

- :mod:`~artiseg.export.meshes`: one closed surface mesh per part;
- :mod:`~artiseg.export.figures`: pictures (segmentation, joint values, an animated GIF);
- :mod:`~artiseg.export.motion`: poses and joint values as tables;
- :mod:`~artiseg.export.gltf`: an animated glTF scene; :mod:`~artiseg.export.urdf`: a URDF of the kinematic tree.
"""

from __future__ import annotations

from .figures import PALETTE, joint_plot, motion_gif, part_colours, projection, save_png, segmentation_figure
from .gltf import write_glb
from .meshes import decimate, part_meshes, save_meshes
from .motion import (
    ball_euler,
    ball_euler_path,
    joint_range,
    joint_units,
    joint_values,
    motion_table,
    write_motion_csv,
    write_motion_npz,
)
from .urdf import write_urdf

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
