"""Synthetic articulated objects with ground truth: the paper's 3-part arm.

The arm (upper arm, forearm, hand) lies straight along array axis 2 in frame 0 and bends at the shoulder,
elbow and wrist about three non-parallel axes, following a smooth ease-in/ease-out profile from frame 0 to
the last frame. Every part is a union of superellipsoids with elliptical cross-sections and off-axis bumps
(biceps, forearm muscle, thumb), so no part is a body of revolution and every motion is observable.

Each frame is voxelised from the parts' analytic signed distances; the ground-truth label of a frame-0
voxel is the part it lies deepest in. ``noise`` adds Gaussian noise (in voxels) to the signed distance before
thresholding, which flips voxels near the surface as a noisy visual hull would.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from torch import Tensor

from ..checks import check_number, check_seed, whole_number
from ..core.poses import to_matrix
from ..errors import InputError

__all__ = ["TrueJoint", "SyntheticSequence", "make_arm", "check_scene_size", "ARM_PARTS"]

ARM_PARTS = ("upper_arm", "forearm", "hand")

# Primitives per part, on the 64^3 design grid: centre (3,), semi-axes (3,), exponent along the long axis.
# Axis order is the array order (D, H, W); the arm runs along W.
_ARM = (
    (((18.0, 40.0, 18.0), (6.5, 5.0, 11.0), 4.0), ((22.0, 40.0, 17.0), (3.5, 3.5, 6.5), 2.0)),
    (((18.0, 40.0, 38.5), (4.5, 5.5, 10.0), 4.0), ((18.0, 36.0, 35.0), (3.0, 3.0, 5.5), 2.0)),
    (((18.0, 40.0, 54.0), (2.6, 6.0, 6.0), 3.0), ((18.0, 46.5, 51.0), (2.0, 2.2, 3.5), 2.0)),
)
_JOINTS = ((18.0, 40.0, 7.5), (18.0, 40.0, 28.5), (18.0, 40.0, 48.5))  # shoulder, elbow, wrist
_AXES = ((0.3, 1.0, 0.2), (1.0, 0.2, 0.3), (-0.3, 1.0, 0.4))  # swing, bend, flex: pairwise non-parallel
_ANGLES = (35.0, 65.0, 50.0)  # degrees at full motion


@dataclasses.dataclass(frozen=True)
class TrueJoint:
    """A ground-truth joint, in world units at frame 0.

    Attributes:
        parent, child: parts 1..R.
        type: ``"hinge"``, ``"slider"`` or ``"ball"`` (the trees of :mod:`~artiseg.scenes.trees`).
        point: ``(3,)`` a point on a hinge's axis (the joint frame's origin); a ball joint's centre.
        axis: ``(3,)`` unit axis of the rotation or translation; for a ball joint, which has none, the child
            link's length direction.
    """

    parent: int
    child: int
    type: str
    point: Tensor
    axis: Tensor


@dataclasses.dataclass
class SyntheticSequence:
    """A synthetic sequence and its ground truth.

    Attributes:
        volumes: ``(T, D, H, W)`` bool occupancy.
        spacing, origin: ``(3,)`` float64.
        labels: ``(D, H, W)`` int64 ground-truth labels of frame 0 (0 outside, 1..R).
        poses: ``(T, R, 4, 4)`` float64 ground-truth ``frame_from_ref`` in world units.
        part_names: names of parts 1..R.
        joints: the true joints between the parts (the kinematic tree), for the kinematics benchmark.
    """

    volumes: Tensor
    spacing: Tensor
    origin: Tensor
    labels: Tensor
    poses: Tensor
    part_names: tuple[str, ...]
    joints: tuple[TrueJoint, ...] = ()

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of an input file with ground truth (``volumes``, ``spacing``, ``origin``, ``gt_labels``,
        ``gt_poses``)."""
        return {
            "volumes": self.volumes.numpy(),
            "spacing": self.spacing.numpy(),
            "origin": self.origin.numpy(),
            "gt_labels": self.labels.numpy(),
            "gt_poses": self.poses.numpy(),
        }


def _primitive_sdf(p: Tensor, centre: Tensor, semi: Tensor, exponent: float) -> Tensor:
    d = (p - centre) / semi
    radial = (d[..., 0] ** 2 + d[..., 1] ** 2).clamp(min=1e-12)
    f = (d[..., 2].abs() ** exponent + radial ** (exponent / 2)) ** (1.0 / exponent)
    return (f - 1.0) * semi.min()


def _rotation(axis: tuple[float, float, float], angle: float) -> Tensor:
    a = torch.tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    return axis_angle_to_rotation_matrix((a * angle).reshape(1, 3))[0]


def _about(rot: Tensor, point: Tensor) -> Tensor:
    """4x4 rotation about a point."""
    return to_matrix(rot, point - rot @ point)


MAX_SCENE_FRAMES = 10_000
MAX_SCENE_GRID = 512  # 512^3 voxels a frame: 128 MiB of occupancy each, and minutes to make


def check_scene_size(frames: int, grid: int) -> None:
    """The size of a synthetic scene: 2 to ``MAX_SCENE_FRAMES`` frames on a cubic grid of 16 to ``MAX_SCENE_GRID``
    voxels along each axis."""
    count, size = whole_number(frames), whole_number(grid)
    if count is None or not 2 <= count <= MAX_SCENE_FRAMES:
        raise InputError(f"frames must be a whole number from 2 to {MAX_SCENE_FRAMES}, got {frames!r}")
    if size is None or not 16 <= size <= MAX_SCENE_GRID:
        raise InputError(f"grid must be a whole number of voxels from 16 to {MAX_SCENE_GRID}, got {grid!r}")


