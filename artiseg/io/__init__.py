"""Files: the guarded readers every file goes through (:mod:`~artiseg.io.readers`), atomic writes
(:mod:`~artiseg.io.atomic`), folders written whole (:mod:`~artiseg.io.staging`) and volume files
(:mod:`~artiseg.io.volumes`)."""

from __future__ import annotations

from . import atomic, readers, staging, volumes
from .atomic import *  # noqa: F403
from .readers import *  # noqa: F403
from .staging import *  # noqa: F403
from .volumes import *  # noqa: F403

__all__ = [*atomic.__all__, *readers.__all__, *staging.__all__, *volumes.__all__]
