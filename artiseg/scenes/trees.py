"""Procedural articulated trees of 2 to 60 links: test scenes with many parts.

A tree is a set of links, each a rigid part. Link 0 is the root; every other link hangs from one parent through a
hinge (1 degree of freedom) or a ball joint (3). Kinds (:data:`TREE_KINDS`):

* ``chain``: a serial arm, a base and a meandering chain of links (2 to 60 links);
* ``hand``: a palm and five fingers of three links each (16 links);
* ``hexapod``: a flat body and six legs of ``k`` links (``1 + 6k`` links);
* ``insect``: a body of three segments (thorax, head, abdomen), six legs of four links and two antennae of ``a``
  links each (``27 + 2a`` links);
* ``quadruped``: a torso, a head, a tail and four legs of ``k`` links (``3 + 4k`` links);
* ``creature``: random branching (2 to 60 links), each new link placed where it keeps the most clearance from the
  others.

Link shape
    In its own frame a link's joint lies at the origin and the link runs along ``+z`` for its length ``L``: a
    tapered capsule (the convex hull of a sphere of radius ``r0`` at the joint and one of ``r1`` at ``z = L``)
    whose cross-section is an ellipse (squashed along ``y`` by ``squash``), and an ellipsoidal bump to one side.
    So no link is a body of revolution, neither about its length (a ball joint's twist shows) nor about a hinge's
    axis. Lengths, radii, squash and bumps vary from link to link and with the seed.

Motion
    Frame 0 is the rest pose (every joint value 0). Each degree of freedom ``q`` follows one smooth swing,
    ``w(s) = sin(2 pi f s + phi) - sin(phi)`` over ``s = t / (T - 1)`` (``f`` 0.5 to 1 cycles, a random phase),
    scaled so that its largest value over the frames is ``amplitude * h`` (``h`` the joint's swing, 0.45 to
    0.8 rad), and clipped to the joint's limit (:data:`HINGE_LIMIT`, :data:`BALL_LIMIT`). The root turns about its
    centre and shifts (``moving_root``) along swings of its own. A link's frame follows by forward kinematics,
    ``world_from_link[i] = world_from_link[parent] @ parent_from_rest[i] @ J_i(q_i(t))``, with ``J`` a rotation
    about the hinge's axis (the link's own ``x`` axis) or, for a ball joint, the rotation vector ``q`` (``(3,)``,
    in the link's frame).

Grid and voxels
    World units are the design's (the hand's palm is about 1 long). The cubic grid is fitted around the bounds the
    links sweep over all frames, with 2 voxels to spare on every side, so the object stays inside the grid in
    every frame: ``spacing`` is the grid pitch, ``world = origin + spacing * index`` (:mod:`artiseg.core.grid`).
    Each link's analytic signed distance is evaluated in float32 only inside its own moved bounding box; a voxel is
    occupied where any link's distance is negative. Where links overlap in frame 0 (at a joint, most of all) the
    voxel's label is the link it lies deepest in (the smallest signed distance; a tie goes to the later link, the
    child): the same rule as :func:`~artiseg.scenes.arm.make_arm`. Every frame's occupancy is the union of the
    links moved to that frame, so a frame-0 voxel of part ``i`` moved by the true pose of ``i`` lands inside the
    frame's occupancy (up to the voxels' aliasing).

Shape:
    volumes ``(T, N, N, N)`` bool; labels ``(N, N, N)`` int64 0..R; poses ``(T, R, 4, 4)`` float64
    ``frame_from_ref``; ``TreeDesign.world_from_link`` ``(T, R, 4, 4)`` float64.
"""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import torch
from torch import Tensor

from ..checks import check_number, check_seed, whole_number
from ..errors import InputError
from .arm import SyntheticSequence, TrueJoint, check_scene_size

log = logging.getLogger("artiseg")

__all__ = [
    "TREE_KINDS",
    "MAX_TREE_LINKS",
    "HINGE_LIMIT",
    "BALL_LIMIT",
    "TreeLink",
    "TreeDesign",
    "tree_link_counts",
    "design_tree",
    "make_tree",
]

TREE_KINDS = ("chain", "hand", "hexapod", "insect", "quadruped", "creature")
MAX_TREE_LINKS = 60
HINGE_LIMIT = 1.3  # rad either side of the rest pose
BALL_LIMIT = 0.9  # rad, each component of a ball joint's rotation vector
_DEFAULT_LINKS = {"chain": 8, "hand": 16, "hexapod": 19, "insect": 31, "quadruped": 15, "creature": 12}
_PAD = 2  # voxels kept free on every side of the grid
_FAR_END_SWING = 0.24  # world units: the least arc of a link's far end (3.5 voxels of a default insect at 64^3)
_CHUNK = 1 << 18  # voxels of one link's boxes evaluated at once (1 MiB a float32 array: allocator-friendly)


