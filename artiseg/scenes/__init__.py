"""Test scenes with ground truth: the paper's arm (:mod:`~artiseg.scenes.arm`) and robots from URDF files
(:mod:`~artiseg.scenes.robots`, optional extra ``artiseg[scenes]``), and any of them as mesh or point-cloud
sequences (:mod:`~artiseg.scenes.surfaces`)."""

from __future__ import annotations

from . import arm, robots, surfaces
from .arm import *  # noqa: F403
from .robots import *  # noqa: F403
from .surfaces import *  # noqa: F403

__all__ = [*arm.__all__, *robots.__all__, *surfaces.__all__]
