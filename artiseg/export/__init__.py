"""What a fit becomes for other tools: part meshes, pictures, the motion as CSV, glTF and URDF.

- :mod:`~artiseg.export.meshes`: one closed surface mesh per part;
- :mod:`~artiseg.export.figures`: pictures (segmentation, joint values, an animated GIF);
- :mod:`~artiseg.export.motion`: poses and joint values as tables;
- :mod:`~artiseg.export.gltf`: an animated glTF scene; :mod:`~artiseg.export.urdf`: a URDF of the kinematic tree.
"""

from __future__ import annotations

from . import figures, gltf, meshes, model, motion, urdf
from .figures import *  # noqa: F403
from .gltf import *  # noqa: F403
from .meshes import *  # noqa: F403
from .model import *  # noqa: F403
from .motion import *  # noqa: F403
from .urdf import *  # noqa: F403

__all__ = [*meshes.__all__, *figures.__all__, *motion.__all__, *gltf.__all__, *urdf.__all__, *model.__all__]
