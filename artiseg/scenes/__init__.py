"""Test scenes with ground truth: the paper's arm (:mod:`~artiseg.scenes.arm`), robots from URDF files
(:mod:`~artiseg.scenes.robots`, optional extra ``artiseg[scenes]``), procedural trees of many links
(:mod:`~artiseg.scenes.trees`), and any of them as mesh or point-cloud sequences (:mod:`~artiseg.scenes.surfaces`)."""

from __future__ import annotations

from . import arm, robots, surfaces, trees
from .arm import *  # noqa: F403
from .robots import *  # noqa: F403
from .surfaces import *  # noqa: F403
from .trees import *  # noqa: F403

__all__ = [*arm.__all__, *robots.__all__, *surfaces.__all__, *trees.__all__]
