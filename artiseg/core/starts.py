r"""How EM starts: the parts' first labels and motions.

With every part at the identity EM cannot tell the parts apart, so the parts are started apart
(:class:`~artiseg.config.fit.InitMethod`):

* **staged** -- one part for the whole object is tracked frame to frame (each tracked frame warm-started from the
  last, with Cauchy weights so it locks onto the dominant motion); a few EM iterations follow, in which label 0
  takes the voxels that this one motion does not explain. Each 26-connected set of unexplained voxels (of
  ``init.min_part_voxels`` or more, the largest first) seeds a part; when no set reaches that floor, the sets of 8
  voxels or more do, and only when none is left is the worst-fitting part split at its far end, a guess. Each new
  part's motion is tracked the same way, each frame warm-started by carrying its last pose along with the motion
  of the part it is attached to; a few EM iterations follow the round. Repeat
  until there are R parts. The sets of one round do not touch, so seeding them together gives each the seed and
  motion it would get alone, and a tree whose legs all hang off one body takes a round, not a part, at a time:
  the 19-link hexapod at 64^3 x 41 fits at accuracy 0.879 in a 15 s start, against 0.399 in 34 s when its parts
  came one at a time, each followed by its own EM iterations (why the one-at-a-time order did so much worse there
  was not traced). When the sets would take every part left, the parts run short, and only the sets of a
  quarter of the largest one's size or more are seeded; the round's EM iterations may explain the smaller ones (by
  a new part's motion, or as label 0). On the arm carved from 8 cameras the round seeded the 2192-voxel forearm and
  hand together with an 80-voxel set beside them, which took the last part (accuracy 0.654, 0.750 on decided
  voxels); now the largest set after the forearm's round (398 voxels) takes it (0.867, 0.994).
* **kmeans** -- R k-means clusters of the frame-0 voxels, each tracked.
* **clusters** -- many small k-means clusters tracked together, touching clusters merged by motion down to R, the
  pair whose shared motion misfits their voxels least per voxel first (:func:`merge_clusters`): on long trees of
  small links the staged start can spend a part on half of a rigid link.
* **best** (the default, chosen in :func:`artiseg.core.em.run_em`) -- staged and clusters, each run
  to convergence; the one whose fit decides the larger share of the object's voxels wins
  (:meth:`~artiseg.core.engine.EMEngine.decided_share`).
* a given segmentation (and, optionally, poses): ``fit(init_labels=, init_poses=)``.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import torch
from scipy import ndimage
from torch import Tensor

from ..config.fit import FitConfig, InitMethod
from .engine import EMEngine
from .grid import unravel
from .memory import release_freed
from .mstep import optimize_poses
from .poses import identity_poses, interpolate_poses
from .robust import mad_sigma
from .state import EMState, InitialGuess, select_frames

__all__ = ["Start", "Starts", "farthest_points", "frames_read", "kmeans", "merge_clusters"]

# A track through the frame halfway back (Starts.track) is kept when it fits its last frame better by more than this
# share of the cost, and by more than a residual of _TRACK_FLOOR voxels at every voxel would. Two tracks to the same
# poses differ by rounding: on a 7-link hexapod the body's step of over 4 voxels cost 0.00990724 through the frame
# halfway and 0.00990731 in one solve; a leg's, 0.000171 against 0.000404. The floor keeps the one solve where both
# fit to rounding (a block sliding 5 voxels a stride: 1e-10 against 4e-7, tests/test_start.py).
_TRACK_GAIN = 1e-3
_TRACK_FLOOR = 1e-2
_MOVE_CHUNK = 1 << 20  # (parts x points) distances at a time in _largest_move: 16 MB of float32 with their vectors

log = logging.getLogger("artiseg")

# When the staged start's unexplained regions would take every part left, a round seeds only those of this share of
# the largest one's size or more (Starts.seeds). Measured: on the arm carved from 8 cameras, an 80-voxel region
# beside the 2192-voxel forearm and hand (3.6 %) took the hand's part when seeded with it; one at a time (a share of
# 1) mended that but took the automatic count of the 7-link hexapod at 44^3 from 5 parts to 4 (accuracy 0.948 to
# 0.915), whose 6 legs, alike in size, are fitted with fewer parts than legs at every candidate count; a quarter
# applied to every round (parts short or not) cost the carved 20- and 31-link trees 0.11 and 0.18 of their decided
# voxels, whose small regions are real links.
_SHORT_ROUND_FRACTION = 0.25

# The fewest voxels a region must hold to seed a part (the fewest a part may hold, :func:`artiseg.checks.check_parts`);
# Starts.seeds falls back to it when no region reaches init.min_part_voxels.
_MIN_SEED_VOXELS = 8

_CLUSTER_STEPS = 40  # the cluster start tracks at least this many steps over the sequence


def merge_clusters(
    cost: np.ndarray, touch: np.ndarray, target: int, sizes: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy agglomeration of clusters by motion, down to ``target`` groups.

    Each group may move with the motion of any of its member clusters; merging two groups costs the misfit of the
    best motion of either for both, minus their own, per voxel of the two (with ``sizes``; summed without). The
    touching pair that costs least merges first; a group that touches no other (an empty cluster, an island of
    voxels) may merge with any group.

    Per voxel, a small link whose motion misfits each of its voxels by much is kept apart from a large body whose
    pieces' tracked motions differ by a little on each of many voxels; summed, the small link would be the cheaper
    merge, and the parts left over would cut the body. On the suite's trees from exact volumes (64^3 x 41 frames,
    motion seed 0) the cluster start's fits went from 0.783 to 0.962 of the decided voxels right (20-link creature),
    0.605 to 0.775 (31-link insect) and 0.748 to 0.791 (30-link creature), default options. Of 11 of the four
    robots' 12 scenes (motion seeds 0-2; a1's seed 2 not run) 5 came out the same, and on the others 0.822 to
    0.902 and 0.745 to 0.867 (mini cheetah, seeds 0, 1), 0.684 to 0.803 (a1, seed 1), 0.885 to 0.905 and 0.911
    to 0.905 (panda, seeds 0, 2; accuracy on all voxels 0.803 to 0.818, 0.736 to 0.776), 0.745 to 0.717 (xarm6,
    seed 0). Carved hulls, seed 0: panda, a1 and the mini cheetah the same, xarm6 0.869 to 0.874 (its EPE
    4.2 to 5.9 voxel), the 20-link creature 0.626 to 0.554 on two threads and to 0.797 on one (the summed
    cost: 0.626 on both).

    Args:
        cost: ``(C, C)`` summed misfit of cluster ``c`` (column) under cluster ``m``'s motion (row).
        touch: ``(C, C)`` bool, clusters that share a boundary.
        target: number of groups to keep.
        sizes: ``(C,)`` voxels of each cluster: the merge cost per voxel (None: summed).

    Returns:
        ``(C,)`` the group 0..target-1 of every cluster, and ``(target,)`` the cluster whose motion each group keeps.
    """
    cost = cost.astype(np.float64).copy()
    touch = touch.astype(bool).copy()
    n = cost.shape[1]
    motions = np.eye(n, dtype=bool)  # (motion, group): the motions a group may use
    group = np.arange(n)
    alive = np.ones(n, dtype=bool)
    size = np.ones(n) if sizes is None else sizes.astype(np.float64).copy()
    while alive.sum() > target:
        idx = np.flatnonzero(alive)
        s, m = cost[:, idx], motions[:, idx]
        own = np.where(m, s, np.inf).min(0)
        both = np.where(m[:, :, None] | m[:, None, :], s[:, :, None] + s[:, None, :], np.inf).min(0)
        pairs = np.triu(np.ones((len(idx), len(idx)), dtype=bool), 1)
        near = touch[np.ix_(idx, idx)] & ~np.eye(len(idx), dtype=bool)
        alone = ~near.any(1)
        allowed = pairs & (near | alone[:, None] | alone[None, :])
        delta = np.where(allowed, both - own[:, None] - own[None, :], np.inf)
        if sizes is not None:
            delta = delta / np.maximum(size[idx][:, None] + size[idx][None, :], 1.0)
        i, j = np.unravel_index(int(np.argmin(delta)), delta.shape)
        a, b = idx[i], idx[j]
        cost[:, a] += cost[:, b]
        motions[:, a] |= motions[:, b]
        touch[a] |= touch[b]
        touch[:, a] |= touch[:, b]
        group[group == b] = a
        size[a] += size[b]
        alive[b] = False
    keep = np.flatnonzero(alive)
    labels = np.searchsorted(keep, group)
    pick = np.array([int(np.argmin(np.where(motions[:, g], cost[:, g], np.inf))) for g in keep])
    return labels, pick


