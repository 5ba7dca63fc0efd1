"""Test scenes with ground truth: the paper's arm (:mod:`~artiseg.scenes.arm`) and robots from URDF files
(:mod:`~artiseg.scenes.robots`, optional extra ``artiseg[scenes]``)."""

from __future__ import annotations

from .arm import ARM_PARTS, SyntheticSequence, TrueJoint, check_scene_size, make_arm
from .robots import ROBOTS, load_robot, make_robot, rigid_groups

__all__ = [
    "TrueJoint",
    "SyntheticSequence",
    "make_arm",
    "check_scene_size",
    "ARM_PARTS",
    "ROBOTS",
    "load_robot",
    "rigid_groups",
    "make_robot",
]
