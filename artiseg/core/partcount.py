r"""The parts the motion shows: the automatic part count, and merging what a given count cannot tell apart.

``fit(parts="auto", max_parts=N)`` scores each candidate count :math:`K` by the whole fit with :math:`K` parts
(EM from the automatic start): the share of each part's voxels that its motion decides,

.. math:: d_i(K) = \frac{|\{y \in i : w\,m(y) \ge m_0\}|}{|i|}, \qquad s(K) = \min_i L(d_i(K), |i|),

with :math:`m(y)` the voxel margin of :mod:`artiseg.core.confidence` (how much better the voxel's own part's motion
explains it than the best other part's, summed over frames), :math:`w` the weight the fit gives each frame
(``model.evidence_frames`` / (T - 1): the sequence weighs as a few independent frames), :math:`m_0` =
``parts.decided_margin``, and :math:`L(d, n)` the lower end of the Wilson score interval of a share :math:`d` of
:math:`n` voxels, ``parts.share_z`` (1) standard errors down
(:func:`~artiseg.core.confidence.share_lower_bound`): a part of few voxels must be decided by a wider margin of its
share. It keeps the largest :math:`K` with :math:`s(K) \ge` ``parts.decided_share`` (0.35).
A real extra part makes its voxels decided; a part that cuts one link in two leaves the voxels of both pieces
undecided, since each piece's motion explains the other's voxels as well, up to the voxelisation's artefacts that
each piece fits (its margins do not grow with the weighed frames). The search runs upward from :math:`K = 2` and
stops at the first count that fails (no curve measured below passes again after its first failure), so counts above
it are never fitted; ``N`` is the last count tried. If two parts fail, the count is 1.

Measured (``scripts/bench_partcount.py --scores``, default options; :math:`s(K)` for K = 2, 3, ..., in bold at the
true count; "<8": the fit has a part of fewer than 8 voxels; "true": the true count / the true parts most of whose
voxels the true motions decide):

=======================  =======  ====================================================  ======
case                     true     s(2), s(3), ...                                       chosen
=======================  =======  ====================================================  ======
arm 24^3 x 9             3 / 3    0.81, **0.65**, 0.02, 0.05                            3
arm 32^3 x 31            3 / 3    0.86, **0.58**, 0.20, 0.00                            3
arm 48^3 x 61            3 / 3    0.93, **0.73**, 0.07, 0.02                            3
chain of 4, 40^3 x 21    4 / 4    1.00, 0.84, **0.31**, 0.33, 0.00                      3
chain of 3 (seed 1)      3 / 3    0.96, **0.50**, 0.00 (<8), 0.00                       3
quadruped of 7, 48^3     7 / 7    0.75, 0.76, 0.73, 0.67, 0.66, **0.59**, 0.43 (<8), 0  8
hexapod of 7, 44^3 x 15  7 / 6    0.59, 0.76, 0.39, 0.24, 0.05, **0.00**, 0.00          4
xarm6, 48^3 x 41         7 / 2    0.79, 0.73, 0.64, 0.20, 0.00, **0.00**                4
hexapod of 7 (seed 1)    7 / 6    0.79, 0.40, 0.30, 0.25, 0.17, **0.00**, 0.00          3
chain of 5 (seed 2)      5 / 4    0.92, 0.81, 0.00 (<8), **0.00 (<8)**, 0.03, 0.00      3
hand at 40^3 x 21        16 / 10  0.90, 0.88, 0.84, 0.57, 0.25 (<8), 0.25 (<8), 0.14    5
=======================  =======  ====================================================  ======

The scores above were measured before the staged start seeded every separate unexplained region in one round
(:mod:`artiseg.core.starts`); the chains' and arms' starts did not change with it. On the trees, measured again
(``scripts/bench_partcount.py --cases quadruped7 hexapod7 hexapod7s1 hand16``, one thread): the quadruped of 7
chooses 8 (accuracy 0.949, 0.989 on its decided voxels), the hexapod of 7 chooses 5 (0.948; it chose 4 at 0.915),
the hexapod of seed 1 chooses 3 (0.922) and the hand 7 (0.652, 0.687 decided; it chose 5).

The lower bound (``parts.share_z`` = 1; the curves above are of the shares as they are, ``share_z`` = 0) changes
one choice of the ten cases of ``scripts/bench_partcount.py`` (one thread, the staged start of the rounds): the
quadruped of 7 chooses **7**, its true count, not 8 (accuracy 0.942, 0.982 on the decided voxels, against 0.949,
0.989 at 8). Its 8-part fit cut a 33-voxel link into 7 and 19 voxels, 3 of the 7 decided: 0.43 passes 0.35, its
bound 0.26 does not; its 7-part fit scores 0.63 (bound 0.57). The least share and its bound, K = 2, 3, ...: the
quadruped 0.75/0.72, 0.77/0.73, 0.78/0.74, 0.58/0.52, 0.67/0.60, 0.63/0.57, 0.43/0.26; the hand 0.91/0.87,
0.67/0.61, 0.80/0.74, 0.72/0.67, 0.73/0.67, 0.52/0.50, 0.25/0.10 (it stops at 8 and chooses 7, as before); on the
others the bound moves the least share by 0.01 to 0.11, and no count crosses 0.35.

Since the staged start seeds regions under ``init.min_part_voxels`` before it splits a part, the hexapod of 7 chooses
6, the count its volumes tell apart (accuracy 0.962, 0.969 decided; its 6-part fit had split the body, 0.598), and
the other cases choose as before. A pairwise score (each part's share decided against each other part on its own,
the least over pairs) lifts the chain of 4's 4-part fit from 0.25 to 0.52, but its 5-part fit (a 9-voxel piece of
the last link under its own motion) to 0.51 as well, and takes xarm6 from 4 to 5: measured, left out.

The score fails where a count's fit does not find a true part but cuts a large one in two. It did so on every extra
part of the hexapod (a 2734-voxel body, legs of 47 to 67 voxels) while the start did not seed regions under 3 % of
the object (``init.min_part_voxels``, now 1 %): the parts of each fit were all mostly body (s = 0.11, 0.10, 0.04, 0
for K = 2..5; accuracy 0.69 down to 0.26 for K = 2..9, against 0.892 for one part), so no score of those fits,
however it sums the parts, could choose better than 1. Rules measured on the same curves and left out: going on past
the first failure (stopping at two in a row) changes no choice on any case above, and costs one fit more; the
all-voxel decided share passes a cut link (the arms at 32^3 and 48^3: 0.56 at K = 4); leaving out parts under 1 % of
the object chooses 7 on the hand (a 4-voxel part) and keeps the chain of 3 (seed 1) at 3 only because its stray part
is 1.2 %; a floor of 8 voxels under which a part counts as undecided would take the quadruped from 8 to its true 7
(its 8-part fit cuts a 33-voxel link into 7 and 19 voxels, 3 of the 7 decided) but the 32^3 hexapod of the tests
from 3 to 1 (its 2-part fit keeps 7 voxels of a leg, 6 of them decided).

The score of a whole fit chooses where no pairwise statistic did (the README). The penalised likelihood does not (a
fit with one part too many gains as much likelihood as the true extra part does: on the 24^3 x 9 arm 171 from 2 to
3 parts, 203 from 3 to 4, so no penalty per part picks 3), nor does the held-out residual of the odd frames (it
falls with every part, or bottoms out one or two parts too many).

With a given count R the merge test of :mod:`artiseg.core.confidence` names the parts the data cannot fill; with
``parts.unidentified="merge"`` (``"keep"``, only naming them, is the default) each is folded into the neighbour
it cannot be told from (one rigid motion explains both within ``parts.merge_cost`` voxel^2 per voxel and frame),
EM reruns from the merged labels and poses (at most ``parts.rounds`` rounds), and the result keeps R parts, the
folded ones empty (no voxels, the poses of the part they joined) and flagged (``FitResult.confidence``).

Shape:
    T frames, R parts, P frame-0 object voxels.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable

import torch
from torch import Tensor

from ..config.fit import FitConfig
from .confidence import PartEvidence, decided_shares, merge_targets, part_evidence, share_lower_bound
from .em import run_em
from .grid import scatter_to_grid
from .likelihood import frame_weights
from .mstep import PoseProblem
from .state import EMState, InitialGuess, PoseStepInfo

__all__ = ["Settled", "choose_count", "evidence_of", "least_decided", "settle_parts"]

log = logging.getLogger("artiseg")


@dataclasses.dataclass(frozen=True)
class Settled:
    """The outcome of :func:`settle_parts`.

    Attributes:
        state: the final EM state (R parts: the given count, or the chosen one for ``auto``).
        evidence: its parts' :class:`~artiseg.core.confidence.PartEvidence`.
        tried: ``(parts, identified parts)`` of every EM run, in order.
        folded: ``{part: the part it joined}`` (labels of ``state``) for the parts left empty by a merge with a
            given count; empty for ``auto``.
        scores: for ``auto``, the score :math:`s(K)` (module docstring) of every fit of ``tried``; else empty.
    """

    state: EMState
    evidence: PartEvidence
    tried: tuple[tuple[int, int], ...]
    folded: dict[int, int]
    scores: tuple[float, ...] = ()


def _own(state: EMState) -> Tensor:
    """``(P,)`` the most probable label 0..R of every object voxel."""
    return state.posterior.argmax(0)


def evidence_of(
    state: EMState, problem: PoseProblem, flat: Tensor, shape: tuple[int, int, int], voxel: float, config: FitConfig
) -> PartEvidence:
    """The :class:`~artiseg.core.confidence.PartEvidence` of a finished state (``state.squares`` set)."""
    assert state.squares is not None  # set by EMEngine.finish
    own = _own(state)
    opts = config.parts
    later = problem.frames(slice(1, None))
    return part_evidence(
        later, state.rotation[1:], state.translation[1:], state.squares, own, scatter_to_grid(own, flat, shape), voxel,
        decided_margin=opts.decided_margin, merge_cost=opts.merge_cost, merge_ratio=opts.merge_ratio,
        iterations=config.pose.final_iterations,
    )  # fmt: skip


def least_decided(state: EMState, frames: int, config: FitConfig) -> float:
    """The score :math:`s(K)` (module docstring) of a finished state (``state.squares`` set) of a ``frames``-frame
    sequence: the least share of a part's voxels that the weighed margins decide."""
    assert state.squares is not None  # set by EMEngine.finish
    weight = float(frame_weights(frames - 1, config.model.evidence_frames, like=state.squares)[0])
    shares, voxels = decided_shares(state.squares, _own(state), weight, config.parts.decided_margin, return_counts=True)
    return float(share_lower_bound(shares, voxels, config.parts.share_z).min())