def farthest_points(points: Tensor, count: int, first: int | None = None) -> Tensor:
    """``(count,)`` indices of ``count`` points of ``points`` ``(P, 3)`` spread by farthest-point sampling: each the
    point farthest from those taken so far, the first (unless ``first`` is given) the point farthest from the
    centroid. Ties go to the point farthest from the centroid, then to the lowest index: on a grid, distances tie
    often, and a choice by index alone would depend on the order of the grid's axes (only an exact tie on both,
    as under a symmetry of the object, still does)."""
    pts = points.double()
    central = (pts - pts.mean(0)).square().sum(-1)  # (P,) squared distance from the centroid: the tie-break

    def farthest(dist: Tensor) -> int:
        tied = dist >= dist.max() * (1.0 - 1e-12)
        return int(torch.where(tied, central, torch.full_like(central, -1.0)).argmax())

    picked = [farthest(central) if first is None else first]
    nearest = (pts - pts[picked[0]]).square().sum(-1)
    for _ in range(count - 1):
        picked.append(farthest(nearest))
        nearest = torch.minimum(nearest, (pts - pts[picked[-1]]).square().sum(-1))
    return torch.tensor(picked, dtype=torch.long, device=points.device)


def kmeans(points: Tensor, clusters: int, seed: int = 0) -> Tensor:
    """``(P,)`` k-means clusters 0..clusters-1 of points ``(P, 3)``: 50 Lloyd iterations from ``clusters`` centres
    spread by farthest-point sampling (:func:`farthest_points`). With ``seed`` 0 the first centre is the point
    farthest from the centroid, so the clusters depend on the points' positions only, not on the order they come in
    (which a grid's axis order sets); another seed draws the first centre at random."""
    first = None
    if seed:
        gen = torch.Generator(device="cpu").manual_seed(seed)
        first = int(torch.randint(len(points), (1,), generator=gen))
    centres = points[farthest_points(points, clusters, first)]
    for _ in range(50):
        assign = torch.cdist(points, centres).argmin(1)
        centres = torch.stack([points[assign == k].mean(0) if bool((assign == k).any()) else centres[k]
                               for k in range(clusters)])  # fmt: skip
    return torch.cdist(points, centres).argmin(1)


