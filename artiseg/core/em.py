r"""The EM algorithm over a whole sequence: a start, joint EM, final refinement.

The paper solves pairs (frame 0, frame n) and integrates their evidence into one segmentation of frame 0.
artiseg does this integration inside every E-step: the labels live on frame 0's voxels, each frame ``t``
contributes the evidence of its pair (frame 0, frame t), and the posterior combines all pairs with the MRF
prior (:mod:`artiseg.core.likelihood`, :mod:`artiseg.core.estep`). Given the posterior the frames decouple, so the
M-step solves every (frame, part) motion at once, batched (:mod:`artiseg.core.mstep`).

EM needs the parts started apart (:mod:`artiseg.core.starts`); :func:`run_em` starts them (``init.method``; ``best``
runs the cluster start beside the staged one and keeps the one whose fit decides more of the voxels),
runs EM to convergence, tries split-and-merge moves on the winner (:mod:`artiseg.core.moves`: a part the fit
cannot tell from its neighbour re-spent on a part that holds two links), and refines every frame's poses once more
with the final posterior.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable

from torch import Tensor

from ..config.fit import FitConfig, InitMethod
from .engine import EMEngine
from .moves import respend
from .mstep import PoseProblem
from .starts import Start, Starts
from .state import EMState, InitialGuess

__all__ = ["run_em", "converge"]

log = logging.getLogger("artiseg")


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
    initial: InitialGuess | None = None,
    release_fields: bool = False,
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
        initial: start from these labels and, optionally, poses (in the fit's internal frame) instead of the
            automatic start (``init.method``).
        release_fields: free ``problem``'s fields before the final refinement, which reads ``final_problem``'s
            (:meth:`~artiseg.core.engine.EMEngine.release_fields`): for a caller that runs no more EM on them.

    Returns:
        The final :class:`~artiseg.core.state.EMState` with ``R`` parts.
    """
    timings = timings if timings is not None else {}
    timings["start"] = timings["em"] = 0.0
    engine = EMEngine(problem, flat, shape, parts, config, voxel, progress, final_problem)
    starts = Starts(engine)
    method = config.init.method
    first = InitMethod.STAGED if method is InitMethod.BEST else method
    start, state = _start_and_converge(engine, starts, first, initial, timings)
    if method is InitMethod.BEST and initial is None:
        # Both starts, each run to convergence: the one whose converged fit decides the larger share of the
        # object's voxels wins (EMEngine.decided_share: the voxel's best other part explains it worse than its own
        # by parts.decided_margin over the sequence; the fit's own margins, no ground truth), the staged start on a
        # tie. Measured on 38 scenes (scripts/bench_starts.py, docs/starts.md; robots with motion seeds 0-2, trees of
        # 3 to 31 links, arms and chains, exact and carved), the accuracy on the voxels the true motions decide,
        # mean over the scenes: 0.858 with the earlier rule (after two or more guesses of the staged start, the
        # higher expected log-likelihood: pieces of a large body, each under its own motion, fit the voxelisation's
        # artefacts, and a fit that cuts a link in two to spend a part scores higher than the true segmentation;
        # xarm6: 80729 against 80327 from the truth), 0.896 now. Judging only after the staged start guessed
        # (once: 0.879, twice: 0.875) spares the second start on most arms and chains, but the 4-link chains of
        # motion seeds 1 and 2 go wrong without a guess (0.570 and 0.896, against 0.988 and 0.986 from the
        # cluster start). The cost: the arm at 64^3 x 201 fits in 14.2 s instead of 9.6 (the same labels within
        # 0.0002 of accuracy). The cluster start's k-means spreads its centres by farthest-point sampling
        # (starts.kmeans): drawn at random in voxel order, the grid's axis order decided which start won a 2-link
        # chain (tests/test_properties.py).
        _, other = _start_and_converge(engine, starts, InitMethod.CLUSTERS, None, timings)
        score, other_score = engine.decided_share(state), engine.decided_share(other)
        log.info("start staged (%d parts guessed): %.3f of the voxels decided; start clusters: %.3f",
                 start.guessed, score, other_score)  # fmt: skip
        if other_score > score:
            state = other
    if config.parts.moves > 0 and initial is None:
        tic = time.perf_counter()
        state, _ = respend(engine, starts, state, config.parts.moves)
        timings["moves"] = time.perf_counter() - tic
    if release_fields:
        engine.release_fields()
    tic = time.perf_counter()
    state = engine.finish(state)
    timings["finish"] = time.perf_counter() - tic
    return state


def _start_and_converge(
    engine: EMEngine, starts: Starts, method: InitMethod, initial: InitialGuess | None, timings: dict[str, float]
) -> tuple[Start, EMState]:
    """One start (``initial`` if given, else ``method``) and EM from it; adds to ``timings``."""
    tic = time.perf_counter()
    start = starts.start(method) if initial is None else starts.start_from(initial)
    timings["start"] += time.perf_counter() - tic
    tic = time.perf_counter()
    state = converge(engine, start.state)
    timings["em"] += time.perf_counter() - tic
    # The last iteration's (F, R, P) inlier weights are read only by a next iteration: not by the finish, nor while
    # the other start runs (init.method=best)
    return start, dataclasses.replace(state, inlier=None)


def converge(engine: EMEngine, state: EMState) -> EMState:
    """EM iterations from ``state`` until the labels stop changing (``em.tol``) or ``em.iterations`` ran out
    (:meth:`~artiseg.core.engine.EMEngine.converge`)."""
    return engine.converge(state)