def settle_parts(
    state: EMState, problem: PoseProblem, final: PoseProblem, flat: Tensor, shape: tuple[int, int, int],
    config: FitConfig, *, voxel: float, timings: dict[str, float],
) -> Settled:  # fmt: skip
    """With a given count: name the parts that the motion does not tell apart, and with
    ``parts.unidentified="merge"`` merge them and rerun EM (module docstring). ``parts="auto"`` is
    :func:`choose_count`.

    Args:
        state: EM's finished state with R parts; problem, final: EM's pose problems; flat ``(P,)``, shape: the
            object voxels on the ``(D, H, W)`` grid; voxel: the smallest spacing. The result keeps R parts, the
            folded ones empty (``parts.unidentified="merge"``) or as they are (``"keep"``).
        timings: ``merge`` is set to the seconds spent here.

    Returns:
        A :class:`Settled`.
    """
    tic = time.perf_counter()
    parts = state.posterior.shape[0] - 1
    evidence = evidence_of(state, final, flat, shape, voxel, config)
    tried = [(parts, int(evidence.identified.sum()))]
    origin = list(range(1, parts + 1))  # the given count's label of each current part
    joined: dict[int, int] = {}  # given label -> the given label it was folded into
    merging = config.parts.unidentified.value == "merge"
    for _ in range(config.parts.rounds if merging else 0):
        own = _own(state)
        sizes = torch.bincount(own, minlength=state.posterior.shape[0])[1:].cpu()
        targets = merge_targets(evidence, sizes, config.parts.merge_cost, config.parts.merge_ratio)
        if not any(targets.values()):  # nothing to merge (an empty part alone is named by the fit's warning)
            break
        keep = [p for p in range(1, len(sizes) + 1) if p not in targets]
        if not keep:
            break
        for p, q in targets.items():
            joined[origin[p - 1]] = origin[q - 1] if q else 0
        log.info("parts %s cannot be told apart from %s: merged, EM again with %d parts",
                 list(targets), list(targets.values()), len(keep))  # fmt: skip
        new_of = torch.zeros(len(sizes) + 1, dtype=torch.long)
        for k, p in enumerate(keep):
            new_of[p] = k + 1
        for p, q in targets.items():
            new_of[p] = new_of[q] if q else 0
        idx = torch.tensor([p - 1 for p in keep], device=state.rotation.device)
        initial = InitialGuess(new_of.to(own.device)[own], state.rotation[:, idx], state.translation[:, idx])
        origin = [origin[p - 1] for p in keep]
        sub: dict[str, float] = {}
        state = run_em(problem, flat, shape, len(keep), config, voxel=voxel, final_problem=final, initial=initial,
                       timings=sub)  # fmt: skip
        evidence = evidence_of(state, final, flat, shape, voxel, config)
        tried.append((len(keep), int(evidence.identified.sum())))
    folded: dict[int, int] = {}
    if len(origin) < parts:
        state, evidence, folded = _expand(state, evidence, origin, joined, parts)
    timings["merge"] = time.perf_counter() - tic
    return Settled(state, evidence, tuple(tried), folded)


