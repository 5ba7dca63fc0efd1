"""Options of carving visual hulls from silhouettes (:func:`artiseg.hull.carve`).

They live below the library's stages because a fit's result records them (:attr:`artiseg.FitResult.carve`), so
that ``artiseg export --refine`` can carve its silhouettes again the same way.
"""

from __future__ import annotations

import dataclasses
import enum

from ..errors import InputError
from ..scalars import whole_number

__all__ = ["Unseen", "OutsideImage", "CarveOptions", "MAX_SUBSAMPLES"]


class Unseen(str, enum.Enum):
    """What becomes of a voxel that no camera sees."""

    CARVE = "carve"  #: removed (nothing vouches for it)
    KEEP = "keep"  #: kept (nothing rules it out)


class OutsideImage(str, enum.Enum):
    """How a camera votes on a voxel that projects outside its image (or behind it)."""

    IGNORE = "ignore"  #: it does not vote
    CARVE = "carve"  #: it votes to remove the voxel


MAX_SUBSAMPLES = 16  # 4096 points a voxel: finer than any silhouette at a sensible grid


@dataclasses.dataclass(frozen=True)
class CarveOptions:
    """Options of :func:`carve`.

    Attributes:
        unseen: voxels that no camera sees are carved (default) or kept.
        outside_image: a camera whose image a voxel falls outside of ignores it (default) or carves it.
        tolerance: a voxel stays if at most this many of the cameras that see it put it outside their silhouette
            (noisy silhouettes).
        subsamples: s >= 1: each voxel is tested at s^3 sub-points and kept if any stays (thin parts).
    """

    unseen: Unseen = Unseen.CARVE
    outside_image: OutsideImage = OutsideImage.IGNORE
    tolerance: int = 0
    subsamples: int = 1

    def __post_init__(self) -> None:
        for name, kind in (("unseen", Unseen), ("outside_image", OutsideImage)):
            value = getattr(self, name)
            try:
                object.__setattr__(self, name, kind(value))
            except ValueError:
                valid = ", ".join(repr(m.value) for m in kind)
                raise InputError(f"{name}={value!r} is not valid; choose one of {valid}") from None
        for name, low, high, unit in (("tolerance", 0, None, "cameras"), ("subsamples", 1, MAX_SUBSAMPLES,
                                                                          "points per voxel edge")):  # fmt: skip
            value = whole_number(getattr(self, name))
            if value is None or value < low or (high is not None and value > high):
                most = f" and at most {high} ({high}^3 points a voxel)" if high is not None else ""
                raise InputError(f"{name} must be a whole number of {unit} >= {low}{most}, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)

    def as_dict(self) -> dict[str, object]:
        """The options as plain values (enums as their strings): ``CarveOptions(**o.as_dict()) == o``."""
        return {f.name: getattr(self, f.name).value if isinstance(getattr(self, f.name), enum.Enum)
                else getattr(self, f.name) for f in dataclasses.fields(self)}  # fmt: skip
