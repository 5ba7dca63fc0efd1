r"""The EM algorithm over a whole sequence: staged start, joint EM, final refinement.

The paper solves pairs (frame 0, frame n) and integrates their evidence into one segmentation of frame 0.
artiseg does this integration inside every E-step: the labels live on frame 0's voxels, each frame ``t``
contributes the evidence of its pair (frame 0, frame t), and the posterior combines all pairs with the MRF
prior (:mod:`artiseg.likelihood`, :mod:`artiseg.estep`). Given the posterior the frames decouple, so the
M-step solves every (frame, part) motion at once, batched (:mod:`artiseg.mstep`).

With every part at the identity EM cannot tell the parts apart, so the parts are started one at a time
(``InitMethod.STAGED``):

1. One part for the whole object is tracked frame to frame (each tracked frame warm-started from the last,
   with Cauchy weights so it locks onto the dominant motion); a few EM iterations follow, in which label 0
   takes the voxels that this one motion does not explain.
2. The largest 26-connected set of unexplained voxels seeds the next part (when too few voxels are
   unexplained, the worst-fitting ones do). Its motion is tracked the same way, each frame warm-started by
   carrying its last pose along with the motion of the part it is attached to; a few EM iterations follow.
3. Repeat until there are R parts; then EM to convergence, and a last refinement of every frame's poses.

On long trees of small links the staged start can spend a part on half of a rigid link. The cluster start
(``InitMethod.CLUSTERS``) over-segments the voxels into many k-means clusters, tracks them all at once and merges
touching clusters by motion (:func:`merge_clusters`). ``InitMethod.BEST`` (the default) runs the staged start and,
when two of its touching parts move within ``init.redundant`` voxels of each other, the cluster start as well,
keeping the start whose touching parts move more distinctly (:meth:`_Engine.distinctness`).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable

import numpy as np
import torch
from scipy import ndimage
from torch import Tensor

from .config import FitConfig, InitMethod
from .estep import e_step
from .likelihood import frame_weights, hull_loglik, integrate_frames, outlier_loglik, robust_loglik
from .mrf import NeighbourCounts
from .mstep import PoseProblem, PoseStepInfo, optimize_poses, update_mrf, update_sigma
from .poses import identity_poses, interpolate_poses

__all__ = ["EMState", "merge_clusters", "run_em", "select_frames"]

log = logging.getLogger("artiseg")


@dataclasses.dataclass
class EMState:
    """Everything EM estimates.

    Attributes:
        rotation: ``(T, K, 3, 3)``; translation: ``(T, K, 3)``: ``frame_from_ref`` of every part.
        sigma: ``(T, K)`` noise levels (world units).
        alpha: ``(K + 1,)``; beta: scalar: MRF parameters.
        posterior: ``(K + 1, P)`` over label 0 and the parts.
        history: one dict per EM iteration (stage, parts, label changes, beta, expected log-likelihood).
        frame_info: the last pose solve over all frames.
        loglik: ``(T,)`` expected log-likelihood of each frame's evidence under the final posterior.
        converged: EM stopped because labels stopped changing.
        inlier: ``(F, K, P)`` inlier responsibilities of the EM frames (robust likelihood), or None.
    """

    rotation: Tensor
    translation: Tensor
    sigma: Tensor
    alpha: Tensor
    beta: Tensor
    posterior: Tensor
    history: list[dict[str, float]] = dataclasses.field(default_factory=list)
    frame_info: PoseStepInfo | None = None
    loglik: Tensor | None = None
    converged: bool = False
    inlier: Tensor | None = None


def merge_clusters(cost: np.ndarray, touch: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Greedy agglomeration of clusters by motion, down to ``target`` groups.

    Each group may move with the motion of any of its member clusters; merging two groups costs the misfit of the
    best motion of either for both, minus their own. The touching pair that costs least merges first; a group
    that touches no other (an empty cluster, an island of voxels) may merge with any group.

    Args:
        cost: ``(C, C)`` summed misfit of cluster ``c`` (column) under cluster ``m``'s motion (row).
        touch: ``(C, C)`` bool, clusters that share a boundary.
        target: number of groups to keep.

    Returns:
        ``(C,)`` the group 0..target-1 of every cluster, and ``(target,)`` the cluster whose motion each group keeps.
    """
    cost = cost.astype(np.float64).copy()
    touch = touch.astype(bool).copy()
    n = cost.shape[1]
    motions = np.eye(n, dtype=bool)  # (motion, group): the motions a group may use
    group = np.arange(n)
    alive = np.ones(n, dtype=bool)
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
        i, j = np.unravel_index(int(np.argmin(delta)), delta.shape)
        a, b = idx[i], idx[j]
        cost[:, a] += cost[:, b]
        motions[:, a] |= motions[:, b]
        touch[a] |= touch[b]
        touch[:, a] |= touch[:, b]
        group[group == b] = a
        alive[b] = False
    keep = np.flatnonzero(alive)
    labels = np.searchsorted(keep, group)
    pick = np.array([int(np.argmin(np.where(motions[:, g], cost[:, g], np.inf))) for g in keep])
    return labels, pick


