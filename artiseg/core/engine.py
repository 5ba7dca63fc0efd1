r"""The EM engine: one fit's fixed data, and the steps of EM over it.

:class:`EMEngine` holds what does not change during a fit -- the pose problem (distance fields and frame-0 object
voxels), the MRF's neighbour counts, the frames EM runs on, the options -- and offers the steps that move an
:class:`~artiseg.core.state.EMState`:

- :meth:`EMEngine.iterate`: one EM iteration on the EM frames: noise levels, the robust likelihood of every
  (frame, part, voxel), its integration over frames (:mod:`artiseg.core.likelihood`), the E-step with the MRF prior
  (:mod:`artiseg.core.estep`), then the M-step: MRF parameters and every (frame, part) motion at once
  (:mod:`artiseg.core.mstep`);
- :meth:`EMEngine.finish`: every frame's poses refined once more under the final posterior, which then integrates
  the evidence of all frames.

The starts (:mod:`artiseg.core.starts`) and the loop to convergence (:mod:`artiseg.core.em`) use it through these.

Shape:
    T frames, F EM frames, R parts (a start's states hold fewer while it adds them), P frame-0 object voxels.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import torch
from torch import Tensor

from ..config.fit import FitConfig, HullFinal
from .confidence import accumulate_squares, voxel_margins
from .distance import FrameFields
from .estep import e_step
from .likelihood import EvidenceSum, outlier_loglik, robust_loglik
from .memory import release_freed
from .mrf import NeighbourCounts
from .mstep import PoseProblem, cheapest_starts, optimize_poses, pack_points, pack_sizes, update_mrf, update_sigma
from .poses import interpolate_poses, neighbour_poses
from .robust import mad_sigma
from .state import EMState, IterationRecord, PoseStepInfo, select_frames

__all__ = ["EMEngine"]

log = logging.getLogger("artiseg")


class EMEngine:
    """One fit's fixed data and the steps of EM over it.

    Args:
        problem: the EM's pose problem: smoothed distance fields ``(T, D, H, W)`` and the frame-0 object voxels.
        flat: ``(P,)`` flat grid indices of those voxels; shape: ``(D, H, W)``.
        parts: R.
        config: options.
        voxel: the smallest spacing (lengths in the options are multiples of it).
        progress: called with a short status after each stage and iteration (default: nothing).
        final_problem: the same voxels on less smoothed fields, for :meth:`finish` (default: ``problem``).

    Attributes:
        frames: T. em_frames: ``(F,)`` the frames EM iterates on (``em.frame_stride``); em_problem: those frames'
        problem. counts: the MRF's 26-neighbour counts on the voxels. outlier: label 0's log-likelihood.
        sigma_min: the smallest noise level (world units).
    """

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
        self.em_problem = self.subproblem(self.em_frames)
        if isinstance(self.em_problem.fields, FrameFields):  # read every iteration: materialised once (float32)
            self.em_problem = self.em_problem.dense()
        if config.model.hull_final is HullFinal.STRICT and config.model.hull_penalty <= 0:
            log.warning("model.hull_final=strict does nothing while the hull term is off (model.hull_penalty=0); "
                        "it is for visual hulls: FitConfig.for_hulls(), artiseg fit --hulls")  # fmt: skip

    def release_fields(self) -> None:
        """Free the EM's fields (0.4 GB for 51 frames at 128^3), which :meth:`finish` does not read, for a fit that
        runs no more EM on them. The problem is the caller's too: its fields are emptied there as well, and reading
        them after is an error. The final problem's fields are kept."""
        if self.final_problem is self.problem:
            return
        self.problem.fields = self.problem.fields.released()
        self.em_problem = dataclasses.replace(self.em_problem, fields=self.em_problem.fields.released())

    def subproblem(self, frames: Tensor, problem: PoseProblem | None = None) -> PoseProblem:
        """``problem`` (default: EM's) on the ``frames`` ``(F,)``; its fields are read when used."""
        p = problem or self.problem
        return p.frames(slice(1, None) if len(frames) == self.frames - 1 else frames)

    def converge(self, state: EMState, iterations: int | None = None) -> EMState:
        """EM iterations from ``state`` until the labels stop changing (``em.tol``) or ``iterations`` (default
        ``em.iterations``) ran out."""
        for it in range(self.config.em.iterations if iterations is None else iterations):
            state = self.iterate(state)
            record = state.history[-1]
            self.progress(f"EM {it + 1}: {record.label_change:.2e} of labels changed")
            log.debug("EM iteration %d: %s", it + 1, record)
            if record.label_change < self.config.em.tol:
                return dataclasses.replace(state, converged=True)
        return state

    # -- one EM iteration on the EM frames ---------------------------------------------------------------
    def iterate(self, state: EMState, *, robust: bool = True) -> EMState:
        """One EM iteration; ``robust=False`` uses the plain Gaussian (the staged start)."""
        cfg = self.config
        fr = self.em_frames
        eps = cfg.model.frame_outlier if robust else 0.0
        rot, trans = state.rotation[fr], state.translation[fr]
        with torch.no_grad():
            sigma, inlier, evidence = self._frame_evidence(state, rot, trans, robust, eps)
            lam, kappa = e_step(
                evidence, state.alpha, state.beta, self.counts, state.posterior, sweeps=cfg.model.mrf_sweeps
            )
        alpha, beta = update_mrf(lam, kappa, state.alpha, state.beta, beta_max=cfg.model.beta_max)
        # The iteration's one read back to the host: its record and how many points the pose solver packs a part.
        with torch.no_grad():
            change = (lam.argmax(0) != state.posterior.argmax(0)).double().mean()
            expected = (lam * evidence).sum().double()
            sizes = pack_sizes(lam[1:], cfg.pose.min_weight).double()
            change_, beta_, expected_, *sizes_ = torch.cat(
                [torch.stack([change, beta.double(), expected]), sizes]
            ).tolist()
        new_rot, new_trans, _ = optimize_poses(
            self.em_problem, rot, trans, lam[1:],
            optimizer=cfg.pose.optimizer, iterations=cfg.pose.iterations,
            min_weight=cfg.pose.min_weight, damping=cfg.pose.damping, lr=cfg.pose.lr,
            tol=cfg.pose.tol * self.voxel, frame_weights=inlier if eps > 0 else None, pack=[int(v) for v in sizes_],
        )  # fmt: skip
        rotation, translation = state.rotation.clone(), state.translation.clone()
        rotation[fr], translation[fr] = new_rot, new_trans
        full_sigma = state.sigma.clone()
        full_sigma[fr] = sigma
        record = IterationRecord(parts=lam.shape[0] - 1, label_change=change_, beta=beta_, expected_loglik=expected_)
        history = [*state.history, record]
        release_freed()  # the iteration's chunks of frames (artiseg.core.memory)
        return dataclasses.replace(
            state, rotation=rotation, translation=translation, sigma=full_sigma, alpha=alpha, beta=beta,
            posterior=lam, history=history, inlier=inlier if eps > 0 else None,
        )  # fmt: skip

    def _frame_evidence(
        self, state: EMState, rot: Tensor, trans: Tensor, robust: bool, eps: float
    ) -> tuple[Tensor, Tensor | None, Tensor]:  # fmt: skip
        """The E-step's data term on the EM frames, a chunk of frames at a time (about :data:`_EM_SAMPLES` moved
        voxels a chunk; each frame is computed alone, so a problem of one chunk gets the values of all frames
        at once): the noise levels ``(F, R)``, the inlier responsibilities ``(F, R, P)`` (None without the robust
        mixture) and the evidence ``(R + 1, P)``. The residuals and log-likelihoods are never held for all frames."""
        problem, post = self.em_problem, state.posterior[1:]
        previous = state.inlier if state.inlier is not None and eps > 0 else None
        margin, penalty, _ = self._hull_terms(final=False)
        total = EvidenceSum(margin)
        spans = problem.chunks(post.numel(), _EM_SAMPLES)
        sigma = post.new_empty(rot.shape[:2])
        inlier = post.new_empty((rot.shape[0], *post.shape)) if eps > 0 else None
        for span in spans:
            res = problem.frames(span).residuals(rot[span], trans[span])
            if robust:
                sigma[span] = update_sigma(res, post if previous is None else post * previous[span], self.sigma_min)
            else:  # staged start: a robust noise level, so that a part does not creep into its neighbours
                sigma[span] = self.robust_sigma(res, state.posterior)
            ll, chunk_inlier = robust_loglik(res, sigma[span], eps, self.outlier)
            if inlier is not None:
                inlier[span] = chunk_inlier
            total.add(ll, res + problem.ref_values if penalty > 0 else None)
            del res, ll, chunk_inlier
        return sigma, inlier, self._evidence(total)

    def own_square_residuals(self, state: EMState, own: Tensor) -> Tensor:
        """``(P,)`` each voxel's squared residual under its own part's motion (``own`` ``(P,)``, 0-based parts of
        ``state``), averaged over the EM frames; each part's voxels alone are warped, a chunk of frames at a time."""
        parts = state.rotation.shape[1]
        index, w = pack_points(torch.nn.functional.one_hot(own, parts).T.to(state.posterior.dtype), 0.5)
        fr = self.em_frames
        rot, trans = state.rotation[fr], state.translation[fr]
        total = index.new_zeros(index.shape, dtype=state.posterior.dtype)
        for span in self.em_problem.chunks(index.numel(), _EM_SAMPLES):
            total += self.em_problem.frames(span).residuals(rot[span], trans[span], index).square().sum(0)
        out = torch.zeros_like(state.posterior[0])
        return out.index_put_((index[w > 0],), total[w > 0] / len(fr))

    def decided_share(self, state: EMState) -> float:
        """The share of the object's voxels whose label the state's motions decide, on the EM frames: the voxel's
        margin (:func:`~artiseg.core.confidence.voxel_margins`: the best other part's sum of squared residuals over
        the frames minus its own part's) reaches ``parts.decided_margin``, the sums over the EM frames scaled to the
        sequence's ``T - 1`` (the margin a finished fit reports). Label 0 counts as undecided. One pass over every
        (EM frame, part, voxel), a chunk of frames at a time."""
        post = state.posterior
        fr = self.em_frames
        rot, trans = state.rotation[fr], state.translation[fr]
        squares = post.new_zeros(post[1:].shape, dtype=torch.float64)  # (R, P)
        for span in self.em_problem.chunks(post[1:].numel(), _EM_SAMPLES):
            squares += accumulate_squares(self.em_problem.frames(span).residuals(rot[span], trans[span]), self.voxel)
        margin = voxel_margins(squares * ((self.frames - 1) / len(fr)), post.argmax(0))
        return float((margin >= self.config.parts.decided_margin).double().mean())  # NaN (label 0) compares False

    def robust_sigma(self, res: Tensor, posterior: Tensor) -> Tensor:
        """``(F, R)``: 1.4826 times the median absolute residual over each part's voxels (posterior > 0.5)."""
        own = posterior[1:] > 0.5
        out = []
        for k in range(res.shape[1]):
            r = res[:, k, own[k]] if bool(own[k].any()) else res[:, k]
            out.append(mad_sigma(r, dim=1))
        return torch.stack(out, dim=1).clamp(min=self.sigma_min)

    def _hull_terms(self, final: bool) -> tuple[float, float, float]:
        """The hull term's ``(margin, penalty, tolerance)``, world units and nats (its ``final`` settings for the
        final posterior); penalty 0 when it is off."""
        m = self.config.model
        margin, penalty, tolerance = m.hull_margin, m.hull_penalty, m.hull_tolerance
        if penalty > 0 and final and m.hull_final is HullFinal.STRICT:
            margin, penalty, tolerance = 0.0, 3.0 * m.hull_penalty, 0.02
        return margin * self.voxel, max(penalty, 0.0), tolerance

    def _evidence(self, total: EvidenceSum, final: bool = False) -> Tensor:
        """The evidence ``(R + 1, P)`` of the frames added to ``total``: their weighted sum, plus the parts' hull
        consistency."""
        _, penalty, tolerance = self._hull_terms(final)
        return total.total(self.outlier, self.config.model.evidence_frames, penalty=penalty,
                           stands_for=self.frames - 1, tolerance=tolerance)  # fmt: skip

    def _warm_starts(self, state: EMState, sub: PoseProblem) -> tuple[Tensor, Tensor]:
        """Every frame's start for the final refinement from the EM frames' poses: for a frame between two EM
        frames, the cheapest (:func:`~artiseg.core.mstep.cheapest_starts`, capped at 2 voxels) of the geodesic
        interpolations about the world origin and about each part's centroid, and the two EM frames' own poses. A
        small part that turns far between EM frames can be started off its path by interpolation alone, and the
        refinement then loses it (its voxels outside the later hulls, its posterior gone)."""
        known = torch.cat([self.em_frames.new_zeros(1), self.em_frames])
        kr, kt = state.rotation[known], state.translation[known]
        w = state.posterior[1:]
        centre = (w @ self.problem.points) / w.sum(1, keepdim=True).clamp(min=1e-12)  # (R, 3)
        candidates = [interpolate_poses(known, kr, kt, self.frames),
                      interpolate_poses(known, kr, kt, self.frames, centre=centre)]  # fmt: skip
        near_r, near_t = neighbour_poses(known, kr, kt, self.frames)
        rots = torch.stack([candidates[0][0], candidates[1][0], near_r[0], near_r[1]])
        trans = torch.stack([candidates[0][1], candidates[1][1], near_t[0], near_t[1]])
        r, t = cheapest_starts(sub, rots[:, 1:], trans[:, 1:], w, cap=2.0 * self.voxel,
                               min_weight=self.config.pose.min_weight)  # fmt: skip
        return torch.cat([kr[:1], r]), torch.cat([kt[:1], t])

    def finish(self, state: EMState) -> EMState:
        """Refine every frame's poses with the final posterior and integrate the evidence of all frames.

        The frames go a chunk at a time (about :data:`_FINISH_SAMPLES` moved voxels a chunk): each chunk's poses
        are refined and its evidence added up (:class:`~artiseg.core.likelihood.EvidenceSum`), then, with the
        posterior, a second pass takes each frame's log-likelihood. No ``(frames, parts, voxels)`` tensor of the
        whole sequence is held; each (frame, part) is its own problem, so the poses are those of all frames at
        once."""
        cfg = self.config
        rot, trans = state.rotation, state.translation
        every = select_frames(self.frames, 1, device=self.problem.points.device)
        sub = self.subproblem(every, self.final_problem)
        if len(self.em_frames) != self.frames - 1:
            rot, trans = self._warm_starts(state, sub)
        eps = cfg.model.frame_outlier
        post = state.posterior[1:]
        margin, penalty, _ = self._hull_terms(final=True)
        total = EvidenceSum(margin)
        squares = post.new_zeros(post.shape, dtype=torch.float64)
        pack = pack_sizes(post, cfg.pose.min_weight).tolist()
        spans = sub.chunks(post.numel(), _FINISH_SAMPLES)
        solved, sigmas = [], []
        for span in spans:
            part = sub.frames(span).dense()  # read by every step below: materialised once
            with torch.no_grad():
                res = part.residuals(rot[1:][span], trans[1:][span])
                sigma = update_sigma(res, post, self.sigma_min)
                _, inlier = robust_loglik(res, sigma, eps, self.outlier)
            solved.append(optimize_poses(
                part, rot[1:][span], trans[1:][span], post,
                optimizer=cfg.pose.optimizer, iterations=cfg.pose.final_iterations, min_weight=cfg.pose.min_weight,
                damping=cfg.pose.damping, lr=cfg.pose.lr, tol=cfg.pose.tol * self.voxel,
                frame_weights=inlier if eps > 0 else None, pack=pack,
            ))  # fmt: skip
            with torch.no_grad():
                res = part.residuals(solved[-1][0], solved[-1][1])
                sigmas.append(update_sigma(res, post * inlier, self.sigma_min))
                ll, _ = robust_loglik(res, sigmas[-1], eps, self.outlier)
                total.add(ll, res + part.ref_values if penalty > 0 else None)
                squares += accumulate_squares(res, self.voxel)
            del res, inlier, ll
            release_freed()
        r, t = torch.cat([s[0] for s in solved]), torch.cat([s[1] for s in solved])
        sigma = torch.cat(sigmas)
        with torch.no_grad():
            lam, _ = e_step(
                self._evidence(total, final=True),
                state.alpha,
                state.beta,
                self.counts,
                state.posterior,
                sweeps=cfg.model.mrf_sweeps,
            )
            per_frame = []
            for span in spans:  # the second pass: each frame's log-likelihood under the final posterior
                ll, _ = robust_loglik(sub.frames(span).residuals(r[span], t[span]), sigma[span], eps, self.outlier)
                per_frame.append(torch.einsum("rp,trp->t", lam[1:], ll) + lam[0].sum() * self.outlier)
                release_freed()
        rot, trans = rot.clone(), trans.clone()
        rot[1:], trans[1:] = r, t
        full_sigma = torch.cat([sigma.new_full((1, sigma.shape[1]), self.sigma_min), sigma])
        its = torch.cat([s[2].iterations for s in solved])
        zeros = its.new_zeros(1, its.shape[1])
        frame_info = PoseStepInfo(
            torch.cat([zeros, its]),
            torch.cat([zeros.bool() | True, *[s[2].converged for s in solved]]),
            torch.cat([torch.zeros_like(solved[0][2].cost[:1]), *[s[2].cost for s in solved]]),
        )
        loglik = torch.cat([per_frame[0].new_zeros(1), *per_frame])
        return dataclasses.replace(
            state, rotation=rot, translation=trans, sigma=full_sigma, posterior=lam, frame_info=frame_info,
            loglik=loglik, squares=squares,
        )  # fmt: skip


_FINISH_SAMPLES = 1 << 22  # (frame, part, voxel) triples the final refinement holds at once (about 16 MB a tensor)
_EM_SAMPLES = 1 << 22  # (frame, part, voxel) triples an EM iteration's data term holds at once
