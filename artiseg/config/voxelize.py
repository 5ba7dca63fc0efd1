"""Options of voxelising mesh and point-cloud sequences (:func:`artiseg.hull.voxelize`)."""

from __future__ import annotations

import dataclasses

from ..errors import InputError
from ..scalars import check_number, whole_number

__all__ = ["VoxelizeOptions", "MAX_VOXEL_GRID"]

MAX_VOXEL_GRID = 2048  # voxels along the longest axis


@dataclasses.dataclass(frozen=True)
class VoxelizeOptions:
    """Options of :func:`~artiseg.hull.voxelize`.

    Attributes:
        grid: voxels along the longest axis of the common grid (padding included); the voxels are cubes.
        voxel_size: the voxels' edge in the input's world units; when given it decides the grid instead of ``grid``.
        padding: empty voxels around the union of every frame's bounds (on each side).
        splat: radius of each point's disc of the surface shell, in multiples of the cloud's median
            nearest-neighbour spacing (at least 1 voxel). Point clouds only.
        closing: radius in voxels of the morphological closing that seals gaps (scan holes, sparse points) in a
            point cloud's shell, and in the shell of a mesh that is not closed, before its inside is filled. A gap up
            to about twice this wide is closed; a concavity as narrow is filled too.
        max_extent_ratio: a frame whose extent is more than this many times the median frame's, or less than its
            inverse, is refused (other units, or a stray point).
    """

    grid: int = 96
    voxel_size: float | None = None
    padding: int = 2
    splat: float = 1.0
    closing: int = 2
    max_extent_ratio: float = 10.0

    def __post_init__(self) -> None:
        grid = whole_number(self.grid)
        if grid is None or not 8 <= grid <= MAX_VOXEL_GRID:
            raise InputError(f"grid must be a whole number of voxels from 8 to {MAX_VOXEL_GRID}, got {self.grid!r}")
        object.__setattr__(self, "grid", grid)
        if self.voxel_size is not None:
            object.__setattr__(
                self,
                "voxel_size",
                check_number(self.voxel_size, "voxel_size", low=0.0, strict=True, unit="world units"),
            )
        for name, high in (("padding", 64), ("closing", 16)):
            value = whole_number(getattr(self, name))
            if value is None or not 0 <= value <= high:
                raise InputError(
                    f"{name} must be a whole number of voxels from 0 to {high}, got {getattr(self, name)!r}"
                )
            object.__setattr__(self, name, value)
        splat = check_number(self.splat, "splat", low=0.0, strict=True, unit="nearest-neighbour spacings")
        if splat > 16:
            raise InputError(f"splat must be at most 16 nearest-neighbour spacings, got {self.splat!r}")
        object.__setattr__(self, "splat", splat)
        ratio = check_number(self.max_extent_ratio, "max_extent_ratio", low=1.0, strict=True)
        object.__setattr__(self, "max_extent_ratio", ratio)

    def as_dict(self) -> dict[str, object]:
        """The options as plain values: ``VoxelizeOptions(**o.as_dict()) == o``."""
        return dataclasses.asdict(self)
