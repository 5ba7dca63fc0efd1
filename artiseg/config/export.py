"""Options of the export (:func:`artiseg.export.export_model`, ``artiseg export``): the files written, the mesh
processing, the animation rate and the kinematic tree's choices (the joint types among them).

Here rather than beside the export so that the command line's parser reads the defaults without importing torch.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping

from ..errors import InputError, InputTypeError
from ..scalars import check_number, whole_number

__all__ = ["MESH_FORMATS", "MAX_SMOOTH", "MAX_FPS", "JointType", "ExportOptions"]


class JointType(str, enum.Enum):
    """How two touching parts are joined."""

    RIGID = "rigid"
    SLIDER = "slider"
    HINGE = "hinge"
    BALL = "ball"


MESH_FORMATS = ("ply", "obj", "glb", "stl")
MAX_SMOOTH = 1000  # Taubin iterations: far past any visible change, and seconds per part on a fine mesh
MAX_FPS = 1000.0


@dataclasses.dataclass(frozen=True)
class ExportOptions:
    """Options of :func:`export_model` (``artiseg export``'s flags).

    Attributes:
        mesh_formats: the mesh files written for every part, a subset of ``MESH_FORMATS``.
        smooth: Taubin smoothing iterations of the meshes, 0 to ``MAX_SMOOTH``.
        decimate: the fraction of each mesh's faces kept, in ``(0, 1]`` (1: none).
        fps: frames per second of the animations, in ``(0, MAX_FPS]``.
        tolerance: voxels by which a simpler joint may fit worse than the best one and still win (>= 0).
        root: the root part of the kinematic tree (None: the largest).
        joints: forced joint types, ``{child part: type}``.
        overwrite: an export into a folder that is not empty replaces its whole content.
        refined_shape: where the result holds a refined shape (:attr:`~artiseg.FitResult.refinement`), its labels
            and posterior (phantom voxels given to label 0) make the meshes, the tree, the URDF, the glTF and the
            pictures; False: the fitted labels and posterior.
    """

    mesh_formats: tuple[str, ...] = ("ply",)
    smooth: int = 0
    decimate: float = 1.0
    fps: float = 25.0
    tolerance: float = 0.5
    root: int | None = None
    joints: Mapping[int, JointType] = dataclasses.field(default_factory=dict)
    overwrite: bool = False
    refined_shape: bool = True

    def __post_init__(self) -> None:
        formats = (self.mesh_formats,) if isinstance(self.mesh_formats, str) else tuple(self.mesh_formats)
        formats = tuple(str(f).strip().lower() for f in formats)
        bad = sorted(set(formats) - set(MESH_FORMATS))
        if bad:
            raise InputError(
                f"mesh_formats names unknown format(s) {', '.join(bad)}; choose from {', '.join(MESH_FORMATS)}"
            )
        if not formats:
            raise InputError(f"mesh_formats names no format; choose from {', '.join(MESH_FORMATS)}")
        object.__setattr__(self, "mesh_formats", formats)
        smooth = whole_number(self.smooth)
        if smooth is None or not 0 <= smooth <= MAX_SMOOTH:
            raise InputError(
                f"smooth must be a whole number of smoothing iterations, 0 to {MAX_SMOOTH}, got {self.smooth!r}"
            )
        object.__setattr__(self, "smooth", smooth)
        keep = check_number(self.decimate, "decimate", low=0.0, strict=True, unit="the fraction of faces to keep")
        if keep > 1.0:
            raise InputError(f"decimate must be the fraction of faces to keep, in (0, 1], got {self.decimate!r}")
        fps = check_number(self.fps, "fps", low=0.0, strict=True, unit="frames per second")
        if fps > MAX_FPS:
            raise InputError(f"fps must be at most {MAX_FPS:g} frames per second, got {self.fps!r}")
        tolerance = check_number(self.tolerance, "tolerance", low=0.0, unit="voxels")
        object.__setattr__(self, "decimate", keep)
        object.__setattr__(self, "fps", fps)
        object.__setattr__(self, "tolerance", tolerance)
        if self.root is not None and (whole_number(self.root) is None or whole_number(self.root) < 1):
            raise InputError(f"root must be a part label >= 1, got {self.root!r}")
        if not isinstance(self.joints, Mapping):
            raise InputTypeError(f"joints must map part labels to joint types, got {type(self.joints).__name__}")
        joints = {}
        for part, kind in self.joints.items():
            label = whole_number(part)
            if label is None or label < 1:
                raise InputError(f"joints: {part!r} is not a part label >= 1")
            try:
                joints[label] = JointType(str(getattr(kind, "value", kind)).strip().lower())
            except ValueError:
                valid = ", ".join(t.value for t in JointType)
                raise InputError(
                    f"joints: unknown joint type {str(kind).strip()!r} for part {label}; choose one of {valid}"
                ) from None
        object.__setattr__(self, "joints", joints)
        object.__setattr__(self, "overwrite", bool(self.overwrite))
        object.__setattr__(self, "refined_shape", bool(self.refined_shape))
