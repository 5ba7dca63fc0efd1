"""Articulated robots with real meshes as test scenes (optional extra: ``pip install artiseg[scenes]``).

Models come from the ``pybullet`` package's bundled data (``pybullet_data``), or from any URDF file the user
names, parsed with ``yourdfpy`` and ``trimesh``; nothing is fetched at run time. Links joined by fixed joints
form one rigid part; a part without geometry is merged into its parent. Every link's meshes are voxelised once in the link's frame (surface
voxelisation, then filled: most link meshes are not watertight) at half the grid's pitch; each frame then moves
those points by the link's pose and marks the voxels they fall in, so every frame is voxelised consistently.
The joints follow smooth ease-in/ease-out trajectories inside their limits, and the base moves too.

World units are the URDF's (metres); ``spacing`` is the grid pitch. Ground truth as for the arm
(:class:`~artiseg.scenes.arm.SyntheticSequence`).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import os
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from ..checks import check_number, check_seed
from ..errors import InputError
from .arm import SyntheticSequence, TrueJoint, check_scene_size

log = logging.getLogger("artiseg")

__all__ = ["ROBOTS", "load_robot", "rigid_groups", "make_robot"]

ROBOTS = {
    "panda": "franka_panda/panda.urdf",
    "xarm6": "xarm/xarm6_robot.urdf",
    "a1": "a1/a1.urdf",
    "mini_cheetah": "mini_cheetah/mini_cheetah.urdf",
}


@contextlib.contextmanager
def _quiet_readers() -> Iterator[None]:
    """Silence yourdfpy's and trimesh's logs while they read (unless artiseg logs at debug level): they print a file
    they cannot parse or a mesh they cannot find through Python's last-resort handler, outside artiseg's one-line
    messages, and artiseg says the same itself (a refused URDF, the links left out)."""
    if log.isEnabledFor(logging.DEBUG):
        yield
        return
    loggers = [logging.getLogger(name) for name in ("yourdfpy", "trimesh")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels, strict=True):
            logger.setLevel(level)


_NEEDS_EXTRA = "robot scenes need the 'scenes' extra: pip install 'artiseg[scenes]' (pybullet, yourdfpy)"


def _data_dir() -> str:
    try:
        import pybullet_data
    except ImportError:
        raise InputError(_NEEDS_EXTRA) from None
    return str(pybullet_data.getDataPath())


def _urdf_path(name: str | os.PathLike[str]) -> tuple[str, str | None]:
    """The URDF file of ``name`` and the ``pybullet_data`` folder (None where a user's file needs no pybullet)."""
    text = os.fspath(name)
    if text in ROBOTS:
        data = _data_dir()
        return os.path.join(data, ROBOTS[text]), data
    if not text.lower().endswith(".urdf"):
        raise InputError(f"unknown robot {text!r}; choose one of {', '.join(ROBOTS)}, or give a path to a .urdf file")
    try:
        data: str | None = _data_dir()
    except InputError:  # a user's own URDF needs no pybullet
        data = None
    if os.path.isfile(text):
        return text, data
    if data is not None and os.path.isfile(os.path.join(data, text)):
        return os.path.join(data, text), data
    where = "a path nor a file of pybullet_data" if data is not None else "a path (and pybullet_data is not installed)"
    raise InputError(f"no URDF file {text!r}: neither {where}")


def load_robot(name: str | os.PathLike[str], *, meshes: bool = True) -> Any:
    """The ``yourdfpy.URDF`` of a robot, meshes loaded (``package://`` paths resolved locally).

    Args:
        meshes: load the meshes into the robot's scene (``False``: the kinematics and the scene graph only, as
            :func:`make_robot` needs, which reads each link's mesh files itself).
        name: a bundled robot (one of :data:`ROBOTS`), the path of a ``.urdf`` file, or a ``.urdf`` path inside
            ``pybullet_data`` (such as ``"kuka_iiwa/model.urdf"``). Mesh paths (``package://``, ``file://`` or
            plain) resolve against the URDF's folder and the four above it (a ROS package's ``urdf/`` beside its
            ``meshes/``), then against ``pybullet_data``.
    """
    path, data = _urdf_path(name)
    try:
        import yourdfpy
    except ImportError:
        raise InputError(_NEEDS_EXTRA) from None
    robot_dir = os.path.dirname(os.path.abspath(path))
    above = [robot_dir]  # the URDF's folder and up to four above it: a ROS package holds urdf/ beside meshes/
    while len(above) < 5 and os.path.dirname(above[-1]) != above[-1]:
        above.append(os.path.dirname(above[-1]))

    def resolve(fname: str) -> str:
        for scheme in ("package://", "file://"):
            if fname.startswith(scheme):
                rest = fname[len(scheme) :]
                break
        else:
            rest = fname
        if fname.startswith("file://") and os.path.isabs(rest):
            return rest
        package, _, inside = rest.partition("/")
        cands = [os.path.join(d, rest) for d in above]
        cands += [os.path.join(d, inside) for d in above if inside and os.path.basename(d) == package]
        if data is not None:
            cands.append(os.path.join(data, rest))
        cands.append(os.path.join(robot_dir, inside or rest))
        for cand in cands:
            if os.path.exists(cand):
                return cand
        return os.path.join(robot_dir, rest)

    try:
        with _quiet_readers():
            robot = yourdfpy.URDF.load(path, filename_handler=resolve, load_meshes=meshes, build_scene_graph=True)
    except Exception as err:  # yourdfpy raises lxml's, ValueError, KeyError... on a file it cannot read
        raise InputError(f"{path} is not a URDF that yourdfpy can read: {err}") from None
    if not robot.robot.links:
        raise InputError(f"{path} has no links")
    return robot


def _primitive(geom: Any) -> Any:
    """A URDF box, cylinder (about z, centred) or sphere as a trimesh, or None."""
    import trimesh

    if geom.box is not None and geom.box.size is not None:
        return trimesh.creation.box(extents=np.asarray(geom.box.size, dtype=float))
    if geom.cylinder is not None:
        return trimesh.creation.cylinder(radius=float(geom.cylinder.radius), height=float(geom.cylinder.length),
                                         sections=48)  # fmt: skip
    if geom.sphere is not None:
        return trimesh.creation.icosphere(subdivisions=3, radius=float(geom.sphere.radius))
    return None


def _has_geometry(link: Any) -> bool:
    """Whether the URDF gives ``link`` a visual (mesh, box, cylinder or sphere), loaded or not."""
    return any(v.geometry is not None and any(getattr(v.geometry, k) is not None for k in ("mesh", "box", "cylinder",
                                                                                          "sphere"))
               for v in link.visuals)  # fmt: skip


@functools.lru_cache(maxsize=128)
def _mesh_file(path: str, mtime_ns: int, size: int) -> Any:
    """A mesh file read by trimesh, once per file version (the scenes of one robot read the same files: parsing
    the mini cheetah's OBJ files took 3 s a scene). Callers copy it before they change it."""
    import trimesh

    return trimesh.load(path, force="mesh")


def _link_mesh(robot: Any, link: Any) -> Any:
    import trimesh

    parts = []
    for visual in link.visuals:
        geom = visual.geometry
        if geom is None:
            continue
        if geom.mesh is None:
            mesh = _primitive(geom)
            if mesh is None:
                continue
        else:
            key = robot._filename_handler(geom.mesh.filename)  # noqa: SLF001 - yourdfpy's own resolver
            try:
                stat = os.stat(key)
                mesh = _mesh_file(key, stat.st_mtime_ns, stat.st_size).copy()
            except (ValueError, OSError):
                continue
            if geom.mesh.scale is not None:
                mesh.apply_scale(np.asarray(geom.mesh.scale, dtype=float))
        if visual.origin is not None:
            mesh.apply_transform(visual.origin)
        if len(mesh.faces):
            parts.append(mesh)
    return trimesh.util.concatenate(parts) if parts else None


def rigid_groups(robot: Any, shown: set[str] | None = None) -> tuple[list[list[str]], dict[str, int]]:
    """Links joined by fixed joints, as parts: the groups (base first, parents before children) and the part
    index of every link. Groups without geometry are merged into their parent's.

    Args:
        robot: a ``yourdfpy.URDF``.
        shown: the links whose geometry loaded (default: every link the URDF gives a visual). A link whose
            meshes failed to load has none, and is merged like a link without geometry.
    """
    parent_of = {j.child: (j.parent, j.type) for j in robot.robot.joints}
    base = robot.base_link
    order = [base]
    children: dict[str, list[str]] = {}
    for j in robot.robot.joints:
        children.setdefault(j.parent, []).append(j.child)
    i = 0
    while i < len(order):
        order.extend(children.get(order[i], []))
        i += 1
    has_geo = {link.name: _has_geometry(link) if shown is None else link.name in shown for link in robot.robot.links}
    group: dict[str, int] = {}
    groups: list[list[str]] = []
    geo: list[bool] = []
    for link in order:
        if link == base:
            group[link] = 0
            groups.append([link])
            geo.append(has_geo.get(link, False))
            continue
        parent, kind = parent_of[link]
        if kind == "fixed":
            group[link] = group[parent]
            groups[group[link]].append(link)
        else:
            group[link] = len(groups)
            groups.append([link])
            geo.append(has_geo.get(link, False))
        if has_geo.get(link, False):
            geo[group[link]] = True
    # merge groups without geometry into their parent's group
    for g in range(len(groups) - 1, 0, -1):
        if not geo[g]:
            parent = group[parent_of[groups[g][0]][0]]
            for link in groups[g]:
                group[link] = parent
            groups[parent].extend(groups[g])
            groups[g] = []
    # a base without geometry (a "world" link) is no part: its one moving child group takes it in, and moves the
    # merged part (its first link with geometry leads, see make_robot); with several, the scene has no root part
    while not geo[0]:
        below = [g for g in range(1, len(groups)) if groups[g] and group[parent_of[groups[g][0]][0]] == 0]
        if len(below) != 1:
            raise InputError(
                f"the base link {base!r} has no geometry and {len(below)} moving child links: the scene would have "
                "a part that no voxel shows; give the base a visual, or make its child joints fixed"
            )
        g = below[0]
        for link in groups[g]:
            group[link] = 0
        groups[0].extend(groups[g])
        groups[g] = []
        geo[0] = True
    keep = [g for g in range(len(groups)) if groups[g]]
    remap = {g: k for k, g in enumerate(keep)}
    return [groups[g] for g in keep], {link: remap[g] for link, g in group.items()}


def make_robot(
    name: str | os.PathLike[str],
    *,
    frames: int = 101,
    grid: int = 64,
    amplitude: float = 1.0,
    moving_base: bool = True,
    seed: int = 0,
    max_angle: float = 1.6,
    staggered: bool = False,
) -> SyntheticSequence:
    """A bundled robot moving along smooth joint trajectories, voxelised with ground truth.

    Args:
        name: one of :data:`ROBOTS`, or a ``.urdf`` file (see :func:`load_robot`).
        frames: T. grid: N (cubic grid that holds the robot in every frame).
        amplitude: each joint moves by this fraction of its half range, at most ``max_angle`` rad (0.05 m for a
            slider), clipped to its limits. At 64^3 a link is a few voxels thick: with sweeps of at most 0.72 rad
            (xarm6), half the voxels moved less than 2 voxels relative to the nearest other part over the whole
            sequence, too little to tell the parts apart; hence the wide default.
        max_angle: the largest sweep of a revolute joint, rad.
        moving_base: the base turns and shifts a little as well.
        seed: chooses each joint's direction of motion (and, staggered, its timing).
        staggered: each joint sweeps over its own stretch of the sequence (starting in the first 40 %, ending in
            the last 40 %, chosen by ``seed``) instead of all joints over the whole of it. In step, joints that
            turn about one line by the same angle move their links identically (the mini cheetah's right front
            and hind abductors), and nothing in their motion tells the two apart.
    """
    check_scene_size(frames, grid)
    check_number(amplitude, "amplitude", low=0.0)
    check_number(max_angle, "max_angle", low=0.0, unit="radians")
    seed = check_seed(seed)
    robot = load_robot(name, meshes=False)
    rng = np.random.default_rng(seed)
    joints = [robot.joint_map[n] for n in robot.actuated_joint_names]
    multi = [f"{j.name} ({j.type})" for j in joints if j.type not in ("revolute", "continuous", "prismatic")]
    if multi:
        raise InputError(f"{name} has joints of several degrees of freedom: {', '.join(multi)}; scenes move "
                         "revolute, continuous and prismatic joints only")  # fmt: skip
    start, end = [], []
    for j in joints:
        lo, hi = (
            (j.limit.lower, j.limit.upper) if j.limit is not None and j.limit.lower is not None else (-math.pi, math.pi)
        )
        if not hi > lo:
            lo, hi = -math.pi, math.pi
        mid = 0.5 * (lo + hi)
        half = min(0.5 * (hi - lo), max_angle if j.type != "prismatic" else 0.05)
        s = mid + (rng.uniform(-0.3, 0.3) * half)
        e = s + (1 if rng.uniform() < 0.5 else -1) * amplitude * half
        start.append(float(np.clip(s, lo, hi)))
        end.append(float(np.clip(e, lo, hi)))
    time = np.linspace(0, 1, frames)
    ease = 0.5 - 0.5 * np.cos(np.pi * time)  # (T,): the base, and every joint unless staggered
    if staggered:  # a generator of its own: the joints' directions stay those of the same seed in step
        timing = np.random.default_rng([seed, 1])
        begin, finish = timing.uniform(0.0, 0.4, len(joints)), timing.uniform(0.6, 1.0, len(joints))
        u = np.clip((time[:, None] - begin) / (finish - begin), 0.0, 1.0)
        joint_ease = 0.5 - 0.5 * np.cos(np.pi * u)  # (T, J)
    else:
        joint_ease = np.repeat(ease[:, None], len(joints), 1)
    with _quiet_readers():
        meshes = {link.name: _link_mesh(robot, link) for link in robot.robot.links}
    lost = [link.name for link in robot.robot.links if meshes[link.name] is None and _has_geometry(link)]
    if all(m is None for m in meshes.values()):
        raise InputError(f"no link of {name} has geometry to voxelise (a mesh file that loads, a box, a cylinder or a "
                         "sphere); check the mesh paths")  # fmt: skip
    if lost:
        log.warning("the meshes of these links of %s did not load, so they are left out (each moves with the part "
                    "it hangs from): %s", name, ", ".join(lost))  # fmt: skip
    groups, part_of = rigid_groups(robot, {n for n, m in meshes.items() if m is not None})
    # each part moves with, and is named after, its first link with geometry (not a bare base link it took in)
    leads = [next((link for link in links if meshes[link] is not None), links[0]) for links in groups]
    # link poses in every frame (base frame), then the moving base
    link_poses = {n: np.empty((frames, 4, 4)) for n in meshes}
    base = np.repeat(np.eye(4)[None], frames, 0)
    for t in range(frames):
        q = np.asarray(start) + joint_ease[t] * (np.asarray(end) - np.asarray(start))
        robot.update_cfg(q)
        if moving_base:
            ang = 0.35 * ease[t]
            c, s = math.cos(ang), math.sin(ang)
            base[t, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
            base[t, :3, 3] = [0.05 * ease[t], 0.03 * ease[t], 0.0]
        for n in link_poses:
            link_poses[n][t] = base[t] @ robot.get_transform(n)
        if t == 0:  # the true joints at frame 0: a URDF child link's frame is its joint's frame
            true_joints = []
            for j in robot.robot.joints:
                if j.type == "fixed" or part_of[j.parent] == part_of[j.child]:
                    continue
                frame = base[0] @ robot.get_transform(j.child)
                axis = frame[:3, :3] @ np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=float)
                true_joints.append(TrueJoint(
                    part_of[j.parent] + 1, part_of[j.child] + 1, "slider" if j.type == "prismatic" else "hinge",
                    torch.from_numpy(frame[:3, 3].copy()), torch.from_numpy(axis / np.linalg.norm(axis)),
                ))  # fmt: skip
    # the grid: a cube around every moved mesh's box
    corners = []
    for n, m in meshes.items():
        if m is None:
            continue
        lo, hi = m.bounds
        box = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        corners.append(np.einsum("tij,kj->tki", link_poses[n], box)[..., :3].reshape(-1, 3))
    allc = np.concatenate(corners)
    centre = 0.5 * (allc.min(0) + allc.max(0))
    size = float((allc.max(0) - allc.min(0)).max()) * 1.08
    pitch = size / (grid - 4)
    origin = centre - pitch * (grid - 1) / 2
    volumes = torch.zeros(frames, grid, grid, grid, dtype=torch.bool)
    labels = torch.zeros(grid, grid, grid, dtype=torch.long)
    for n, m in meshes.items():
        if m is None:
            continue
        vox = m.voxelized(pitch / 2).fill()
        pts = np.asarray(vox.points)
        if len(pts) == 0:
            continue
        homog = np.concatenate([pts, np.ones((len(pts), 1))], 1)
        for t in range(frames):
            world = homog @ link_poses[n][t].T
            idx = np.rint((world[:, :3] - origin) / pitch).astype(np.int64)
            ok = ((idx >= 0) & (idx < grid)).all(1)
            idx = torch.from_numpy(idx[ok])
            volumes[t, idx[:, 0], idx[:, 1], idx[:, 2]] = True
            if t == 0:
                labels[idx[:, 0], idx[:, 1], idx[:, 2]] = part_of[n] + 1
    sizes = torch.bincount(labels.flatten(), minlength=len(groups) + 1)[1:]
    small = [f"{leads[i]} ({int(n)})" for i, n in enumerate(sizes.tolist()) if n < 8]
    if small:
        log.warning("at %d^3 these parts of %s cover fewer than 8 voxels of frame 0, too few to segment: %s; use a "
                    "finer grid", grid, name, ", ".join(small))  # fmt: skip
    # ground truth: each part moves with its lead link
    poses = torch.empty(frames, len(groups), 4, 4, dtype=torch.float64)
    for g, anchor in enumerate(leads):
        p = torch.from_numpy(link_poses[anchor])
        poses[:, g] = p @ torch.linalg.inv(p[0])
    return SyntheticSequence(
        volumes=volumes, spacing=torch.full((3,), pitch, dtype=torch.float64),
        origin=torch.from_numpy(origin).double(), labels=labels, poses=poses,
        part_names=tuple(leads), joints=tuple(true_joints),
    )  # fmt: skip
