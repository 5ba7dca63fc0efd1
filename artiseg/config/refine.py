"""Options of the visual-hull refinement across time (:func:`artiseg.hull.refine_shape`).

They live with the other options because a result records them (:attr:`artiseg.FitResult.refinement`), so that
a reader knows how its refined shape was made. Lengths are in voxels (multiples of the smallest spacing); the equations are in :mod:`artiseg.hull.refine`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

from ..errors import ConfigError, InputError

__all__ = ["RefineOptions", "refine_options"]


@dataclasses.dataclass(frozen=True)
class RefineOptions:
    r"""Options of :func:`~artiseg.hull.refine_shape` (the equations are in :mod:`artiseg.hull.refine`).

    Attributes:
        threshold: a voxel is phantom when its score, the mean over frames of how far (voxels) its moved centre
            lies outside the silhouettes, clipped to ``[-inside_clip, clip]``, exceeds this (in that range).
            At the default 0 a voxel is phantom when it lies outside on average.
        clip: voxels; the most that one frame lying outside can add to the score (``clip / T`` of it), so one
            frame of a bad pose or a damaged mask cannot carve away a true voxel seen inside in the others.
        inside_clip: voxels; the most that one frame lying inside can take from it. Smaller than ``clip``: inside
            a silhouette is weak evidence (any voxel in front of or behind the object is), outside is strong.
        footprint: voxels by which a true voxel's centre lies inside the silhouettes at least: 0 (default) for
            silhouettes of a continuous object, whose voxels are those with the centre inside; up to 0.5 where
            the silhouettes are drawn from whole voxels (``artiseg synth --cameras`` and the benchmark's scenes
            splat every voxel's cube): there ``footprint=0.3, threshold=0.05`` keeps 0.98 of the object
            (README). Above 0 on silhouettes of a continuous object it carves true surface voxels.
        pose_margin: voxels of pose error forgiven in every frame: a moved centre this far outside counts as on
            the boundary.
        sigma_margin: multiples of the fit's per-frame, per-part noise level ``sigma`` (the distance residual of
            the part, :attr:`~artiseg.FitResult.diagnostics`) forgiven on top of ``pose_margin``; 0: none.
    """

    threshold: float = 0.0
    clip: float = 1.0
    inside_clip: float = 0.25
    footprint: float = 0.0
    pose_margin: float = 0.0
    sigma_margin: float = 0.0

    def __post_init__(self) -> None:
        for name in ("threshold", "clip", "inside_clip", "footprint", "pose_margin", "sigma_margin"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise InputError(f"refine option {name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.clip <= 0:
            raise InputError(f"refine option clip must be > 0 voxels, got {self.clip!r}")
        if self.inside_clip <= 0:
            raise InputError(f"refine option inside_clip must be > 0 voxels, got {self.inside_clip!r}")
        if not -self.inside_clip < self.threshold < self.clip:
            raise InputError(f"refine option threshold must lie in (-inside_clip, clip) = ({-self.inside_clip:g}, {self.clip:g}) "
                             f"voxels, where a score can fall on both sides of it, got {self.threshold!r}")  # fmt: skip
        for name in ("footprint", "pose_margin", "sigma_margin"):
            if getattr(self, name) < 0:
                raise InputError(f"refine option {name} must be >= 0, got {getattr(self, name)!r}")

    def as_dict(self) -> dict[str, float]:
        """The options as plain values: ``RefineOptions(**o.as_dict()) == o``."""
        return dataclasses.asdict(self)


def refine_options(data: RefineOptions | Mapping[str, Any] | None) -> RefineOptions:
    """``data`` as :class:`RefineOptions`: the options, a mapping of their fields (an unknown name is refused with
    the valid ones), or None (the defaults)."""
    if data is None:
        return RefineOptions()
    if isinstance(data, RefineOptions):
        return data
    if not isinstance(data, Mapping):
        raise InputError(f"refine options must be a RefineOptions or a dict of its fields, got {type(data).__name__}")
    valid = [f.name for f in dataclasses.fields(RefineOptions)]
    unknown = sorted(str(k) for k in data if k not in valid)
    if unknown:
        raise ConfigError(f"unknown refine option(s) {', '.join(unknown)}; valid: {', '.join(valid)}")
    return RefineOptions(**data)
