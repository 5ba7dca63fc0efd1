r"""The EM algorithm over a whole sequence: a start, joint EM, final refinement.

The paper solves pairs (frame 0, frame n) and integrates their evidence into one segmentation of frame 0.
artiseg does this integration inside every E-step: the labels live on frame 0's voxels, each frame ``t``
contributes the evidence of its pair (frame 0, frame t), and the posterior combines all pairs with the MRF
prior (:mod:`artiseg.core.likelihood`, :mod:`artiseg.core.estep`). Given the posterior the frames decouple, so the
M-step solves every (frame, part) motion at once, batched (:mod:`artiseg.core.mstep`).

EM needs the parts started apart (:mod:`artiseg.core.starts`); :func:`run_em` starts them (``init.method``; ``best``
runs a second start when the first had to guess parts, and keeps the one EM ends higher on), runs EM to
convergence, and refines every frame's poses once more with the final posterior.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable

import torch
from torch import Tensor

from ..config.fit import FitConfig, HullFinal, InitMethod
from .estep import e_step
from .likelihood import frame_weights, hull_loglik, integrate_frames, outlier_loglik, robust_loglik
from .mrf import NeighbourCounts
from .mstep import PoseProblem, PoseStepInfo, cheapest_starts, optimize_poses, update_mrf, update_sigma
from .poses import interpolate_poses, neighbour_poses
from .starts import Starts
from .state import EMState, select_frames

__all__ = ["EMState", "run_em", "select_frames"]

log = logging.getLogger("artiseg")

_GUESSES = 2  # init.method=best: the cluster start runs too when the staged start guessed this many parts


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
        if config.model.hull_final is HullFinal.STRICT and config.model.hull_penalty <= 0:
            log.warning("model.hull_final=strict does nothing while the hull term is off (model.hull_penalty=0); "
                        "it is for visual hulls: FitConfig.for_hulls(), artiseg fit --hulls")  # fmt: skip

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

    def _integrate(self, ll: Tensor, res: Tensor, problem: PoseProblem, *, final: bool = False) -> Tensor:
        """The evidence ``(K + 1, P)`` of the frames' log-likelihoods ``ll`` and residuals ``res`` ``(F, K, P)``
        on ``problem``: the weighted sum over frames, plus the parts' hull consistency (its ``final`` settings
        for the final posterior)."""
        m = self.config.model
        weights = frame_weights(ll.shape[0], m.evidence_frames, like=ll)
        evidence = integrate_frames(ll, self.outlier, weights)
        if m.hull_penalty <= 0:
            return evidence
        margin, penalty, tolerance = m.hull_margin, m.hull_penalty, m.hull_tolerance
        if final and m.hull_final is HullFinal.STRICT:
            margin, penalty, tolerance = 0.0, 3.0 * m.hull_penalty, 0.02
        hull = hull_loglik(res + problem.ref_values, margin * self.voxel, penalty, self.frames - 1, tolerance)
        return torch.cat([evidence[:1], evidence[1:] + hull])

    def _warm_starts(self, state: EMState, sub: PoseProblem) -> tuple[Tensor, Tensor]:
        """Every frame's start for the final refinement from the EM frames' poses: for a frame between two EM
        frames, the cheapest (:func:`~artiseg.core.mstep.cheapest_starts`, capped at 2 voxels) of the geodesic
        interpolations about the world origin and about each part's centroid, and the two EM frames' own poses. A
        small part that turns far between EM frames can be started off its path by interpolation alone, and the
        refinement then loses it (its voxels outside the later hulls, its posterior gone)."""
        known = torch.cat([self.em_frames.new_zeros(1), self.em_frames])
        kr, kt = state.rotation[known], state.translation[known]
        w = state.posterior[1:]
        centre = (w @ self.problem.points) / w.sum(1, keepdim=True).clamp(min=1e-12)  # (K, 3)
        candidates = [interpolate_poses(known, kr, kt, self.frames),
                      interpolate_poses(known, kr, kt, self.frames, centre=centre)]  # fmt: skip
        near_r, near_t = neighbour_poses(known, kr, kt, self.frames)
        rots = torch.stack([candidates[0][0], candidates[1][0], near_r[0], near_r[1]])
        trans = torch.stack([candidates[0][1], candidates[1][1], near_t[0], near_t[1]])
        r, t = cheapest_starts(sub, rots[:, 1:], trans[:, 1:], w, cap=2.0 * self.voxel,
                               min_weight=self.config.pose.min_weight)  # fmt: skip
        return torch.cat([kr[:1], r]), torch.cat([kt[:1], t])

    def finish(self, state: EMState) -> EMState:
        """Refine every frame's poses with the final posterior and integrate the evidence of all frames."""
        cfg = self.config
        p = self.problem
        rot, trans = state.rotation, state.translation
        every = select_frames(self.frames, 1, device=p.points.device)
        sub = self._subproblem(every, self.final_problem)
        if len(self.em_frames) != self.frames - 1:
            rot, trans = self._warm_starts(state, sub)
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
            evidence = self._integrate(ll, res, sub, final=True)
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
    starts = Starts(engine)
    method = config.init.method
    first = InitMethod.STAGED if method is InitMethod.BEST else method
    state = _start_and_converge(engine, starts, first, initial, timings)
    if method is InitMethod.BEST and initial is None and starts.guessed >= _GUESSES:
        # The staged start seeds each part where the motions found so far leave voxels unexplained; with nothing
        # left unexplained it guesses (splits the worst part at its far end). One guess, the last link of a chain,
        # is safe; with more its allocation is doubtful (robots: 2-8 guesses), so the cluster start runs too and the
        # start that ends at the higher expected log-likelihood of the data (the term the M-step maximises; the
        # prior's terms left out) wins. On the benchmark's robots from exact volumes that is the cluster start on
        # all 12 scenes, with motions far closer to the truth (EPE 0.4-1.7 voxel, against 0.4-8.2 under the earlier
        # rule, which kept the start whose touching parts moved more distinctly). The likelihood does not
        # judge a staged start that did not guess: on the 32^3 arm a part spent on the elbow's non-rigid region
        # fits better than the hand does (0.66 accuracy against 0.95).
        other = _start_and_converge(engine, starts, InitMethod.CLUSTERS, None, timings)
        score, other_score = _objective(state), _objective(other)
        log.info("start staged (%d parts guessed): expected log-likelihood %.1f; start clusters: %.1f",
                 starts.guessed, score, other_score)  # fmt: skip
        if other_score > score:
            state = other
    tic = time.perf_counter()
    state = engine.finish(state)
    timings["finish"] = time.perf_counter() - tic
    return state


def _start_and_converge(
    engine: _Engine, starts: Starts, method: InitMethod,
    initial: tuple[Tensor, Tensor | None, Tensor | None] | None, timings: dict[str, float],
) -> EMState:  # fmt: skip
    """One start (``initial`` if given, else ``method``) and EM from it; adds to ``timings``."""
    tic = time.perf_counter()
    state = starts.start(method) if initial is None else starts.start_from(*initial)
    timings["start"] += time.perf_counter() - tic
    tic = time.perf_counter()
    state = _converge(engine, state)
    timings["em"] += time.perf_counter() - tic
    return state


def _objective(state: EMState) -> float:
    """How well a converged state explains the data: the expected log-likelihood of its last EM iteration, the
    prior's terms left out (-inf before any iteration)."""
    return state.history[-1]["expected_loglik"] if state.history else float("-inf")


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
