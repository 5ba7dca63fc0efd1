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

from torch import Tensor

from ..config.fit import FitConfig, InitMethod
from .engine import EMEngine
from .mstep import PoseProblem
from .starts import Start, Starts
from .state import EMState, InitialGuess

__all__ = ["run_em", "converge"]

log = logging.getLogger("artiseg")

_GUESSES = 2  # init.method=best: the cluster start runs too when the staged start guessed this many parts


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
    if method is InitMethod.BEST and initial is None and start.guessed >= _GUESSES:
        # The staged start seeds each part where the motions found so far leave voxels unexplained; with no region
        # of init.min_part_voxels left it guesses (seeds a smaller region, or splits the worst part at its far
        # end). One guess, the last link of a chain, is safe; with more its allocation is doubtful (robots: 2-8
        # guesses), so the cluster start runs too and the start that ends at the higher expected log-likelihood of
        # the data (the term the M-step maximises; the
        # prior's terms left out) wins. On the benchmark's robots from exact volumes that was the cluster start on
        # all 12 scenes when it was measured (before merge_clusters' per-voxel cost), with motions far closer to the
        # truth (EPE 0.4-1.7 voxel, against 0.4-8.2 under the earlier rule, which kept the start whose touching parts
        # moved more distinctly). The likelihood does not judge a staged start that did not guess: on the 32^3 arm
        # a part spent on the elbow's non-rigid region fits better than the hand does (0.66 accuracy against 0.95).
        # Nor does it judge every guessing one: the staged start is the better fit of the 7-link hexapod at 44^3 x 15
        # (7 parts: accuracy 0.973 against the cluster start's 0.778) and of the 31-link insect at 64^3 x 30 (0.821
        # against 0.659), yet the cluster start ends higher on both (pieces of the large body, each under its own
        # motion, fit the voxelisation's artefacts: their voxels' mean squared residual 0.28 against 0.41 voxel^2 on
        # the hexapod), as it does on the panda and the mini cheetah (64^3 x 41), where it is the better fit (0.818
        # against 0.695, 0.813 against 0.561). The share of decided voxels, which chooses the part count, prefers
        # the staged start on all four, so it does not judge either (the README has a fifth case).
        _, other = _start_and_converge(engine, starts, InitMethod.CLUSTERS, None, timings)
        score, other_score = _objective(state), _objective(other)
        log.info("start staged (%d parts guessed): expected log-likelihood %.1f; start clusters: %.1f",
                 start.guessed, score, other_score)  # fmt: skip
        if other_score > score:
            state = other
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


def _objective(state: EMState) -> float:
    """How well a converged state explains the data: the expected log-likelihood of its last EM iteration, the
    prior's terms left out (-inf before any iteration)."""
    return state.history[-1].expected_loglik if state.history else float("-inf")


def converge(engine: EMEngine, state: EMState) -> EMState:
    """EM iterations from ``state`` until the labels stop changing (``em.tol``) or ``em.iterations`` ran out."""
    for it in range(engine.config.em.iterations):
        state = engine.iterate(state)
        record = state.history[-1]
        engine.progress(f"EM {it + 1}: {record.label_change:.2e} of labels changed")
        log.debug("EM iteration %d: %s", it + 1, record)
        if record.label_change < engine.config.em.tol:
            return dataclasses.replace(state, converged=True)
    return state