def select_frames(frames: int, stride: int, *, device: torch.device | None = None) -> Tensor:
    """Frames ``1..T-1`` every ``stride``-th, the last always included: ``(F,)`` long."""
    idx = list(range(stride, frames, stride))
    if not idx or idx[-1] != frames - 1:
        idx.append(frames - 1)
    return torch.tensor(idx, dtype=torch.long, device=device)


class _Engine:
    """One fit's fixed data and the steps of EM over it."""

    def __init__(
        self,
        problem: PoseProblem,
        flat: Tensor,
        shape: tuple[int, int, int],
        parts: int,
        config: FitConfig,
        voxel: float,
        progress: Callable[[str], None] | None,
        final_problem: PoseProblem | None = None,
    ) -> None:
        self.problem = problem
        self.final_problem = final_problem or problem
        self.flat, self.shape = flat, shape
        self.parts = parts
        self.config = config
        self.voxel = voxel
        self.frames = int(problem.fields.shape[0])
        self.counts = NeighbourCounts(flat, shape).to(problem.points.device)
        self.outlier = outlier_loglik(config.model.outlier_width, voxel)
        self.sigma_min = config.model.sigma_min * voxel
        self.progress = progress or (lambda _: None)
        dev = problem.points.device
        self.em_frames = select_frames(self.frames, config.em.frame_stride, device=dev)
        self.em_problem = self._subproblem(self.em_frames)
        self.zscores: list[Tensor] = []  # (P,) misfit of every part started so far, as it was tracked

    def _subproblem(self, frames: Tensor, problem: PoseProblem | None = None) -> PoseProblem:
        p = problem or self.problem
        if len(frames) == self.frames - 1:  # all frames but 0: a view, no copy
            fields = p.fields[1:]
        else:
            fields = p.fields[frames]
        return PoseProblem(fields, p.points, p.ref_values, p.spacing, p.origin)

    # -- one EM iteration on the EM frames ---------------------------------------------------------------
    def iterate(self, state: EMState, *, robust: bool = True) -> EMState:
        """One EM iteration; ``robust=False`` uses the plain Gaussian (the staged start)."""
        cfg = self.config
        fr = self.em_frames
        eps = cfg.model.frame_outlier if robust else 0.0
        rot, trans = state.rotation[fr], state.translation[fr]
        with torch.no_grad():
            res = self.em_problem.residuals(rot, trans)
            inlier = state.inlier if state.inlier is not None and eps > 0 else None
            if robust:
                w_sigma = state.posterior[1:] if inlier is None else state.posterior[1:] * inlier
                sigma = update_sigma(res, w_sigma, self.sigma_min)
            else:  # staged start: a robust noise level, so that a part does not creep into its neighbours
                sigma = self._robust_sigma(res, state.posterior)
            ll, inlier = robust_loglik(res, sigma, eps, self.outlier)
            evidence = self._integrate(ll, res, self.em_problem)
            lam, kappa = e_step(
                evidence, state.alpha, state.beta, self.counts, state.posterior, sweeps=cfg.model.mrf_sweeps
            )
        alpha, beta = update_mrf(lam, kappa, state.alpha, state.beta, beta_max=cfg.model.beta_max)
        new_rot, new_trans, _ = optimize_poses(
            self.em_problem, rot, trans, lam[1:],
            optimizer=cfg.pose.optimizer, iterations=cfg.pose.iterations,
            min_weight=cfg.pose.min_weight, damping=cfg.pose.damping, lr=cfg.pose.lr,
            tol=cfg.pose.tol * self.voxel, frame_weights=inlier if eps > 0 else None,
        )  # fmt: skip
        rotation, translation = state.rotation.clone(), state.translation.clone()
        rotation[fr], translation[fr] = new_rot, new_trans
        full_sigma = state.sigma.clone()
        full_sigma[fr] = sigma
        change = float((lam.argmax(0) != state.posterior.argmax(0)).float().mean())
        expected = float((lam * evidence).sum())
        history = [*state.history, {"parts": float(lam.shape[0] - 1), "label_change": change,
                                    "beta": float(beta), "expected_loglik": expected}]  # fmt: skip
        return dataclasses.replace(
            state, rotation=rotation, translation=translation, sigma=full_sigma, alpha=alpha, beta=beta,
            posterior=lam, history=history, inlier=inlier if eps > 0 else None,
        )  # fmt: skip

    def _robust_sigma(self, res: Tensor, posterior: Tensor) -> Tensor:
        """``(F, K)``: 1.4826 times the median absolute residual over each part's voxels (posterior > 0.5)."""
        own = posterior[1:] > 0.5
        out = []
        for k in range(res.shape[1]):
            r = res[:, k, own[k]] if bool(own[k].any()) else res[:, k]
            out.append(1.4826 * r.abs().median(dim=1).values)
        return torch.stack(out, dim=1).clamp(min=self.sigma_min)

    def _integrate(self, ll: Tensor, res: Tensor, problem: PoseProblem) -> Tensor:
        """The evidence ``(K + 1, P)`` of the frames' log-likelihoods ``ll`` and residuals ``res`` ``(F, K, P)``
        on ``problem``: the weighted sum over frames, plus the parts' hull consistency."""
        m = self.config.model
        weights = frame_weights(ll.shape[0], m.evidence_frames, like=ll)
        evidence = integrate_frames(ll, self.outlier, weights)
        hull = hull_loglik(
            res + problem.ref_values, m.hull_margin * self.voxel, m.hull_penalty, self.frames - 1, m.hull_tolerance
        )
        return torch.cat([evidence[:1], evidence[1:] + hull])

    # -- tracking one part through the frames ------------------------------------------------------------
    def track(
        self, rotation: Tensor, translation: Tensor, weights: Tensor, parent: int | None, stride: int | None = None
    ) -> tuple[Tensor, Tensor]:
        """Track new parts ``(T, K', 3, 3)``, ``(T, K', 3)`` over every ``track_stride``-th frame, each frame
        warm-started from the last; ``weights`` ``(K', P)`` are their voxels, ``rotation`` holds the parts
        ``(T, K, 3, 3)`` so far and ``parent`` the part whose motion carries the warm start (None: none);
        ``stride`` overrides ``init.track_stride``."""
        cfg = self.config.init
        p = self.problem
        frames = select_frames(self.frames, stride or cfg.track_stride, device=p.points.device)
        count = weights.shape[0]
        rot_k = [torch.eye(3, dtype=rotation.dtype, device=rotation.device).expand(count, 3, 3)]
        trans_k = [rotation.new_zeros(count, 3)]
        prev = 0
        for t in frames.tolist():
            r0, t0 = rot_k[-1], trans_k[-1]
            if parent is not None:  # carry the last pose along with the parent's motion since the last frame
                pr1, pt1 = rotation[t, parent], translation[t, parent]
                pr0, pt0 = rotation[prev, parent], translation[prev, parent]
                step_r = pr1 @ pr0.T
                step_t = pt1 - step_r @ pt0
                r0, t0 = step_r @ r0, t0 @ step_r.T + step_t
            sub = PoseProblem(p.fields[t : t + 1], p.points, p.ref_values, p.spacing, p.origin)
            r, tr, _ = optimize_poses(
                sub, r0[None], t0[None], weights,
                iterations=cfg.track_iterations, min_weight=self.config.pose.min_weight,
                damping=self.config.pose.damping, tol=self.config.pose.tol * self.voxel,
                robust_scale=cfg.robust_scale * self.voxel,
            )  # fmt: skip
            rot_k.append(r[0])
            trans_k.append(tr[0])
            prev = t
        known = torch.cat([frames.new_zeros(1), frames])
        return interpolate_poses(known, torch.stack(rot_k), torch.stack(trans_k), self.frames)

    def zscore(self, rotation: Tensor, translation: Tensor, weights: Tensor) -> Tensor:
        """How badly a tracked motion ``(T, 3, 3)``, ``(T, 3)`` explains each voxel: the RMS over the EM frames of
        its residual in units of each frame's robust noise level (1.4826 MAD over the voxels with
        ``weights > 0``), ``(P,)``."""
        fr = self.em_frames
        res = self.em_problem.residuals(rotation[fr, None], translation[fr, None])[:, 0]  # (F, P)
        mask = weights > 0
        mad = res[:, mask].abs().median(dim=1).values
        sigma = (1.4826 * mad).clamp(min=self.sigma_min)
        return ((res / sigma[:, None]) ** 2).mean(0).sqrt()

    def _grid(self, mask: Tensor) -> tuple[np.ndarray, np.ndarray]:
        """A mask ``(P,)`` over the object's voxels as a ``(D, H, W)`` numpy grid, and the voxels' flat indices."""
        grid = np.zeros(self.shape[0] * self.shape[1] * self.shape[2], dtype=bool)
        flat = self.flat.cpu().numpy()
        grid[flat] = mask.cpu().numpy()
        return grid.reshape(self.shape), flat

    def _compact(self, region: Tensor) -> Tensor:
        """A compact seed inside ``region`` ``(P,)`` bool: the ball around its deepest voxel (farthest from the
        region's boundary), of radius ``seed_radius`` times that depth."""
        grid, flat = self._grid(region)
        sp = self.problem.spacing.double().cpu()
        depth = ndimage.distance_transform_edt(grid, sampling=(sp / sp.min()).numpy()).ravel()[flat]  # voxels
        centre = int(np.argmax(depth))
        points = self.problem.points
        dist = (points - points[centre]).norm(dim=-1) / self.voxel
        return region & (dist <= self.config.init.seed_radius * float(depth[centre]))

    def _largest_component(self, mask: Tensor, min_voxels: int) -> Tensor | None:
        """The largest 26-connected component ``(P,)`` bool of ``mask``, or None if it is under ``min_voxels``."""
        grid, flat = self._grid(mask)
        comp, count = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
        if not count:
            return None
        sizes = np.bincount(comp.ravel())[1:]
        best = int(sizes.argmax()) + 1
        log.debug("largest region: %d of %d voxels", int(sizes[best - 1]), int(mask.sum()))
        if sizes[best - 1] < min_voxels:
            return None
        return torch.from_numpy(comp.ravel()[flat] == best).to(mask.device)

    def seed(self, state: EMState) -> tuple[Tensor, int | None]:
        """Voxels ``(P,)`` bool that seed the next part, and the part it is attached to (None for the first)."""
        p = state.posterior
        n = p.shape[1]
        if p.shape[0] == 1:
            return self._compact(torch.ones(n, dtype=torch.bool, device=p.device)), None
        min_voxels = max(8, int(self.config.init.min_part_voxels * n))
        region = self._largest_component(p[0] > 0.5, min_voxels)
        if region is None:
            # Too little is unexplained: split the part that fits worst, at its end farthest from the other parts
            # (a chain of two rigid links under one compromise motion fits worst at its far end).
            with torch.no_grad():
                fr = self.em_frames
                res = self.em_problem.residuals(state.rotation[fr], state.translation[fr])
                err = (res**2).mean(0)  # (K, P)
                own = p[1:].argmax(0)
                mine = err.gather(0, own[None])[0]
                count = torch.bincount(own, minlength=p.shape[0] - 1).clamp(min=1)
                worst = int((torch.bincount(own, weights=mine, minlength=p.shape[0] - 1) / count).argmax())
                inside = own == worst
                pts = self.problem.points
                others = pts[~inside]
                mine_pts = pts[inside]
                if len(others):
                    far = torch.cdist(mine_pts, others).amin(1)
                else:
                    far = (mine_pts - mine_pts.mean(0)).norm(dim=-1)
                tip = mine_pts[int(far.argmax())]
                extent = float((mine_pts - tip).norm(dim=-1).max())
                ball = (pts - tip).norm(dim=-1) <= self.config.init.split_fraction * extent
            log.info("nothing left unexplained: splitting part %d at its far end", worst + 1)
            return inside & ball, worst
        seed = self._compact(region)
        touching = self.counts(region.to(p.dtype)[None])[0] > 0
        mass = (p[1:] * (touching & ~region).to(p.dtype)).sum(1)
        return seed, int(mass.argmax())

    def add_part(self, state: EMState) -> EMState:
        seed, parent = self.seed(state)
        weights = seed.to(state.posterior.dtype)
        rot, trans = self.track(state.rotation, state.translation, weights[None], parent)
        rot, trans = rot[:, 0], trans[:, 0]
        # The new part takes the voxels it explains that are unexplained or that it explains better.
        current = state.posterior.argmax(0)
        z = self.zscore(rot, trans, weights)
        take = (z < self.config.init.inlier_threshold) & (current == 0)
        if self.zscores:
            z_current = torch.stack(self.zscores).gather(0, (current - 1).clamp(min=0)[None])[0]
            take |= (z < self.config.init.inlier_threshold) & (current > 0) & (z < z_current)
        self.zscores.append(z)
        lam = state.posterior.clone()
        lam[0] = torch.where(take, torch.zeros_like(lam[0]), lam[0])
        lam[1:] = torch.where(take, torch.zeros_like(lam[1:]), lam[1:])
        lam = torch.cat([lam, take.to(lam.dtype)[None]], dim=0)
        lam = lam / lam.sum(0, keepdim=True).clamp(min=1e-12)
        log.info("part %d seeded with %d voxels (attached to part %s)", lam.shape[0] - 1, int(seed.sum()),
                 None if parent is None else parent + 1)  # fmt: skip
        return dataclasses.replace(
            state,
            rotation=torch.cat([state.rotation, rot[:, None]], dim=1),
            translation=torch.cat([state.translation, trans[:, None]], dim=1),
            sigma=torch.cat([state.sigma, state.sigma.new_full((self.frames, 1), self.voxel)], dim=1),
            alpha=torch.cat([state.alpha, state.alpha.new_zeros(1)]),
            posterior=lam,
        )

    def start_from(self, labels: Tensor, rotation: Tensor | None, translation: Tensor | None) -> EMState:
        """Start from given labels ``(P,)`` (0..K) of the frame-0 voxels and, optionally, the parts' poses
        ``(T, K, 3, 3)``, ``(T, K, 3)``; without poses, each part's motion is tracked from its voxels."""
        p = self.problem
        lam = torch.nn.functional.one_hot(labels, self.parts + 1).T.to(p.points.dtype)
        if rotation is None or translation is None:
            rot0, trans0 = identity_poses(self.frames, 0, like=p.points)
            rotation, translation = self.track(rot0, trans0, lam[1:], None)
        return self._all_parts(rotation.to(p.points.dtype), translation.to(p.points.dtype), lam)

    def _all_parts(self, rotation: Tensor, translation: Tensor, posterior: Tensor) -> EMState:
        """The state of a start that places all R parts at once: their poses ``(T, R, 3, 3)``, ``(T, R, 3)`` and
        posterior ``(R + 1, P)``, unit noise levels, a flat prior."""
        pts = self.problem.points
        return EMState(
            rotation=rotation, translation=translation, sigma=pts.new_full((self.frames, self.parts), self.voxel),
            alpha=pts.new_zeros(self.parts + 1), beta=pts.new_zeros(()), posterior=posterior,
        )  # fmt: skip

    def start(self, method: InitMethod) -> EMState:
        p = self.problem
        n = p.points.shape[0]
        rot, trans = identity_poses(self.frames, 0, like=p.points)
        state = EMState(
            rotation=rot, translation=trans, sigma=p.points.new_zeros(self.frames, 0),
            alpha=p.points.new_zeros(1), beta=p.points.new_zeros(()),
            posterior=p.points.new_ones(1, n),
        )  # fmt: skip
        if method is InitMethod.KMEANS:
            return self._kmeans_start(state)
        if method is InitMethod.CLUSTERS:
            return self._cluster_start(state)
        self.zscores = []
        for k in range(self.parts):
            state = self.add_part(state)
            self.progress(f"part {k + 1}/{self.parts}")
            for _ in range(self.config.em.stage_iterations):
                state = self.iterate(state, robust=False)
        return state

    def _touching(self, onehot: Tensor) -> Tensor:
        """``(K, K)`` bool: which of the voxel sets ``onehot`` ``(K, P)`` share a 26-neighbour boundary."""
        return (onehot @ (self.counts(onehot) > 0).to(onehot.dtype).T) > 0

    def distinctness(self, state: EMState) -> float:
        """How distinct the motions of touching parts are: the smallest, over touching pairs, of the RMS distance
        (voxels) between where the two parts' motions carry the pair's voxels, over the EM frames. Near 0: two
        parts that move as one (a part wasted on half of a rigid body)."""
        fr = self.em_frames
        lam = state.posterior
        own = lam.argmax(0) - 1
        k = lam.shape[0] - 1
        pts = self.problem.points
        rot, trans = state.rotation[fr], state.translation[fr]
        onehot = torch.nn.functional.one_hot(own + 1, k + 1).T[1:].to(pts.dtype)  # (K, P), label 0 dropped
        touch = self._touching(onehot)
        best = float("inf")
        for a in range(k):
            for b in range(a + 1, k):
                if not bool(touch[a, b]):
                    continue
                sel = pts[(own == a) | (own == b)]
                gap = (rot[:, a] - rot[:, b]) @ sel.T + (trans[:, a] - trans[:, b])[:, :, None]  # (F, 3, n)
                best = min(best, float((gap.norm(dim=1) / self.voxel).pow(2).mean().sqrt()))
        return best

    def _kmeans(self, clusters: int) -> Tensor:
        """``(P,)`` k-means clusters 0..clusters-1 of the frame-0 voxels' positions."""
        pts = self.problem.points
        gen = torch.Generator(device="cpu").manual_seed(self.config.init.seed)
        centres = pts[torch.randperm(len(pts), generator=gen)[:clusters].to(pts.device)]
        for _ in range(50):
            assign = torch.cdist(pts, centres).argmin(1)
            centres = torch.stack([pts[assign == k].mean(0) if bool((assign == k).any()) else centres[k]
                                   for k in range(clusters)])  # fmt: skip
        return torch.cdist(pts, centres).argmin(1)

    def _kmeans_start(self, state: EMState) -> EMState:
        pts = self.problem.points
        assign = self._kmeans(self.parts)
        onehot = torch.nn.functional.one_hot(assign, self.parts).T.to(pts.dtype)
        rot, trans = self.track(state.rotation, state.translation, onehot, None)
        return self._all_parts(rot, trans, torch.cat([torch.zeros_like(pts[:, 0])[None], onehot]))

    def _cluster_start(self, state: EMState) -> EMState:
        """Over-segment the voxels into compact clusters, track every cluster's motion, then merge touching
        clusters, the pair whose shared motion costs least first, until R remain (each keeps the member motion
        that explains it best)."""
        pts = self.problem.points
        n = len(pts)
        clusters = max(self.parts, min(self.config.init.clusters_per_part * self.parts, n // 8))
        assign = self._kmeans(clusters)
        onehot = torch.nn.functional.one_hot(assign, clusters).T.to(pts.dtype)  # (C, P)
        # Small clusters far down a chain move a lot between frames and nothing carries their warm start: every frame.
        rot, trans = self.track(state.rotation, state.translation, onehot, None, stride=1)
        fr = self.em_frames
        with torch.no_grad():
            sq = torch.zeros_like(onehot)  # (C motions, P): mean squared residual over the EM frames, frame by frame
            for f in fr.tolist():  # one frame at a time: (C, P) instead of (F, C, P)
                sub = PoseProblem(self.problem.fields[f : f + 1], pts, self.problem.ref_values, self.problem.spacing,
                                  self.problem.origin)  # fmt: skip
                sq += sub.residuals(rot[f : f + 1], trans[f : f + 1])[0] ** 2 / len(fr)
            cost = sq @ onehot.T  # (motions, clusters): summed misfit of each cluster under each motion
            touch = self._touching(onehot)  # (C, C)
        label, pick = merge_clusters(cost.double().cpu().numpy(), touch.cpu().numpy(), self.parts)
        lab = torch.from_numpy(label).to(assign.device)[assign]
        lam = torch.cat([pts.new_zeros(1, n), torch.nn.functional.one_hot(lab, self.parts).T.to(pts.dtype)])
        idx = torch.from_numpy(pick).to(rot.device)
        log.info("cluster start: %d clusters merged into %d parts", clusters, self.parts)
        return self._all_parts(rot[:, idx], trans[:, idx], lam)

    def finish(self, state: EMState) -> EMState:
        """Refine every frame's poses with the final posterior and integrate the evidence of all frames."""
        cfg = self.config
        p = self.problem
        rot, trans = state.rotation, state.translation
        if len(self.em_frames) != self.frames - 1:
            known = torch.cat([self.em_frames.new_zeros(1), self.em_frames])
            rot, trans = interpolate_poses(known, rot[known], trans[known], self.frames)
        every = select_frames(self.frames, 1, device=p.points.device)
        sub = self._subproblem(every, self.final_problem)
        eps = cfg.model.frame_outlier
        with torch.no_grad():
            res = sub.residuals(rot[1:], trans[1:])
            sigma = update_sigma(res, state.posterior[1:], self.sigma_min)
            _, inlier = robust_loglik(res, sigma, eps, self.outlier)
        r, t, info = optimize_poses(
            sub, rot[1:], trans[1:], state.posterior[1:],
            optimizer=cfg.pose.optimizer, iterations=cfg.pose.final_iterations, min_weight=cfg.pose.min_weight,
            damping=cfg.pose.damping, lr=cfg.pose.lr, tol=cfg.pose.tol * self.voxel,
            frame_weights=inlier if eps > 0 else None,
        )  # fmt: skip
        rot, trans = rot.clone(), trans.clone()
        rot[1:], trans[1:] = r, t
        with torch.no_grad():
            res = sub.residuals(r, t)
            sigma = update_sigma(res, state.posterior[1:] * inlier, self.sigma_min)
            ll, _ = robust_loglik(res, sigma, eps, self.outlier)
            evidence = self._integrate(ll, res, sub)
            lam, _ = e_step(
                evidence, state.alpha, state.beta, self.counts, state.posterior, sweeps=cfg.model.mrf_sweeps
            )
            per_frame = torch.einsum("rp,trp->t", lam[1:], ll) + lam[0].sum() * self.outlier
        full_sigma = torch.cat([sigma.new_full((1, sigma.shape[1]), self.sigma_min), sigma])
        zeros = info.iterations.new_zeros(1, info.iterations.shape[1])
        frame_info = PoseStepInfo(
            torch.cat([zeros, info.iterations]),
            torch.cat([zeros.bool() | True, info.converged]),
            torch.cat([info.cost.new_zeros(1, info.cost.shape[1]), info.cost]),
        )
        return dataclasses.replace(
            state, rotation=rot, translation=trans, sigma=full_sigma, posterior=lam, frame_info=frame_info,
            loglik=torch.cat([per_frame.new_zeros(1), per_frame]),
        )  # fmt: skip


def run_em(
    problem: PoseProblem,
    flat: Tensor,
    shape: tuple[int, int, int],
    parts: int,
    config: FitConfig,
    *,
    voxel: float,
    progress: Callable[[str], None] | None = None,
    timings: dict[str, float] | None = None,
    final_problem: PoseProblem | None = None,
    initial: tuple[Tensor, Tensor | None, Tensor | None] | None = None,
) -> EMState:
    """Run the whole EM fit.

    Args:
        problem: signed distance of all frames ``(T, D, H, W)`` and the frame-0 object voxels ``(P, 3)``.
        flat: ``(P,)`` flat grid indices of those voxels; shape: ``(D, H, W)``.
        parts: R.
        config: options.
        voxel: the smallest spacing (lengths in the options are multiples of it).
        progress: called with a short status after each stage and iteration.
        timings: filled with seconds per stage (``start``, ``em``, ``finish``).
        final_problem: the same voxels on less smoothed fields, for the last refinement and posterior (default:
            ``problem``).
        initial: start from these labels ``(P,)`` of the voxels and, optionally, poses ``(T, R, 3, 3)``,
            ``(T, R, 3)`` (relative to the problem's origin) instead of the automatic start (``init.method``).

    Returns:
        The final :class:`EMState` with ``R`` parts.
    """
    timings = timings if timings is not None else {}
    timings["start"] = timings["em"] = 0.0
    engine = _Engine(problem, flat, shape, parts, config, voxel, progress, final_problem)
    method = config.init.method
    state = _start_and_converge(engine, InitMethod.STAGED if method is InitMethod.BEST else method, initial, timings)
    if method is InitMethod.BEST and initial is None and parts > 1:
        # The staged start can spend a part on half of a rigid link of a long tree (its own motion fits the noise,
        # so the likelihood is no judge): when two touching parts move within `init.redundant` voxels of each
        # other, the clusters start is tried too, and the start whose touching parts move more distinctly wins.
        distinct = engine.distinctness(state)
        log.info("start staged: touching parts move at least %.2f voxel apart", distinct)
        if distinct < config.init.redundant:
            other = _start_and_converge(engine, InitMethod.CLUSTERS, None, timings)
            other_distinct = engine.distinctness(other)
            log.info("start clusters: touching parts move at least %.2f voxel apart", other_distinct)
            if other_distinct > distinct:
                state = other
    tic = time.perf_counter()
    state = engine.finish(state)
    timings["finish"] = time.perf_counter() - tic
    return state


def _start_and_converge(
    engine: _Engine, method: InitMethod, initial: tuple[Tensor, Tensor | None, Tensor | None] | None,
    timings: dict[str, float],
) -> EMState:  # fmt: skip
    """One start (``initial`` if given, else ``method``) and EM from it; adds to ``timings``."""
    tic = time.perf_counter()
    state = engine.start(method) if initial is None else engine.start_from(*initial)
    timings["start"] += time.perf_counter() - tic
    tic = time.perf_counter()
    state = _converge(engine, state)
    timings["em"] += time.perf_counter() - tic
    return state


def _converge(engine: _Engine, state: EMState) -> EMState:
    """EM iterations until labels stop changing (or ``em.iterations``)."""
    for it in range(engine.config.em.iterations):
        state = engine.iterate(state)
        change = state.history[-1]["label_change"]
        engine.progress(f"EM {it + 1}: {change:.2e} of labels changed")
        log.debug("EM iteration %d: %s", it + 1, state.history[-1])
        if change < engine.config.em.tol:
            state.converged = True
            break
    return state
