"""The kinematic structure of a fit: the joint models between two parts (:mod:`~artiseg.kinematics.joints`), the
tree they form and forward kinematics on it (:mod:`~artiseg.kinematics.tree`), and that tree's own model refitted
to the volumes (:mod:`~artiseg.kinematics.articulate`)."""

from __future__ import annotations

from . import articulate, joints, tree
from .articulate import *  # noqa: F403
from .joints import *  # noqa: F403
from .tree import *  # noqa: F403

__all__ = [*joints.__all__, *tree.__all__, *articulate.__all__]
