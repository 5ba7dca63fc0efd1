"""Options of every stage, as frozen dataclasses, and their TOML files (:mod:`artiseg.config.fit`).

The lowest layer but for checks and errors: the core, the hull carving and the exports all read their options
from here.
"""

from __future__ import annotations

from . import carve, export, fit, refine, voxelize
from .carve import *  # noqa: F403
from .export import *  # noqa: F403
from .fit import *  # noqa: F403
from .refine import *  # noqa: F403
from .voxelize import *  # noqa: F403

__all__ = [*fit.__all__, *carve.__all__, *export.__all__, *refine.__all__, *voxelize.__all__]