def make_arm(
    *,
    frames: int = 201,
    grid: int = 64,
    amplitude: float = 1.0,
    noise: float = 0.0,
    spacing: float = 1.0,
    seed: int = 0,
) -> SyntheticSequence:
    """Generate the 3-part arm moving from straight to bent.

    Args:
        frames: T, frame 0 (straight) included.
        grid: grid size N (the volumes are ``N^3``); the arm scales with it. At least 16.
        amplitude: scale of the joint angles (1: shoulder 35, elbow 65, wrist 50 degrees at the last frame).
        noise: standard deviation, in voxels, of Gaussian noise on the signed distance before thresholding.
        spacing: isotropic voxel size in world units.
        seed: random seed of the noise.

    Returns:
        A :class:`SyntheticSequence` with bool volumes ``(T, N, N, N)``.

    Example:
        >>> arm = make_arm(frames=5, grid=24)
        >>> arm.volumes.shape, arm.poses.shape
        (torch.Size([5, 24, 24, 24]), torch.Size([5, 3, 4, 4]))
    """
    check_scene_size(frames, grid)
    check_number(spacing, "spacing", low=0.0, strict=True)
    check_number(noise, "noise", low=0.0, unit="voxels")
    check_number(amplitude, "amplitude")
    seed = check_seed(seed)
    scale = grid / 64.0
    dt = torch.float64
    joints = [torch.tensor(j, dtype=dt) * scale for j in _JOINTS]
    s = torch.linspace(0, 1, frames, dtype=dt)
    ease = 0.5 - 0.5 * torch.cos(math.pi * s)
    poses = torch.empty(frames, 3, 4, 4, dtype=dt)
    for t in range(frames):
        chain = torch.eye(4, dtype=dt)
        for i in range(3):
            angle = math.radians(_ANGLES[i]) * amplitude * float(ease[t])
            chain = chain @ _about(_rotation(_AXES[i], angle), joints[i])
            poses[t, i] = chain
    # Voxelise each frame: a voxel x is inside part i at frame t if sdf_i(F_ti^-1 x) < 0.
    prims = [
        [(torch.tensor(c, dtype=dt) * scale, torch.tensor(a, dtype=dt) * scale, e) for c, a, e in part] for part in _ARM
    ]
    gen = torch.Generator().manual_seed(seed)
    volumes = torch.zeros(frames, grid, grid, grid, dtype=torch.bool)
    clean = torch.zeros(grid, grid, grid, dtype=torch.bool)
    labels = torch.zeros(grid, grid, grid, dtype=torch.long)
    corners = torch.tensor([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=dt)
    boxes = [torch.cat([c + corners * a for c, a, _ in part]) for part in prims]
    for t in range(frames):
        # Evaluate only inside the box that holds the moved parts (plus a margin for the noise).
        pts = torch.cat([b @ poses[t, i, :3, :3].T + poses[t, i, :3, 3] for i, b in enumerate(boxes)])
        pad = 2 + int(math.ceil(4 * noise))
        lo = (pts.amin(0).floor().long() - pad).clamp(0, grid - 1)
        hi = (pts.amax(0).ceil().long() + pad).clamp(0, grid - 1)
        sub = [torch.arange(int(lo[k]), int(hi[k]) + 1, dtype=dt) for k in range(3)]
        index = torch.stack(torch.meshgrid(*sub, indexing="ij"), dim=-1)
        sdf = torch.stack(
            [
                torch.stack(
                    [
                        _primitive_sdf((index - poses[t, i, :3, 3]) @ poses[t, i, :3, :3], c, a, e)
                        for c, a, e in prims[i]
                    ]
                ).amin(0)
                for i in range(3)
            ]
        )
        best, arg = sdf.min(0)
        box = tuple(slice(int(lo[k]), int(hi[k]) + 1) for k in range(3))
        clean[box] |= best < 0
        if noise > 0:  # perturb the surface band only, so that no speck appears far from the object
            near = best.abs() < 3 * noise + 1
            best = best + near * noise * torch.randn(best.shape, generator=gen, dtype=dt)
        occ = best < 0
        volumes[t][box] = occ
        if t == 0:
            labels[box] = torch.where(occ, arg + 1, torch.zeros_like(arg))
    occupied = torch.nonzero(clean)
    if int(occupied.min()) == 0 or int(occupied.max()) == grid - 1:
        raise InputError(f"amplitude {amplitude} moves the arm out of the {grid}^3 grid; use a smaller amplitude")
    world = poses.clone()
    world[..., :3, 3] *= spacing
    true_joints = tuple(
        TrueJoint(
            k, k + 1, "hinge", joints[k] * spacing, torch.tensor(_AXES[k], dtype=dt) / torch.tensor(_AXES[k]).norm()
        )
        for k in (1, 2)
    )  # elbow (upper arm - forearm), wrist (forearm - hand); the shoulder moves the whole arm
    return SyntheticSequence(
        volumes=volumes,
        spacing=torch.full((3,), float(spacing), dtype=dt),
        origin=torch.zeros(3, dtype=dt),
        labels=labels,
        poses=world,
        part_names=ARM_PARTS,
        joints=true_joints,
    )