@dataclasses.dataclass(frozen=True)
class TreeLink:
    """One link of a tree, in its parent's frame (see the module's docstring for the conventions).

    Attributes:
        name: the part's name.
        parent: index of the parent link, -1 for the root.
        joint: ``"root"``, ``"hinge"`` or ``"ball"``.
        attach: ``(3,)`` the joint's position in the parent's frame.
        rest: ``(3, 3)`` rotation ``parent_from_link`` at rest (joint value 0).
        length, r0, r1, squash: the tapered capsule (``r0`` at the joint, ``r1`` at the far end ``(0, 0, length)``;
            the cross-section's ``y`` semi-axis is ``squash`` times its ``x`` one).
        bump_centre, bump_semi: ``(3,)`` the bump's centre in the link's frame and its semi-axes (radial,
            tangential, along the link) in the frame turned by ``bump_angle`` about ``z``.
        swing: ``(dof,)`` the largest swing of each degree of freedom at ``amplitude`` 1, rad (a hinge 1, a ball
            joint 3: about ``x``, ``y`` and the link's length ``z``; the root 0).
    """

    name: str
    parent: int
    joint: str
    attach: np.ndarray
    rest: np.ndarray
    length: float
    r0: float
    r1: float
    squash: float
    bump_centre: np.ndarray
    bump_semi: np.ndarray
    bump_angle: float
    swing: np.ndarray

    @property
    def dof(self) -> int:
        """Degrees of freedom of the joint to the parent (0 for the root)."""
        return {"root": 0, "hinge": 1, "ball": 3}[self.joint]

    def spheres(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres ``(3, 3)`` in the link's frame and radii ``(3,)`` of three spheres that hold the link: its two
        end spheres (the capsule is their convex hull) and the bump's bounding sphere."""
        centres = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, self.length], self.bump_centre])
        return centres, np.array([self.r0, self.r1, float(self.bump_semi.max())])


