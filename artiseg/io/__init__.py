"""Files: the guarded readers every file goes through (:mod:`~artiseg.io.readers`), atomic writes
(:mod:`~artiseg.io.atomic`), folders written whole (:mod:`~artiseg.io.staging`), volume files
(:mod:`~artiseg.io.volumes`) and mesh or point-cloud sequences (:mod:`~artiseg.io.surfaces`)."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from . import atomic, readers, staging, surfaces
from .atomic import *  # noqa: F403
from .readers import *  # noqa: F403
from .staging import *  # noqa: F403
from .surfaces import *  # noqa: F403

# Volume files need torch: imported on first use (PEP 562), so the readers and atomic writes load without it.
_VOLUMES = ("VolumeSequence", "load_volumes", "save_volumes")

if TYPE_CHECKING:
    from . import volumes  # noqa: F401
    from .volumes import VolumeSequence, load_volumes, save_volumes  # noqa: F401

__all__ = [*atomic.__all__, *readers.__all__, *staging.__all__, *surfaces.__all__, *_VOLUMES]


def __getattr__(name: str) -> Any:
    if name == "volumes" or name in _VOLUMES:
        module = importlib.import_module(".volumes", __name__)
        return module if name == "volumes" else getattr(module, name)
    raise AttributeError(f"module 'artiseg.io' has no attribute {name!r}")
