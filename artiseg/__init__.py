"""artiseg: rigid parts and their motions from a time series of 3D volumes.

An implementation of Iiyama & Minoh, "Automatic Shape and Motion Acquisition for Articulated Objects": EM on
a Markov random field of part labels, with per-part rigid motions estimated from how the distance to the hull
surface moves. The modules follow the data flow:

``hull`` (silhouettes to volumes) -> ``grid`` (conventions) -> ``volumes`` / ``distance`` -> ``poses`` /
``warp`` -> ``likelihood`` + ``mrf`` -> ``estep`` -> ``mstep`` -> ``state`` / ``start`` (the starts) -> ``em``
(integration over frames) -> ``fit`` -> ``result``, ``metrics``, ``render``, ``meshes``, ``kinematics`` ->
``articulate``, ``export``.

Example:
    >>> import artiseg
    >>> arm = artiseg.make_arm(frames=9, grid=24)
    >>> result = artiseg.fit(arm.volumes, parts=3)
    >>> result.labels.shape
    torch.Size([24, 24, 24])
"""

from __future__ import annotations

__version__ = "0.1.0"

from .config import FitConfig, config_from_dict, load_config
from .errors import ArtisegError, ConfigError, InputError, ResultFileError
from .fit import ArticulatedSegmenter, fit
from .metrics import SegmentationScores, evaluate
from .result import FitResult, FrameDiagnostics
from .synthetic import SyntheticSequence, make_arm
from .volumes import VolumeSequence, load_volumes, save_volumes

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