def choose_count(
    problem: PoseProblem, final: PoseProblem, flat: Tensor, shape: tuple[int, int, int], top: int,
    config: FitConfig, *, voxel: float, timings: dict[str, float], progress: Callable[[str], None] | None = None,
) -> Settled:  # fmt: skip
    """``parts="auto"``: the largest count whose fit scores at least ``parts.decided_share`` (module docstring),
    searched upward from 2 to ``top`` (``max_parts``), each count fitted by EM from the automatic start; the search
    stops at the first count that fails, so the fits of larger counts are never run.

    Args:
        problem, final: EM's pose problems; flat ``(P,)``, shape: the object voxels on the ``(D, H, W)`` grid.
        top: the largest count tried. voxel: the smallest spacing.
        timings: ``start``, ``em`` and ``finish`` are the sums over the counts fitted; ``merge`` the rest (the
            scores).
        progress: passed to each fit (:func:`~artiseg.core.em.run_em`).
    """
    tic = time.perf_counter()
    frames = int(final.fields.shape[0])
    share = config.parts.decided_share
    tried: list[tuple[int, int]] = []
    scores: list[float] = []
    stages = {"start": 0.0, "em": 0.0, "finish": 0.0}

    def fitted(count: int) -> tuple[EMState, PartEvidence]:
        sub: dict[str, float] = {}
        state = run_em(problem, flat, shape, count, config, voxel=voxel, final_problem=final, timings=sub,
                       progress=progress)  # fmt: skip
        for k in stages:
            stages[k] += sub.get(k, 0.0)
        evidence = evidence_of(state, final, flat, shape, voxel, config)
        tried.append((count, int(evidence.identified.sum())))
        scores.append(least_decided(state, frames, config))
        log.info("parts=auto, %d parts: least decided part %.2f", count, scores[-1])
        return state, evidence

    best: tuple[EMState, PartEvidence] | None = None
    for count in range(2, top + 1):
        candidate = fitted(count)
        if scores[-1] < share:
            break
        best = candidate
    if best is None:  # two parts are not told apart: one
        best = fitted(1)
    timings.update(stages)
    timings["merge"] = time.perf_counter() - tic - sum(stages.values())
    return Settled(best[0], best[1], tuple(tried), {}, tuple(scores))


