"""Test scenes with ground truth: the paper's arm (:mod:`~artiseg.scenes.arm`) and robots from URDF files
(:mod:`~artiseg.scenes.robots`, optional extra ``artiseg[scenes]``)."""

from __future__ import annotations

from . import arm, robots
from .arm import *  # noqa: F403
from .robots import *  # noqa: F403

__all__ = [*arm.__all__, *robots.__all__]
