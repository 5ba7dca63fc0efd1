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

from . import _legacy  # noqa: F401  (the finder of the old module names)
from .config import FitConfig, config_from_dict, load_config
from .core.fit import ArticulatedSegmenter, fit
from .core.result import FitResult, FrameDiagnostics
from .errors import ArtisegError, ConfigError, InputError, ResultFileError
from .io.volumes import VolumeSequence, load_volumes, save_volumes
from .metrics import SegmentationScores, evaluate
from .scenes.arm import SyntheticSequence, make_arm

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
