"""artiseg: rigid parts and their motions from a time series of 3D volumes.

An implementation of Iiyama & Minoh, "Automatic Shape and Motion Acquisition for Articulated Objects": EM on
a Markov random field of part labels, with per-part rigid motions estimated from how the distance to the hull
surface moves. The subpackages follow the data flow. They are layers, lowest first;
each imports only those below it (``tests/test_layers.py`` holds them to it):

- ``errors``, ``checks``: exceptions, and the checks of public inputs, run once at the door;
- ``config``, ``io``: the options of every stage (frozen dataclasses, TOML files); atomic writes and file readers;
- ``core``: the method, knowing nothing of files, scenes or exports: grid conventions -> distance fields -> warps ->
  likelihood + MRF prior -> E-step -> M-step -> the EM engine, its starts and the integration over frames -> ``fit``
  -> ``FitResult``;
- ``hull``, ``metrics``, ``kinematics``: volumes carved from silhouettes; scores against ground truth; joints and
  kinematic trees;
- ``scenes``, ``export``: test scenes with ground truth; part meshes, pictures, CSV, glTF and URDF;
- ``cli``: the command line, which parses, calls one library function per command and prints.

Example:
    >>> import artiseg
    >>> arm = artiseg.make_arm(frames=9, grid=24)
    >>> result = artiseg.fit(arm.volumes, parts=3)
    >>> result.labels.shape
    torch.Size([24, 24, 24])
"""

from __future__ import annotations

__version__ = "0.1.0"

import importlib
from typing import TYPE_CHECKING, Any

from . import _legacy  # noqa: F401  (the finder of the old module names)
from .errors import ArtisegError, ConfigError, InputError, ResultFileError

# The names below are imported on first use (PEP 562), so that ``import artiseg`` -- and the command line's
# ``--help`` -- do not wait for torch. ``from artiseg import fit`` and ``artiseg.fit(...)`` work as before.
_LAZY = {  # name -> the module under artiseg that defines it
    "FitConfig": "config", "config_from_dict": "config", "load_config": "config",
    "ArticulatedSegmenter": "core.fit", "fit": "core.fit",
    "FitResult": "core.result", "FrameDiagnostics": "core.result",
    "VolumeSequence": "io.volumes", "load_volumes": "io.volumes", "save_volumes": "io.volumes",
    "SegmentationScores": "metrics", "evaluate": "metrics",
    "SyntheticSequence": "scenes.arm", "make_arm": "scenes.arm",
}  # fmt: skip
_SUBPACKAGES = ("checks", "scalars", "config", "io", "core", "hull", "metrics", "kinematics", "scenes", "export", "cli")

if TYPE_CHECKING:  # what type checkers and IDEs see
    from .config import FitConfig, config_from_dict, load_config
    from .core.fit import ArticulatedSegmenter, fit
    from .core.result import FitResult, FrameDiagnostics
    from .io.volumes import VolumeSequence, load_volumes, save_volumes
    from .metrics import SegmentationScores, evaluate
    from .scenes.arm import SyntheticSequence, make_arm


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value  # once: later lookups find it without this hook
        return value
    if name in _SUBPACKAGES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'artiseg' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY, *_SUBPACKAGES})


__all__ = [
    "__version__",
    "fit",
    "ArticulatedSegmenter",
    "FitConfig",
    "config_from_dict",
    "load_config",
    "FitResult",
    "FrameDiagnostics",
    "VolumeSequence",
    "load_volumes",
    "save_volumes",
    "make_arm",
    "SyntheticSequence",
    "evaluate",
    "SegmentationScores",
    "ArtisegError",
    "InputError",
    "ConfigError",
    "ResultFileError",
]
