"""The kinematic structure of a fit (:mod:`~artiseg.kinematics.tree`) and the kinematic model refitted to
the volumes (:mod:`~artiseg.kinematics.articulate`)."""

from __future__ import annotations

from .articulate import ArticulatedFit, fit_articulated
from .tree import (
    Joint,
    JointType,
    KinematicTree,
    PosedModel,
    check_tree_options,
    contacts,
    default_root,
    fit_joint,
    kinematic_tree,
    pose_parts,
    relative_motion,
    repose,
)

__all__ = [
    "JointType",
    "Joint",
    "KinematicTree",
    "contacts",
    "relative_motion",
    "fit_joint",
    "check_tree_options",
    "default_root",
    "kinematic_tree",
    "pose_parts",
    "PosedModel",
    "repose",
    "ArticulatedFit",
    "fit_articulated",
]