def _final_part(joined: dict[int, int], p: int) -> int:
    """Where the given label ``p`` ended after all the merges (0: nowhere, an empty part)."""
    while p in joined:
        p = joined[p]
        if p == 0:
            return 0
    return p


def _expand(
    state: EMState, evidence: PartEvidence, origin: list[int], joined: dict[int, int], parts: int
) -> tuple[EMState, PartEvidence, dict[int, int]]:
    """The state of the kept parts (given labels ``origin``) back on all R given parts: every folded part empty,
    with the poses, noise levels and squares of the part it joined (identity poses if it joined none)."""
    slot = {g: k for k, g in enumerate(origin)}  # given label -> index among the kept parts
    source = []  # for each given part 1..R: the kept part whose values it takes, or -1
    folded = {}
    for g in range(1, parts + 1):
        if g in slot:
            source.append(slot[g])
            continue
        end = _final_part(joined, g)
        folded[g] = end
        source.append(slot[end] if end in slot else -1)
    src = torch.tensor(source, device=state.rotation.device)
    take = src.clamp(min=0)
    have = (src >= 0).to(state.rotation.dtype)

    def parts_axis(x: Tensor, dim: int, fill: Tensor | float) -> Tensor:
        out = x.index_select(dim, take)
        mask = (src < 0).view([-1 if d == dim else 1 for d in range(out.ndim)])
        return torch.where(mask, torch.as_tensor(fill, dtype=x.dtype, device=x.device), out)

    eye = torch.eye(3, dtype=state.rotation.dtype, device=state.rotation.device)
    rotation = parts_axis(state.rotation, 1, 0.0) + (1 - have).view(1, -1, 1, 1) * eye
    translation = parts_axis(state.translation, 1, 0.0)
    posterior = torch.cat([state.posterior[:1], parts_axis(state.posterior[1:], 0, 0.0)])
    is_kept = torch.tensor([g in slot for g in range(1, parts + 1)], device=posterior.device)
    posterior[1:][~is_kept] = 0.0
    alpha = torch.cat([state.alpha[:1], parts_axis(state.alpha[1:], 0, float(state.alpha[1:].min()))])
    info = state.frame_info
    frame_info = None if info is None else PoseStepInfo(
        parts_axis(info.iterations, 1, 0), parts_axis(info.converged, 1, True), parts_axis(info.cost, 1, 0.0)
    )  # fmt: skip
    squares = None if state.squares is None else parts_axis(state.squares, 0, float("inf"))
    expanded = dataclasses.replace(
        state, rotation=rotation, translation=translation, sigma=parts_axis(state.sigma, 1, float(state.sigma.min())),
        alpha=alpha, posterior=posterior, frame_info=frame_info, squares=squares,
        inlier=None,
    )  # fmt: skip
    k = evidence.closest.cpu()
    per = dict(
        decided=parts_axis(evidence.decided.cpu(), 0, 0.0),
        merge_cost=parts_axis(evidence.merge_cost.cpu(), 0, 0.0),
        separation=parts_axis(evidence.separation.cpu(), 0, 0.0),
        identified=parts_axis(evidence.identified.cpu(), 0, False),
    )
    # the kept parts' neighbours, renamed to the given labels; a folded part names the part it joined
    names = torch.tensor([0, *origin])
    closest = names[parts_axis(k, 0, 0)]
    for g, end in folded.items():
        per["decided"][g - 1] = 0.0
        per["merge_cost"][g - 1] = 0.0
        per["separation"][g - 1] = 0.0
        per["identified"][g - 1] = False
        closest[g - 1] = end
    out = PartEvidence(
        evidence.margin, per["decided"], per["merge_cost"], per["separation"], closest, per["identified"]
    )
    return expanded, out, folded