@dataclasses.dataclass(frozen=True)
class TreeDesign:
    """A tree's links and their motion, before voxelisation.

    Attributes:
        kind: one of :data:`TREE_KINDS`.
        links: the R links, parents before children.
        joint_values: per link, ``(T, dof)`` the joint's value in every frame, rad (``(T, 0)`` for the root;
            a ball joint's rotation vector in the link's frame). Frame 0 is the rest pose: all zero.
        world_from_link: ``(T, R, 4, 4)`` float64, every link's frame in world units.
    """

    kind: str
    links: tuple[TreeLink, ...]
    joint_values: tuple[np.ndarray, ...]
    world_from_link: np.ndarray

    def frame_from_ref(self) -> np.ndarray:
        """``(T, R, 4, 4)`` every link's motion from frame 0: ``world_from_link[t] @ inv(world_from_link[0])``."""
        return self.world_from_link @ np.linalg.inv(self.world_from_link[0])[None]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The world box ``(low (3,), high (3,))`` that holds every link in every frame."""
        lows, highs = [], []
        for i, link in enumerate(self.links):
            centres, radii = link.spheres()
            world = np.einsum("tij,kj->tki", self.world_from_link[:, i, :3, :3], centres)
            world = world + self.world_from_link[:, i, None, :3, 3]
            lows.append((world - radii[:, None]).min((0, 1)))
            highs.append((world + radii[:, None]).max((0, 1)))
        return np.min(lows, 0), np.max(highs, 0)


def tree_link_counts(kind: str) -> tuple[int, ...]:
    """The link counts a kind can have, 2 to :data:`MAX_TREE_LINKS`."""
    _check_kind(kind)
    if kind == "hand":
        return (16,)
    if kind == "hexapod":
        return tuple(1 + 6 * k for k in range(1, 10))
    if kind == "insect":
        return tuple(27 + 2 * a for a in range(1, 17))
    if kind == "quadruped":
        return tuple(3 + 4 * k for k in range(1, 15))
    return tuple(range(2, MAX_TREE_LINKS + 1))


def _check_kind(kind: object) -> str:
    if not isinstance(kind, str) or kind not in TREE_KINDS:
        raise InputError(f"unknown tree kind {kind!r}; choose one of {', '.join(TREE_KINDS)}")
    return kind


def _check_links(kind: str, links: object) -> int:
    if links is None:
        return _DEFAULT_LINKS[kind]
    count = whole_number(links)
    allowed = tree_link_counts(kind)
    if count is None or count not in allowed:
        if kind == "hand":
            rule = "a hand has 16 links (a palm and 5 fingers of 3); leave links out"
        elif kind in ("chain", "creature"):
            rule = f"a {kind} has 2 to {MAX_TREE_LINKS} links"
        else:
            form = {"hexapod": "1 + 6k (legs of k links)", "insect": "27 + 2a (antennae of a links)",
                    "quadruped": "3 + 4k (legs of k links)"}[kind]  # fmt: skip
            article = "an" if kind == "insect" else "a"
            rule = f"{article} {kind} has {form} links: {', '.join(map(str, allowed))}"
        raise InputError(f"links must be a whole number that the kind allows; {rule}; got {links!r}")
    return count


# ---------------------------------------------------------------------------------------------------------------
# Geometry helpers (float64 numpy: the design and the poses)


def _unit(v: object) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


def _frame(direction: object, side: object) -> np.ndarray:
    """A rotation whose ``z`` column is ``direction`` and whose ``x`` column is ``side`` made orthogonal to it."""
    z = _unit(direction)
    s = np.asarray(side, dtype=np.float64)
    x = s - (s @ z) * z
    if np.linalg.norm(x) < 1e-6:  # side along the direction: any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x = _unit(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _rotvec(v: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)`` (Rodrigues)."""
    theta = np.linalg.norm(v, axis=-1)[..., None, None]
    k = np.zeros(v.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    safe = np.where(theta > 1e-12, theta, 1.0)
    a = np.where(theta > 1e-12, np.sin(safe) / safe, 1.0)
    b = np.where(theta > 1e-12, (1.0 - np.cos(safe)) / safe**2, 0.5)
    return np.eye(3) + a * k + b * (k @ k)


def _segment_points(world: np.ndarray, length: float, start: float = 0.0, count: int = 7) -> np.ndarray:
    """``(count, 3)`` points on a link's axis from ``start * length`` to its far end, world (``world`` 4x4)."""
    z = np.linspace(start * length, length, count)
    return world[:3, 3] + z[:, None] * world[:3, 2]


class _Builder:
    """Collects links in rest-pose world frames; children are given by world directions for easy design."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.links: list[TreeLink] = []
        self.world: list[np.ndarray] = []  # rest world_from_link (4, 4)
        self.children: list[int] = []
        self.reach = _FAR_END_SWING  # the least arc of a link's far end, world units

    def jitter(self, value: float, spread: float = 0.12) -> float:
        return float(value * self.rng.uniform(1.0 - spread, 1.0 + spread))

    def add(self, name: str, parent: int, joint: str, attach: object, direction: object, side: object, *,
            length: float, r0: float, r1: float, swing: float = 0.65, squash: float | None = None,
            exact: bool = False) -> int:  # fmt: skip
        """Add a link whose joint sits at ``attach`` (parent's frame) and whose length and ``x`` axis (a hinge's
        axis) point along ``direction`` and ``side`` (world, rest pose). Sizes and swings vary by about 12 %
        unless ``exact``."""
        rng = self.rng
        if not exact:
            length, r0, r1, swing = (self.jitter(length), self.jitter(r0), self.jitter(r1), self.jitter(swing, 0.2))
        swing = max(swing, min(1.0, self.reach / length))  # a short link swings wider: its far end moves visibly
        r0, r1 = min(r0, 0.45 * length), min(r1, 0.45 * length)
        squash = float(rng.uniform(0.62, 0.85)) if squash is None else squash
        # the bump: on one side of the link, somewhere along it, sticking out by about 40 % of the local radius
        zb = float(rng.uniform(0.3, 0.7)) * length
        rz = r0 + (r1 - r0) * zb / length
        angle = float(rng.uniform(0.0, 2.0 * math.pi))
        rho = 0.8 * rz
        centre = np.array([rho * math.cos(angle), rho * squash * math.sin(angle), zb])
        semi = np.array([rng.uniform(0.45, 0.65) * rz, rng.uniform(0.5, 0.8) * rz, rng.uniform(0.18, 0.3) * length])
        world_rot = _frame(direction, side)
        if parent < 0:
            rest, at = world_rot, np.asarray(attach, dtype=np.float64)
            world = np.eye(4)
            world[:3, :3], world[:3, 3] = world_rot, at
        else:
            pw = self.world[parent]
            rest = pw[:3, :3].T @ world_rot
            at = np.asarray(attach, dtype=np.float64)
            world = np.eye(4)
            world[:3, :3], world[:3, 3] = world_rot, pw[:3, :3] @ at + pw[:3, 3]
            self.children[parent] += 1
        if joint == "ball":  # swings about x and y, a twist about the length a little smaller
            sw = np.array([swing, self.jitter(swing, 0.2), 0.8 * self.jitter(swing, 0.2)])
        elif joint == "hinge":
            sw = np.array([swing])
        else:
            sw = np.zeros(0)
        self.links.append(TreeLink(name, parent, joint, at, rest, float(length), float(r0), float(r1), squash,
                                   centre, semi, angle, sw))  # fmt: skip
        self.world.append(world)
        self.children.append(0)
        return len(self.links) - 1

    def far(self, i: int, frac: float = 1.0) -> np.ndarray:
        """The point ``frac`` of the way along link ``i``'s axis, in its frame."""
        return np.array([0.0, 0.0, frac * self.links[i].length])

    def side(self, i: int, frac: float, angle: float, inset: float) -> np.ndarray:
        """A point ``inset`` under link ``i``'s side surface, ``frac`` of the way along it, at ``angle`` about its
        length from its ``x`` axis (its frame)."""
        link = self.links[i]
        r = max(link.r0 + (link.r1 - link.r0) * frac - inset, 0.0)
        return np.array([r * math.cos(angle), r * link.squash * math.sin(angle), frac * link.length])

    def cap(self, i: int, x: float, inset: float) -> np.ndarray:
        """A point ``inset`` under link ``i``'s far cap, ``x`` off its axis along its ``x`` axis (its frame)."""
        link = self.links[i]
        return np.array([x, 0.0, link.length + math.sqrt(max(link.r1**2 - x**2, 0.0)) - inset])

    def clearance(self, parent: int, at: np.ndarray, direction: np.ndarray, length: float, radius: float) -> float:
        """The gap between a candidate link (world joint ``at``, unit ``direction``) and every link but its parent,
        from a third of the way along it: the surface distance between the axes' sampled points."""
        z = np.linspace(0.35 * length, length, 7)
        pts = at + z[:, None] * direction
        best = math.inf
        for j, link in enumerate(self.links):
            if j == parent:
                continue
            other = _segment_points(self.world[j], link.length)
            gap = np.linalg.norm(pts[:, None] - other[None], axis=-1).min() - radius - max(link.r0, link.r1)
            best = min(best, float(gap))
        return best


# ---------------------------------------------------------------------------------------------------------------
# The kinds


def _chain(b: _Builder, count: int) -> None:
    base = b.add("base", -1, "root", (0, 0, 0), (0, 0, 1), (1, 0, 0), length=0.8, r0=0.42, r1=0.32)
    prev, azimuth = base, float(b.rng.uniform(0, 2 * math.pi))
    for i in range(1, count):
        scale = 0.985**i
        length, radius = 0.85 * scale, 0.2 * scale
        pw = b.world[prev]
        at_world = pw[:3, :3] @ b.far(prev) + pw[:3, 3]
        best, choice = -math.inf, None
        for _ in range(16):  # bend away from the links already placed
            azimuth += float(b.rng.uniform(1.4, 2.4))
            bend = float(b.rng.uniform(0.35, 0.8))
            local = np.array([math.sin(bend) * math.cos(azimuth), math.sin(bend) * math.sin(azimuth), math.cos(bend)])
            direction = pw[:3, :3] @ local
            gap = b.clearance(prev, at_world, direction, length, radius)
            if gap > best:
                best, choice = gap, (direction, pw[:3, :3] @ np.array([-math.sin(azimuth), math.cos(azimuth), 0.0]))
            if gap > 2 * radius:
                break
        assert choice is not None
        joint = "ball" if i % 3 == 0 else "hinge"
        prev = b.add(f"link{i}", prev, joint, b.far(prev), choice[0], choice[1], length=length, r0=radius,
                     r1=0.8 * radius, swing=0.6 if joint == "hinge" else 0.45)  # fmt: skip


def _hand(b: _Builder, count: int) -> None:
    del count  # always 16
    palm = b.add("palm", -1, "root", (0, 0, 0), (0, 0, 1), (1, 0, 0), length=0.55, r0=0.4, r1=0.44, squash=0.38,
                 exact=True)  # fmt: skip
    fingers = (("index", 0.3, 1.0), ("middle", 0.1, 1.1), ("ring", -0.1, 1.0), ("little", -0.3, 0.8))
    for name, x, size in fingers:
        prev, radius = palm, 0.085 * (0.5 + 0.5 * size)
        at = b.cap(palm, x, 0.6 * radius)
        direction = np.array([0.6 * x, -0.08, 1.0])
        for k, length in enumerate((0.5, 0.33, 0.26)):
            joint = "ball" if k == 0 else "hinge"
            prev = b.add(f"{name}_{k + 1}", prev, joint, at, direction, (1, 0, 0), length=length * size,
                         r0=radius * 0.93**k, r1=0.85 * radius * 0.93**k, swing=0.45 if joint == "ball" else 0.7)  # fmt: skip
            at = b.far(prev)
            direction = _frame(direction, (1, 0, 0)) @ np.array([0.0, -math.sin(0.25), math.cos(0.25)])  # curl
    prev = palm
    at = b.side(palm, 0.2, 0.0, 0.06)
    direction = np.array([0.85, -0.35, 0.75])
    for k, (length, radius) in enumerate(((0.38, 0.1), (0.3, 0.09), (0.24, 0.08))):
        joint = "ball" if k == 0 else "hinge"
        prev = b.add(f"thumb_{k + 1}", prev, joint, at, direction, (0.3, 1.0, -0.2), length=length, r0=radius,
                     r1=0.85 * radius, swing=0.45 if joint == "ball" else 0.7)  # fmt: skip
        at = b.far(prev)
        direction = _frame(direction, (0.3, 1.0, -0.2)) @ np.array([0.0, -math.sin(0.2), math.cos(0.2)])


def _legs(b: _Builder, body: int, sides: list[tuple[str, np.ndarray, np.ndarray]], plan: list[tuple]) -> None:
    """Legs hanging from ``body``: per leg (name, attach in the body's frame, outward world unit vector), and per
    link (suffix, joint, world direction as (out, forward, up) weights, length, radius)."""
    for name, attach, out in sides:
        forward = np.array([1.0, 0.0, 0.0])
        up = np.array([0.0, 0.0, 1.0])
        prev, at = body, attach
        lean = float(np.sign(round(attach[2] - 0.5 * b.links[body].length, 9)))  # front legs forward, hind back
        for suffix, joint, (wo, wf, wu), length, radius in plan:
            direction = wo * out + (wf * lean) * forward + wu * up
            # a hinge turns about the horizontal axis across the leg (lifts it), the first hinge about the vertical
            side = up if suffix == "coxa" and joint == "hinge" else np.cross(up, out)
            prev = b.add(f"{name}_{suffix}", prev, joint, at, direction, side, length=length, r0=radius,
                         r1=0.8 * radius, swing=0.5 if joint == "ball" else 0.65)  # fmt: skip
            at = b.far(prev)


def _hexapod(b: _Builder, count: int) -> None:
    k = (count - 1) // 6
    b.reach = 0.28
    body = b.add("body", -1, "root", (0, 0, 0), (1, 0, 0), (0, 1, 0), length=1.3, r0=0.5, r1=0.46, squash=0.45,
                 exact=True)  # fmt: skip
    sides = []
    for i, frac in enumerate((0.1, 0.5, 0.9)):
        for sgn, tag, angle in ((1, "l", 0.0), (-1, "r", math.pi)):
            sides.append((f"leg_{tag}{i + 1}", b.side(body, frac, angle, 0.03), np.array([0.0, float(sgn), 0.0])))
    plan = [("coxa", "hinge", (1.0, 0.3, 0.0), 0.42, 0.12), ("femur", "hinge", (0.8, 0.2, 0.6), 0.7, 0.11),
            ("tibia", "hinge", (0.35, 0.1, -0.95), 0.85, 0.1)]  # fmt: skip
    extra = [(f"tarsus{j + 1}", "ball" if j % 2 else "hinge", (0.8, 0.1, -0.6 if j % 2 else 0.2),
              0.35 * 0.85**j, 0.08 * 0.9**j) for j in range(max(0, k - 3))]  # fmt: skip
    _legs(b, body, sides, (plan + extra)[:k])


def _insect(b: _Builder, count: int) -> None:
    a = (count - 27) // 2
    thorax = b.add("thorax", -1, "root", (0, 0, 0), (1, 0, 0), (0, 1, 0), length=0.9, r0=0.3, r1=0.27, squash=0.75,
                   exact=True)  # fmt: skip
    head = b.add("head", thorax, "ball", b.cap(thorax, 0.0, 0.1), (1, 0, 0.2), (0, 1, 0), length=0.45, r0=0.2, r1=0.24,
                 swing=0.4)  # fmt: skip
    b.add("abdomen", thorax, "hinge", (0, 0, -0.2), (-1, 0, -0.12), (0, 1, 0), length=1.25, r0=0.33, r1=0.2,
          swing=0.45)  # fmt: skip
    sides = []
    for i, frac in enumerate((0.15, 0.5, 0.85)):
        for sgn, tag, angle in ((1, "l", -0.4), (-1, "r", math.pi + 0.4)):
            sides.append((f"leg_{tag}{i + 1}", b.side(thorax, frac, angle, 0.06), np.array([0.0, float(sgn), 0.0])))
    plan = [
        ("coxa", "ball", (1.0, 0.35, -0.3), 0.28, 0.11),
        ("femur", "hinge", (0.8, 0.35, 0.55), 0.5, 0.1),
        ("tibia", "hinge", (0.45, 0.4, -0.9), 0.55, 0.09),
        ("tarsus", "hinge", (0.8, 0.5, -0.35), 0.34, 0.08),
    ]
    _legs(b, thorax, sides, plan)
    for sgn, tag in ((1, "l"), (-1, "r")):
        prev, at = head, np.array([sgn * 0.09, 0.1, b.links[head].length * 0.85])
        direction = np.array([1.0, 0.55 * sgn, 0.6])
        for j in range(a):
            prev = b.add(f"antenna_{tag}{j + 1}", prev, "ball" if j == 0 else "hinge", at, direction, (0, 0, 1),
                         length=0.42 * 0.9**j, r0=0.08 * 0.93**j, r1=0.07 * 0.93**j, swing=0.4 if j == 0 else 0.6)  # fmt: skip
            at = b.far(prev)
            direction = direction + np.array([0.3, 0.25 * sgn, -0.15 * (j + 1)])


def _quadruped(b: _Builder, count: int) -> None:
    k = (count - 3) // 4
    torso = b.add("torso", -1, "root", (0, 0, 0), (1, 0, 0), (0, 1, 0), length=1.2, r0=0.33, r1=0.37, squash=0.8,
                  exact=True)  # fmt: skip
    b.add("head", torso, "ball", b.cap(torso, 0.0, 0.1), (1, 0, 0.8), (0, 1, 0), length=0.55, r0=0.2, r1=0.17,
          swing=0.4)  # fmt: skip
    b.add("tail", torso, "ball", (0, 0.1, -0.25), (-1, 0, 0.5), (0, 1, 0), length=0.7, r0=0.09, r1=0.06, swing=0.5)
    sides = []
    for frac, end in ((0.05, "hind"), (0.95, "fore")):
        for sgn, tag, angle in ((1, "l", -0.9), (-1, "r", math.pi + 0.9)):
            sides.append((f"{end}_{tag}", b.side(torso, frac, angle, 0.1), np.array([0.0, float(sgn), 0.0])))
    plan = [("upper", "ball", (0.15, 0.0, -1.0), 0.6, 0.14)]
    for j in range(1, k):
        plan.append((f"lower{j}", "hinge", (0.05, 0.45 * (-1) ** j, -1.0), 0.55 * 0.85 ** (j - 1), 0.12 * 0.88**j))
    _legs(b, torso, sides, plan)


def _creature(b: _Builder, count: int) -> None:
    rng = b.rng
    b.reach = 0.32  # a creature spreads wider, so its voxels are coarser
    b.add("body", -1, "root", (0, 0, 0), (1, 0, 0.1), (0, 1, 0), length=1.2, r0=0.36, r1=0.3)
    depth = [0]
    for i in range(1, count):
        # continue the newest limb tip at times, else branch from a link with room for a child, shallow ones
        # first (a many-linked creature grows bushy rather than long, and stays thick on its grid)
        open_ = [j for j in range(len(b.links)) if b.children[j] < (8 if j == 0 else 3)]
        tips = [j for j in open_ if b.children[j] == 0 and j != 0 and depth[j] < 5]
        weight = np.array([0.55 ** depth[j] for j in open_])
        parent = tips[-1] if tips and rng.uniform() < 0.35 else int(rng.choice(open_, p=weight / weight.sum()))
        pl, pw = b.links[parent], b.world[parent]
        length = max(0.45, pl.length * float(rng.uniform(0.7, 0.95)))
        radius = max(0.13, 0.24 * length, min(pl.r1, pl.r0) * float(rng.uniform(0.7, 0.95)))
        best, choice = -math.inf, None
        for _ in range(24):
            if b.children[parent] == 0 and parent != 0 and rng.uniform() < 0.8:  # from the far end, in a cone
                at = b.far(parent)
                cone, turn = float(rng.uniform(0.3, 1.0)), float(rng.uniform(0, 2 * math.pi))
                local = np.array([math.sin(cone) * math.cos(turn), math.sin(cone) * math.sin(turn), math.cos(cone)])
            else:  # from the side, outwards
                zf, turn = float(rng.uniform(0.2, 0.85)), float(rng.uniform(0, 2 * math.pi))
                rz = pl.r0 + (pl.r1 - pl.r0) * zf
                at = np.array([0.7 * rz * math.cos(turn), 0.7 * rz * pl.squash * math.sin(turn), zf * pl.length])
                lift = float(rng.uniform(-0.4, 0.6))
                local = np.array([math.cos(turn), math.sin(turn), lift])
            direction = _unit(pw[:3, :3] @ local)
            at_world = pw[:3, :3] @ at + pw[:3, 3]
            gap = b.clearance(parent, at_world, direction, length, radius)
            if gap > best:
                best, choice = gap, (at, direction)
            if gap > 2.5 * radius:
                break
        assert choice is not None
        joint = "ball" if rng.uniform() < 0.35 else "hinge"
        side = np.cross(choice[1], rng.normal(size=3))
        b.add(f"link{i}", parent, joint, choice[0], choice[1], side, length=length, r0=radius,
              r1=radius * float(rng.uniform(0.65, 1.0)), swing=0.6 if joint == "hinge" else 0.45, exact=True)  # fmt: skip
        depth.append(depth[parent] + 1)


_KINDS = {"chain": _chain, "hand": _hand, "hexapod": _hexapod, "insect": _insect, "quadruped": _quadruped,
          "creature": _creature}  # fmt: skip


# ---------------------------------------------------------------------------------------------------------------
# Motion


def _swings(rng: np.random.Generator, frames: int, count: int) -> np.ndarray:
    """``(T, count)`` smooth swings ``sin(2 pi f s + phi) - sin(phi)``, zero at frame 0, each scaled to a largest
    magnitude of 1 over the frames."""
    f = rng.uniform(0.5, 1.0, count)
    phi = rng.uniform(0.0, 2 * math.pi, count)
    s = np.linspace(0.0, 1.0, frames)[:, None]
    w = np.sin(2 * math.pi * f * s + phi) - np.sin(phi)
    return w / np.maximum(np.abs(w).max(0), 1e-12)


def design_tree(
    kind: str = "chain",
    *,
    links: int | None = None,
    frames: int = 60,
    seed: int = 0,
    amplitude: float = 1.0,
    moving_root: bool = True,
) -> TreeDesign:
    """A tree's links and its motion in world units, without the voxels (see :func:`make_tree`)."""
    kind = _check_kind(kind)
    count = _check_links(kind, links)
    check_scene_size(frames, 16)
    frames = int(frames)
    check_number(amplitude, "amplitude", low=0.0)
    seed = check_seed(seed)
    if not isinstance(moving_root, (bool, np.bool_)):
        raise InputError(f"moving_root must be True or False, got {moving_root!r}")
    b = _Builder(np.random.default_rng([seed, TREE_KINDS.index(kind)]))
    _KINDS[kind](b, count)
    assert len(b.links) == count, (kind, count, len(b.links))
    motion = np.random.default_rng([seed, TREE_KINDS.index(kind), 1])  # the shape's draws do not shift the motion
    dofs = [link.dof for link in b.links]
    waves = _swings(motion, frames, sum(dofs) + 6)
    values, col = [], 0
    for link in b.links:
        w = waves[:, col : col + link.dof]
        col += link.dof
        limit = HINGE_LIMIT if link.joint == "hinge" else BALL_LIMIT
        values.append(np.clip(amplitude * link.swing * w, -limit, limit))
    world = np.empty((frames, count, 4, 4))
    for i, link in enumerate(b.links):
        local = np.repeat(np.eye(4)[None], frames, 0)
        if link.joint == "hinge":
            local[:, :3, :3] = link.rest @ _rotvec(values[i][:, :1] * np.array([1.0, 0.0, 0.0]))
        elif link.joint == "ball":
            local[:, :3, :3] = link.rest @ _rotvec(values[i])
        else:
            local[:, :3, :3] = link.rest
        local[:, :3, 3] = link.attach
        world[:, i] = local if link.parent < 0 else world[:, link.parent] @ local
    if moving_root:  # turn about the rest pose's centre and shift, by swings of their own
        lo, hi = TreeDesign(kind, tuple(b.links), tuple(values), world[:1]).bounds()
        centre, size = 0.5 * (lo + hi), float((hi - lo).max())
        axis = _unit(motion.normal(size=3))
        shift = _unit(motion.normal(size=3))
        turn = _rotvec((amplitude * 0.35 * waves[:, -1])[:, None] * axis)
        root = np.repeat(np.eye(4)[None], frames, 0)
        root[:, :3, :3] = turn
        root[:, :3, 3] = centre - turn @ centre + (amplitude * 0.08 * size * waves[:, -2])[:, None] * shift
        world = root[:, None] @ world
    return TreeDesign(kind, tuple(b.links), tuple(values), world)


# ---------------------------------------------------------------------------------------------------------------
# Voxels


def _link_sdf(link: TreeLink, x: Tensor, y: Tensor, z: Tensor) -> Tensor:
    """The link's signed distance (a lower bound off the capsule's axis planes) at points of its frame."""
    length, r0, r1, e = link.length, link.r0, link.r1, link.squash
    q = torch.sqrt(x * x + (y / e) ** 2)
    b = (r0 - r1) / length
    a = math.sqrt(1.0 - b * b)
    k = a * z - b * q
    side = a * q + b * z - r0
    low = torch.sqrt(q * q + z * z) - r0
    high = torch.sqrt(q * q + (z - length) ** 2) - r1
    cone = torch.where(k < 0, low, torch.where(k > a * length, high, side)) * e
    c, s = math.cos(link.bump_angle), math.sin(link.bump_angle)
    dx, dy, dz = x - float(link.bump_centre[0]), y - float(link.bump_centre[1]), z - float(link.bump_centre[2])
    sa, sb, sc = (float(v) for v in link.bump_semi)
    u, v = (c * dx + s * dy) / sa, (c * dy - s * dx) / sb
    bump = (torch.sqrt(u * u + v * v + (dz / sc) ** 2) - 1.0) * min(sa, sb, sc)
    return torch.minimum(cone, bump)


def make_tree(
    kind: str = "chain",
    *,
    links: int | None = None,
    frames: int = 60,
    grid: int = 64,
    seed: int = 0,
    amplitude: float = 1.0,
    moving_root: bool = True,
) -> SyntheticSequence:
    """A procedural articulated tree moving along smooth joint trajectories, voxelised with ground truth.

    Args:
        kind: one of :data:`TREE_KINDS`: ``chain``, ``hand``, ``hexapod``, ``insect``, ``quadruped``,
            ``creature``.
        links: R, the link count (parts). ``chain`` and ``creature``: 2 to 60 (default 8 and 12); ``hand``: 16;
            ``hexapod``: ``1 + 6k`` (default 19); ``insect``: ``27 + 2a`` (default 31); ``quadruped``: ``3 + 4k``
            (default 15). :func:`tree_link_counts` lists them.
        frames: T, frame 0 (the rest pose) included.
        grid: N, the cubic grid (``N^3`` voxels) fitted around everything the tree sweeps.
        seed: the links' sizes, bumps and motion (and a creature's branching). The same seed gives bit-identical
            scenes.
        amplitude: scale of every joint's swing (1: 0.45 to 0.8 rad, varying by joint), clipped to the joints'
            limits (:data:`HINGE_LIMIT`, :data:`BALL_LIMIT`); also scales the root's motion.
        moving_root: the root turns (up to 0.35 rad) and shifts (up to 8 % of the tree's size) as well.

    Returns:
        A :class:`~artiseg.scenes.arm.SyntheticSequence`: volumes ``(T, N, N, N)`` bool, labels of frame 0
        ``(N, N, N)``, poses ``(T, R, 4, 4)``, the links' names and one :class:`~artiseg.scenes.arm.TrueJoint` per
        non-root link (a ball joint's ``axis`` is the child's length direction at frame 0).

    Example:
        >>> tree = make_tree("hand", frames=4, grid=32)
        >>> tree.volumes.shape, tree.poses.shape
        (torch.Size([4, 32, 32, 32]), torch.Size([4, 16, 4, 4]))
    """
    check_scene_size(frames, grid)
    design = design_tree(kind, links=links, frames=frames, seed=seed, amplitude=amplitude, moving_root=moving_root)
    frames, grid = int(frames), int(grid)
    lo, hi = design.bounds()
    centre = 0.5 * (lo + hi)
    pitch = float((hi - lo).max()) / (grid - 1 - 2 * _PAD)
    origin = centre - pitch * (grid - 1) / 2
    volumes = torch.zeros(frames, grid, grid, grid, dtype=torch.bool)
    labels = torch.zeros(grid, grid, grid, dtype=torch.long)
    depth0 = torch.full((grid, grid, grid), math.inf, dtype=torch.float32)
    for i, link in enumerate(design.links):
        pose = design.world_from_link[:, i]  # (T, 4, 4)
        centres, radii = link.spheres()
        world = np.einsum("tij,kj->tki", pose[:, :3, :3], centres) + pose[:, None, :3, 3]
        low = np.floor((world - radii[:, None] - origin) / pitch).min(1).astype(np.int64) - 1  # (T, 3)
        high = np.ceil((world + radii[:, None] - origin) / pitch).max(1).astype(np.int64) + 1
        size = np.minimum((high - low + 1).max(0), grid)  # (3,) one box size for every frame
        low = np.clip(low, 0, grid - size)
        steps = [torch.arange(int(n), dtype=torch.float32) * pitch for n in size]
        # the link's frame: p_link = R^T (origin + pitch * (low + a) - t) = R^T (corner - t) + sum_k R[k, :] a_k
        rot = pose[:, :3, :3]
        base = np.einsum("tkm,tk->tm", rot, origin + pitch * low - pose[:, :3, 3])  # (T, 3)
        chunk = max(1, _CHUNK // int(np.prod(size)))
        for t0 in range(0, frames, chunk):
            ts = slice(t0, min(frames, t0 + chunk))
            r = torch.from_numpy(rot[ts]).float()
            c = torch.from_numpy(base[ts]).float()
            coords = [
                c[:, m, None, None, None]
                + r[:, 0, m, None, None, None] * steps[0][None, :, None, None]
                + r[:, 1, m, None, None, None] * steps[1][None, None, :, None]
                + r[:, 2, m, None, None, None] * steps[2][None, None, None, :]
                for m in range(3)
            ]
            sdf = _link_sdf(link, *coords)  # (t, sx, sy, sz)
            inside = sdf < 0
            for j, t in enumerate(range(ts.start, ts.stop)):
                box = tuple(slice(int(low[t, k]), int(low[t, k] + size[k])) for k in range(3))
                volumes[t][box] |= inside[j]
                if t == 0:  # the deepest link labels a frame-0 voxel; a tie goes to the later link (the child)
                    wins = inside[0] & (sdf[0] <= depth0[box])
                    depth0[box] = torch.where(wins, sdf[0], depth0[box])
                    labels[box] = torch.where(wins, torch.full_like(labels[box], i + 1), labels[box])
    counts = torch.bincount(labels.flatten(), minlength=len(design.links) + 1)[1:]
    small = [f"{link.name} ({int(n)})" for link, n in zip(design.links, counts.tolist(), strict=True) if n < 8]
    if small:
        log.warning("at %d^3 these links of the %s cover fewer than 8 voxels of frame 0, too few to segment: %s; use "
                    "a finer grid or fewer links", grid, kind, ", ".join(small))  # fmt: skip
    w0 = design.world_from_link[0]
    true_joints = []
    for i, link in enumerate(design.links):
        if link.parent < 0:
            continue
        axis = w0[i, :3, 0] if link.joint == "hinge" else w0[i, :3, 2]
        true_joints.append(TrueJoint(link.parent + 1, i + 1, link.joint, torch.from_numpy(w0[i, :3, 3].copy()),
                                     torch.from_numpy(axis / np.linalg.norm(axis))))  # fmt: skip
    return SyntheticSequence(
        volumes=volumes,
        spacing=torch.full((3,), pitch, dtype=torch.float64),
        origin=torch.from_numpy(origin).double(),
        labels=labels,
        poses=torch.from_numpy(design.frame_from_ref()),
        part_names=tuple(link.name for link in design.links),
        joints=tuple(true_joints),
    )