@dataclasses.dataclass(frozen=True)
class Start:
    """What a start hands EM.

    Attributes:
        state: the first :class:`~artiseg.core.state.EMState`, with all R parts.
        method: how it was made (None: from an :class:`~artiseg.core.state.InitialGuess`).
        guessed: the parts the staged start seeded by splitting a part, with nothing left unexplained, or in a
            region under ``init.min_part_voxels`` (0 for the other starts): how doubtful its allocation is (logged).
    """

    state: EMState
    method: InitMethod | None
    guessed: int = 0


class Starts:
    """The starts of one fit, over the fixed data of its EM engine (problem, frames, options); each returns a
    :class:`Start`."""

    def __init__(self, engine: EMEngine) -> None:
        self.engine = engine
        self._box: tuple[tuple[int, int, int], np.ndarray] | None = None  # see _grid

    def track(
        self, rotation: Tensor, translation: Tensor, weights: Tensor, parent: int | None, stride: int | None = None
    ) -> tuple[Tensor, Tensor]:
        """Track new parts ``(T, R', 3, 3)``, ``(T, R', 3)`` over every ``track_stride``-th frame, each frame
        warm-started from the last; ``weights`` ``(R', P)`` are their voxels, ``rotation`` holds the parts
        ``(T, R, 3, 3)`` so far and ``parent`` the part whose motion carries the warm start (None: none);
        ``stride`` overrides ``init.track_stride``.

        A frame whose solve moves some voxel of a part by more than ``init.track_step`` voxels from its warm start
        may have moved too far for one step: it is solved again through the frame halfway back to the last tracked
        one (and so on down, :meth:`_reach`), and that track is kept if the parts fit its last frame better (the
        solver's robust cost summed over the parts, lower beyond rounding: :data:`_TRACK_GAIN`); else the one solve.
        A slow motion costs one solve per stride, as before. A frame between the strides has no EM field
        (:func:`frames_read`): it is solved on the final field, which every frame has."""
        cfg = self.engine.config.init
        targets = select_frames(self.engine.frames, stride or cfg.track_stride).tolist()
        count = weights.shape[0]
        eye = torch.eye(3, dtype=rotation.dtype, device=rotation.device).expand(count, 3, 3)
        path = [(0, eye, rotation.new_zeros(count, 3))]
        for t in targets:
            path += self._reach(rotation, translation, weights, parent, path[-1], t)[0]
        frames = torch.tensor([f for f, _, _ in path], dtype=torch.long, device=rotation.device)
        release_freed()  # the tracked frames' solver batches (artiseg.core.memory)
        return interpolate_poses(
            frames, torch.stack([r for _, r, _ in path]), torch.stack([tr for _, _, tr in path]), self.engine.frames
        )

    def _reach(
        self, rotation: Tensor, translation: Tensor, weights: Tensor, parent: int | None,
        last: tuple[int, Tensor, Tensor], t: int,
    ) -> tuple[list[tuple[int, Tensor, Tensor]], Tensor]:  # fmt: skip
        """Track ``weights``' parts from ``last`` (a frame and its poses ``(R', 3, 3)``, ``(R', 3)``) to frame ``t``
        (:meth:`track`): the frames solved on the way, each with its poses, and the cost of frame ``t``'s solve (a
        0-d tensor: read only where two tracks are compared). The check of a step is one host read."""
        cfg = self.engine.config.init
        p, final = self.engine.problem, self.engine.final_problem
        prev, r0, t0 = last
        if parent is not None:  # carry the last pose along with the parent's motion since the last frame
            pr1, pt1 = rotation[t, parent], translation[t, parent]
            pr0, pt0 = rotation[prev, parent], translation[prev, parent]
            step_r = pr1 @ pr0.T
            step_t = pt1 - step_r @ pt0
            r0, t0 = step_r @ r0, t0 @ step_r.T + step_t
        sub = (p if p.fields.rows[t] >= 0 else final).frame(t)
        r, tr, info = optimize_poses(
            sub, r0[None], t0[None], weights,
            iterations=cfg.track_iterations, min_weight=self.engine.config.pose.min_weight,
            damping=self.engine.config.pose.damping, tol=self.engine.config.pose.tol * self.engine.voxel,
            robust_scale=cfg.robust_scale * self.engine.voxel,
        )  # fmt: skip
        direct = [(t, r[0], tr[0])]
        cost = info.cost.sum()
        limit = cfg.track_step * self.engine.voxel
        if t - prev < 2 or limit <= 0 or _largest_move(r0, t0, r[0], tr[0], p.points, weights > 0) <= limit:
            return direct, cost
        mid = (prev + t) // 2
        first, _ = self._reach(rotation, translation, weights, parent, last, mid)
        second, through = self._reach(rotation, translation, weights, parent, first[-1], t)
        one, two = float(cost), float(through)
        floor = max(_TRACK_GAIN * one, 0.5 * float(weights.sum()) * (_TRACK_FLOOR * self.engine.voxel) ** 2)
        kept = one - two > floor
        log.debug("tracked frame %d moved by over %.3g voxels from its warm start: through frame %d, cost %.6g "
                  "against %.6g, floor %.3g (%s)", t, cfg.track_step, mid, two, one, floor,
                  "kept" if kept else "not kept")  # fmt: skip
        return (first + second, through) if kept else (direct, cost)

    def zscore(self, rotation: Tensor, translation: Tensor, weights: Tensor) -> Tensor:
        """How badly a tracked motion ``(T, 3, 3)``, ``(T, 3)`` explains each voxel: the RMS over the EM frames of
        its residual in units of each frame's robust noise level (1.4826 MAD over the voxels with
        ``weights > 0``), ``(P,)``."""
        fr, problem = self.engine.em_frames, self.engine.em_problem
        mask = weights > 0
        scaled = weights.new_empty((len(fr), len(weights)))  # (F, P), a chunk of frames' fields read at a time
        for span in problem.chunks(len(weights)):
            res = problem.frames(span).residuals(rotation[fr[span], None], translation[fr[span], None])[:, 0]
            sigma = mad_sigma(res[:, mask], dim=1).clamp(min=self.engine.sigma_min)
            scaled[span] = (res / sigma[:, None]) ** 2
        return scaled.mean(0).sqrt()

    def _grid(self, mask: Tensor) -> tuple[np.ndarray, np.ndarray]:
        """A mask ``(P,)`` over the object's voxels as a numpy grid of the object's bounding box and one voxel more
        on each side within the grid, and the voxels' flat indices in it. The distance transform and the connected
        components of :meth:`_compact` and :meth:`_components` are those of the whole grid there: the nearest voxel
        outside a region is no farther than the margin (clamp it to the box), and the components keep their grid
        order. A thin tree's box is a small share of its grid (the 30-link creature at 96^3: 3 %)."""
        if self._box is None:
            index = unravel(self.engine.flat, self.engine.shape).cpu().numpy()
            shape = np.array(self.engine.shape)
            lo = np.maximum(index.min(0) - 1, 0) if len(index) else np.zeros(3, dtype=np.int64)
            hi = np.minimum(index.max(0) + 2, shape) if len(index) else np.ones(3, dtype=np.int64)
            size = tuple(int(v) for v in hi - lo)
            local = index - lo
            self._box = size, (local[:, 0] * size[1] + local[:, 1]) * size[2] + local[:, 2]
        box, flat = self._box
        grid = np.zeros(box[0] * box[1] * box[2], dtype=bool)
        grid[flat] = mask.cpu().numpy()
        return grid.reshape(box), flat

    def _compact(self, region: Tensor) -> Tensor:
        """A compact seed inside ``region`` ``(P,)`` bool: the ball around its deepest voxel (farthest from the
        region's boundary), of radius ``seed_radius`` times that depth. Of voxels equally deep (a region's core often
        holds dozens), the one farthest from the region's centroid: the far end of the deepest core, inside an end
        link, away from the joints a region of several links has near its middle. Taking the first in grid order
        instead would make the seed, and the whole fit, depend on which way the grid's axes run."""
        grid, flat = self._grid(region)
        sp = self.engine.problem.spacing.double().cpu()
        depth = ndimage.distance_transform_edt(grid, sampling=(sp / sp.min()).numpy()).ravel()[flat]  # voxels
        points = self.engine.problem.points
        deepest = np.flatnonzero(depth >= depth.max() * (1.0 - 1e-9))  # the exact distances of a grid tie exactly
        if len(deepest) > 1:
            tied = points[torch.from_numpy(deepest).to(points.device)].double()
            centre = int(deepest[int((tied - points[region].double().mean(0)).norm(dim=-1).argmax())])
        else:
            centre = int(deepest[0])
        dist = (points - points[centre]).norm(dim=-1) / self.engine.voxel
        return region & (dist <= self.engine.config.init.seed_radius * float(depth[centre]))

    def _components(self, mask: Tensor, min_voxels: int, limit: int) -> list[tuple[Tensor, int]]:
        """The ``limit`` largest 26-connected components ``(P,)`` bool of ``mask`` of ``min_voxels`` or more, largest
        first (ties in grid order), each with its voxel count."""
        grid, flat = self._grid(mask)
        comp, count = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
        if not count:
            return []
        sizes = np.bincount(comp.ravel())[1:]
        order = np.argsort(-sizes, kind="stable")
        log.debug("unexplained regions: %s of %d voxels", sizes[order[:8]].tolist(), int(mask.sum()))
        labels = comp.ravel()[flat]
        return [(torch.from_numpy(labels == c + 1).to(mask.device), int(sizes[c])) for c in order[:limit]
                if sizes[c] >= min_voxels]  # fmt: skip

    def seeds(self, state: EMState, limit: int) -> list[tuple[Tensor, int | None, bool]]:
        """The seeds of the next parts, at most ``limit``: for each, voxels ``(P,)`` bool, the part it is attached to
        (None for the first) and whether it is a guess (a split, or a region under the floor). One seed in each
        connected region the parts so far leave unexplained, of ``init.min_part_voxels`` or more, the largest first:
        such regions do not touch, so their parts are seeded and tracked alike whether they come one after another or
        together, and one round of stage iterations follows them all. When the regions would take every part left,
        the parts run short, and only the regions of at least :data:`_SHORT_ROUND_FRACTION` of the largest one's size
        are seeded: a large region is more likely to hold several links that need parts, and the stage iterations
        that follow may explain the small ones (by a new part's motion, or as label 0).

        When no region reaches the floor, the regions of :data:`_MIN_SEED_VOXELS` or more are seeded the same way:
        the floor keeps a round to the regions that stand out, but a region that the parts so far still leave
        unexplained after a round's EM is evidence of a part, where a split is a guess. The 7-link hexapod at 44^3 x
        15 (a 2734-voxel body, legs of 47 to 67 voxels) left two legs' 29 and 25 voxels under its 30-voxel floor, and
        the staged start spent its 6th and 7th parts on splitting the body (accuracy 0.598 and 0.778), against 0.962
        and 0.973 when those regions are seeded. Such seeds count as guesses (:attr:`Start.guessed`, logged with the
        choice of start). With nothing of 8 voxels left unexplained, one guess: the worst-fitting part split at its
        far end."""
        p = state.posterior
        n = p.shape[1]
        if p.shape[0] == 1:
            return [(self._compact(torch.ones(n, dtype=torch.bool, device=p.device)), None, False)]
        min_voxels = max(_MIN_SEED_VOXELS, int(self.engine.config.init.min_part_voxels * n))
        found = self._components(p[0] > 0.5, _MIN_SEED_VOXELS, limit)  # largest first: those at the floor lead
        strong = [(r, size) for r, size in found if size >= min_voxels]
        weak = not strong  # none at the floor: a region under it is still evidence, where a split is a guess
        found = found if weak else strong
        if not found:
            return [self._split(state)]
        if len(found) == limit:  # the parts run short: only regions of a quarter of the largest one's size or more
            found = [(r, size) for r, size in found if size >= _SHORT_ROUND_FRACTION * found[0][1]]
        regions = [r for r, _ in found]
        inside = torch.stack(regions)  # (K, P)
        beside = (self.engine.counts(inside.to(p.dtype)) > 0) & ~inside  # the voxels next to each region
        parents = (beside.to(p.dtype) @ p[1:].T).argmax(1)  # (K,) the part most of them belong to
        pairs = zip(regions, parents.tolist(), strict=True)
        return [(self._compact(region), int(parent), weak) for region, parent in pairs]

    def _split(self, state: EMState) -> tuple[Tensor, int, bool]:
        """Too little is unexplained: split the part that fits worst, at its end farthest from the other parts (a
        chain of two rigid links under one compromise motion fits worst at its far end)."""
        p = state.posterior
        with torch.no_grad():
            own = p[1:].argmax(0)
            mine = self.engine.own_square_residuals(state, own)
            count = torch.bincount(own, minlength=p.shape[0] - 1).clamp(min=1)
            worst = int((torch.bincount(own, weights=mine, minlength=p.shape[0] - 1) / count).argmax())
            inside = own == worst
            pts = self.engine.problem.points
            others = pts[~inside]
            mine_pts = pts[inside]
            if len(others):
                far = torch.cdist(mine_pts, others).amin(1)
            else:
                far = (mine_pts - mine_pts.mean(0)).norm(dim=-1)
            tip = mine_pts[int(far.argmax())]
            extent = float((mine_pts - tip).norm(dim=-1).max())
            ball = (pts - tip).norm(dim=-1) <= self.engine.config.init.split_fraction * extent
        log.info("nothing left unexplained: splitting part %d at its far end", worst + 1)
        return inside & ball, worst, True

    def add_part(self, state: EMState, zscores: list[Tensor], seed: Tensor, parent: int | None) -> EMState:
        """The state with one more part, seeded by ``seed`` ``(P,)`` bool (:meth:`seeds`) and tracked, its warm start
        carried by part ``parent``; ``zscores`` holds the misfit ``(P,)`` of every part started so far, as it was
        tracked, and gains the new part's."""
        weights = seed.to(state.posterior.dtype)
        rot, trans = self.track(state.rotation, state.translation, weights[None], parent)
        rot, trans = rot[:, 0], trans[:, 0]
        # The new part takes the voxels it explains that are unexplained or that it explains better.
        current = state.posterior.argmax(0)
        z = self.zscore(rot, trans, weights)
        take = (z < self.engine.config.init.inlier_threshold) & (current == 0)
        if zscores:
            z_current = torch.stack(zscores).gather(0, (current - 1).clamp(min=0)[None])[0]
            take |= (z < self.engine.config.init.inlier_threshold) & (current > 0) & (z < z_current)
        zscores.append(z)
        lam = state.posterior.clone()
        lam[0] = torch.where(take, torch.zeros_like(lam[0]), lam[0])
        lam[1:] = torch.where(take, torch.zeros_like(lam[1:]), lam[1:])
        lam = torch.cat([lam, take.to(lam.dtype)[None]], dim=0)
        lam = lam / lam.sum(0, keepdim=True).clamp(min=1e-12)
        log.info("part %d seeded with %d voxels (%s)", lam.shape[0] - 1, int(seed.sum()),
                 "the first part" if parent is None else f"attached to part {parent + 1}")  # fmt: skip
        grown = dataclasses.replace(
            state,
            rotation=torch.cat([state.rotation, rot[:, None]], dim=1),
            translation=torch.cat([state.translation, trans[:, None]], dim=1),
            sigma=torch.cat([state.sigma, state.sigma.new_full((self.engine.frames, 1), self.engine.voxel)], dim=1),
            alpha=torch.cat([state.alpha, state.alpha.new_zeros(1)]),
            posterior=lam,
        )
        return grown

    def start_from(self, initial: InitialGuess) -> Start:
        """Start from given labels of the frame-0 voxels and, optionally, the parts' poses; without poses, each
        part's motion is tracked from its voxels."""
        p = self.engine.problem
        labels, rotation, translation = initial.labels, initial.rotation, initial.translation
        lam = torch.nn.functional.one_hot(labels, self.engine.parts + 1).T.to(p.points.dtype)
        if rotation is None or translation is None:
            rot0, trans0 = identity_poses(self.engine.frames, 0, like=p.points)
            rotation, translation = self.track(rot0, trans0, lam[1:], None)
        return Start(self._all_parts(rotation.to(p.points.dtype), translation.to(p.points.dtype), lam), None)

    def _all_parts(self, rotation: Tensor, translation: Tensor, posterior: Tensor) -> EMState:
        """The state of a start that places all R parts at once: their poses ``(T, R, 3, 3)``, ``(T, R, 3)`` and
        posterior ``(R + 1, P)``, unit noise levels, a flat prior."""
        pts = self.engine.problem.points
        return EMState(
            rotation=rotation, translation=translation, sigma=pts.new_full((self.engine.frames, self.engine.parts), self.engine.voxel),
            alpha=pts.new_zeros(self.engine.parts + 1), beta=pts.new_zeros(()), posterior=posterior,
        )  # fmt: skip

    def start(self, method: InitMethod) -> Start:
        """The automatic start ``method`` (STAGED, KMEANS or CLUSTERS; BEST is :func:`~artiseg.core.em.run_em`'s
        choice between two of them)."""
        p = self.engine.problem
        n = p.points.shape[0]
        rot, trans = identity_poses(self.engine.frames, 0, like=p.points)
        state = EMState(
            rotation=rot, translation=trans, sigma=p.points.new_zeros(self.engine.frames, 0),
            alpha=p.points.new_zeros(1), beta=p.points.new_zeros(()),
            posterior=p.points.new_ones(1, n),
        )  # fmt: skip
        if method is InitMethod.KMEANS:
            return Start(self._kmeans_start(state), method)
        if method is InitMethod.CLUSTERS:
            return Start(self._cluster_start(state), method)
        zscores: list[Tensor] = []
        guessed = 0
        while state.posterior.shape[0] <= self.engine.parts:
            for seed, parent, guess in self.seeds(state, self.engine.parts + 1 - state.posterior.shape[0]):
                state = self.add_part(state, zscores, seed, parent)
                guessed += guess
                self.engine.progress(f"part {state.posterior.shape[0] - 1}/{self.engine.parts}")  # a step a part
            for _ in range(self.engine.config.em.stage_iterations):
                state = self.engine.iterate(state, robust=False)
        return Start(state, InitMethod.STAGED, guessed)

    def _kmeans_start(self, state: EMState) -> EMState:
        pts = self.engine.problem.points
        assign = kmeans(self.engine.problem.points, self.engine.parts, self.engine.config.init.seed)
        onehot = torch.nn.functional.one_hot(assign, self.engine.parts).T.to(pts.dtype)
        rot, trans = self.track(state.rotation, state.translation, onehot, None)
        return self._all_parts(rot, trans, torch.cat([torch.zeros_like(pts[:, 0])[None], onehot]))

    def _cluster_start(self, state: EMState) -> EMState:
        """Over-segment the voxels into compact clusters, track every cluster's motion, then merge touching
        clusters, the pair whose shared motion costs least first, until R remain (each keeps the member motion
        that explains it best)."""
        pts = self.engine.problem.points
        n = len(pts)
        clusters = max(self.engine.parts, min(self.engine.config.init.clusters_per_part * self.engine.parts, n // 8))
        assign = kmeans(pts, clusters, self.engine.config.init.seed)
        onehot = torch.nn.functional.one_hot(assign, clusters).T.to(pts.dtype)  # (C, P)
        # Small clusters far down a chain move a lot between tracked frames and nothing carries their warm start:
        # at least _CLUSTER_STEPS steps over the sequence (every frame of a short one), every `track_stride`-th at most.
        stride = _cluster_stride(self.engine.frames, self.engine.config)
        rot, trans = self.track(state.rotation, state.translation, onehot, None, stride=stride)
        fr = self.engine.em_frames
        with torch.no_grad():
            sq = torch.zeros_like(onehot)  # (C motions, P): mean squared residual over the EM frames, frame by frame
            for f in fr.tolist():  # one frame at a time: (C, P) instead of (F, C, P)
                sub = self.engine.problem.frame(f)
                sq += sub.residuals(rot[f : f + 1], trans[f : f + 1])[0] ** 2 / len(fr)
            cost = sq @ onehot.T  # (motions, clusters): summed misfit of each cluster under each motion
            touch = self.engine.counts.touching(assign, clusters)  # (C, C): clusters that share a boundary
        sizes = onehot.sum(1).double().cpu().numpy()
        label, pick = merge_clusters(cost.double().cpu().numpy(), touch.cpu().numpy(), self.engine.parts, sizes)
        lab = torch.from_numpy(label).to(assign.device)[assign]
        lam = torch.cat([pts.new_zeros(1, n), torch.nn.functional.one_hot(lab, self.engine.parts).T.to(pts.dtype)])
        idx = torch.from_numpy(pick).to(rot.device)
        log.info("cluster start: %d clusters merged into %d parts", clusters, self.engine.parts)
        return self._all_parts(rot[:, idx], trans[:, idx], lam)


def _largest_move(rot0: Tensor, trans0: Tensor, rot1: Tensor, trans1: Tensor, points: Tensor, inside: Tensor) -> float:
    """How far two poses of each part ``(R', 3, 3)``, ``(R', 3)`` put its voxels apart: the largest distance over
    the points ``(P, 3)`` that ``inside`` ``(R', P)`` gives each part (world units; one host read). The parts are
    taken :data:`_MOVE_CHUNK` points at a time: the cluster start tracks some 5 R clusters at once."""
    largest = points.new_zeros(())
    step = max(1, _MOVE_CHUNK // max(points.shape[0], 1))
    for k in range(0, rot0.shape[0], step):
        turn, shift = rot1[k : k + step] - rot0[k : k + step], trans1[k : k + step] - trans0[k : k + step]
        apart = (points @ turn.transpose(-1, -2) + shift.unsqueeze(-2)).norm(dim=-1)  # (chunk, P)
        largest = torch.maximum(largest, torch.where(inside[k : k + step], apart, torch.zeros_like(apart)).amax())
    return float(largest)


def _cluster_stride(frames: int, config: FitConfig) -> int:
    """The cluster start's tracking stride: ``init.track_stride``, shortened so that a sequence of ``frames`` frames
    gives at least :data:`_CLUSTER_STEPS` steps."""
    return max(1, min(config.init.track_stride, (frames - 1) // _CLUSTER_STEPS))


def frames_read(frames: int, config: FitConfig) -> list[int]:
    """The frames of a ``frames``-frame sequence whose EM fields the starts and EM read (frame 0, EM's frames, the
    tracked ones): the only ones a fit keeps (:func:`artiseg.core.distance.fit_fields`)."""
    strides = {config.em.frame_stride, config.init.track_stride, _cluster_stride(frames, config)}
    picked = {0}
    for stride in strides:
        picked.update(select_frames(frames, stride).tolist())
    return sorted(t for t in picked if t < frames)
