"""Files: the guarded readers every file goes through (:mod:`~artiseg.io.readers`), atomic writes
(:mod:`~artiseg.io.atomic`), folders written whole (:mod:`~artiseg.io.staging`), volume files
(:mod:`~artiseg.io.volumes`) and mesh or point-cloud sequences (:mod:`~artiseg.io.surfaces`)."""

from __future__ import annotations

from . import atomic, readers, staging, surfaces, volumes
from .atomic import *  # noqa: F403
from .readers import *  # noqa: F403
from .staging import *  # noqa: F403
from .surfaces import *  # noqa: F403
from .volumes import *  # noqa: F403

__all__ = [*atomic.__all__, *readers.__all__, *staging.__all__, *surfaces.__all__, *volumes.__all__]
