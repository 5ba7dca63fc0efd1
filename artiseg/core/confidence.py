r"""How clearly the data decide a fit's labels, from the fit itself (no ground truth).

Two measures, in the units a user can read:

- **The voxel margin** (voxel\ :sup:`2`): under the fitted motions, the residual of part :math:`j` at a frame-0 voxel
  :math:`y` is :math:`r_{tj}(y) = S_t(F_{tj} y) - S_0(y)` (the data term of :mod:`artiseg.core.likelihood`, in
  voxels). The margin of a voxel labelled :math:`i` is

  .. math:: m(y) = \min_{j \ne i} \sum_t r_{tj}(y)^2 - \sum_t r_{ti}(y)^2,

  how much worse the best other part's motion explains it over the sequence -- the quantity
  :func:`artiseg.metrics.evidence_margin` computes with the true motions. A voxel is *decided* when
  :math:`m \ge` ``parts.decided_margin`` (1 voxel\ :sup:`2` by default, the benchmark's threshold).
- **The separation of a part** (voxels): how far the motion of part :math:`i` and that of a neighbour :math:`j`
  (a part it touches in frame 0) carry the voxels of the smaller of the two apart,

  .. math:: s_{ij} = \operatorname{q}_{0.95,\,t}\ \max_{y} \lVert F_{ti}\,y - F_{tj}\,y \rVert / \text{voxel},

  the 95th percentile over frames (one bad frame does not make two parts) of the largest displacement. Two pieces
  of one rigid link, each fitted on its own, move the same way up to the fit's pose error: their separation is a
  fraction of a voxel, however many frames there are (the summed margin, by contrast, grows with the frames).

The separation alone does not decide: a small piece of a long link has directions its own voxels cannot see (a
piece of a cylinder slides along its axis unseen), so pieces fitted on their own drift apart in those directions
by voxels. What decides is the **merge test**: one rigid motion is fitted to the voxels of both parts (Gauss-Newton
from the larger part's motion, on at most 32 frames spread over the sequence), and its cost is what that adds to the two parts' own sums of squares (on the same frames),

.. math:: c_{ij} = \frac{\sum_t \sum_{y \in i \cup j} r_t(y)^2 - \sum_{y \in i} \sum_t r_{ti}(y)^2
          - \sum_{y \in j} \sum_t r_{tj}(y)^2}{(T - 1)\,\min(|i|, |j|)},

per voxel of the smaller part and per frame, in voxel\ :sup:`2`, and its **ratio** to what the two parts' own
motions leave (their own sum of squares on the same frames),

.. math:: \rho_{ij} = \frac{\sum_t \sum_{y \in i \cup j} r_t(y)^2}{\sum_{y \in i} \sum_t r_{ti}(y)^2
          + \sum_{y \in j} \sum_t r_{tj}(y)^2} - 1,

how much worse, relatively, one motion explains the pair. Two pieces of one link cost what the rigid fit of the union
loses against two free fits, which fit the voxelisation's artefacts: a cost that scales with the artefacts, not with
any motion; a link that turns on a joint costs its relative motion squared. The ratio divides the artefacts' level
out, so that one threshold serves grids, frame counts and motion sizes where an absolute cost does not (measured by
``scripts/bench_partcount.py --statistics``: on 43 pairs of the arm at 24^3 x 9, 32^3 x 31, 48^3 x 61 and a 4-link
chain at 40^3 x 21, cut links against true joints, no statistic tried separates them all; the ratio at 1.5
misjudged 7 of 43 (6 cuts kept apart, 1 joint merged), the absolute cost at 0.1 misjudged 7 (every cut merged, and
7 of the 20 joints)). The ratio is therefore an option, off by default: in ``parts="auto"`` it chose worse counts
than the absolute cost (the arm at 32^3 x 31: 2 parts, not 3; at 24^3 x 9: 4, not 2). A part is *identified* when
every neighbour's cost is at least ``parts.merge_cost`` and, with ``parts.merge_ratio > 0``, its ratio at least
that; otherwise it is reported with the neighbour it cannot be told from (the cheapest merge; the lowest ratio
where the ratio test is on).

Shape:
    T frames, R parts, P frame-0 object voxels.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, overload

import torch
from torch import Tensor

from .mstep import PoseProblem, optimize_poses, pack_points
from .poses import to_matrix

__all__ = [
    "PartEvidence",
    "accumulate_squares",
    "voxel_margins",
    "decided_shares",
    "share_lower_bound",
    "neighbour_parts",
    "relative_motion",
    "merge_costs",
    "merge_tests",
    "part_evidence",
    "merge_targets",
]

_QUANTILE = 0.95  # of the frames: the separation of two parts
_MERGE_FRAMES = 32  # the merge test's frames, evenly spread (a cost per frame: a sample measures it)


def _frame_sample(frames: int, most: int, device: torch.device) -> Tensor:
    """At most ``most`` of ``frames`` frames, evenly spread, the last included: ``(F,)`` long."""
    if frames <= most:
        return torch.arange(frames, device=device)
    return torch.linspace(0, frames - 1, most, device=device).round().long().unique()


def accumulate_squares(res: Tensor, voxel: float) -> Tensor:
    """``(R, P)`` float64: the sum over frames of the squared residuals ``res`` ``(T', R, P)`` in voxels."""
    return (res.double() / voxel).square().sum(0)


def voxel_margins(squares: Tensor, own: Tensor) -> Tensor:
    """The margin of every voxel (module docstring).

    Args:
        squares: ``(R, P)`` summed squared residuals (voxel\\ :sup:`2`) of every part's motion at every voxel.
        own: ``(P,)`` labels 0..R (0: no part).

    Returns:
        ``(P,)`` float64: the best other part's sum minus the own part's; NaN at label 0, ``inf`` with one part.
    """
    parts = squares.shape[0]
    out = torch.full(own.shape, float("nan"), dtype=torch.float64, device=squares.device)
    inside = own > 0
    if parts == 1:
        return out.masked_fill(inside, float("inf"))
    idx = (own.clamp(min=1) - 1)[None]
    mine = squares.gather(0, idx)[0]
    others = squares.scatter(0, idx, float("inf")).amin(0)
    return torch.where(inside, others - mine, out)


@overload
def decided_shares(
    squares: Tensor, own: Tensor, weight: float, decided_margin: float, *, return_counts: Literal[False] = False
) -> Tensor: ...
@overload
def decided_shares(
    squares: Tensor, own: Tensor, weight: float, decided_margin: float, *, return_counts: Literal[True]
) -> tuple[Tensor, Tensor]: ...
def decided_shares(
    squares: Tensor, own: Tensor, weight: float, decided_margin: float, *, return_counts: bool = False
) -> Tensor | tuple[Tensor, Tensor]:
    r"""The share of each part's voxels that its motion decides, with the margins weighed as the fit weighs frames.

    The margin :math:`m(y)` (module docstring) sums the frames as they are, so it grows with the number of frames;
    the fit weighs its ``T - 1`` frames as ``model.evidence_frames`` independent ones
    (:func:`artiseg.core.likelihood.frame_weights`, the same ``weight`` for every frame). A voxel counts as decided
    here when ``weight * m(y) >= decided_margin``: two pieces of one link, whose motions differ by what each fits of
    the voxelisation's artefacts, stay undecided however long the sequence, while a link that turns on its own
    joint is decided. ``parts="auto"`` (:mod:`artiseg.core.partcount`) reads the least of these shares.

    Args:
        squares: ``(R, P)`` summed squared residuals (voxel\ :sup:`2`); own: ``(P,)`` labels 0..R.
        weight: each frame's weight in the fit; decided_margin: voxel\ :sup:`2`.
        return_counts: also return each part's voxel count (as ``torch.unique`` does), for
            :func:`share_lower_bound`.

    Returns:
        ``(R,)`` float64 in [0, 1] (0 for an empty part; 1 for a single part, whose margin is infinite), and with
        ``return_counts`` the ``(R,)`` float64 voxel counts.
    """
    parts = squares.shape[0]
    decided = (voxel_margins(squares, own) * weight >= decided_margin).double()  # NaN at label 0 compares False
    index = (own.clamp(min=1) - 1).masked_fill(own == 0, parts)  # label 0 to a spare bin
    count = torch.bincount(index, minlength=parts + 1)[:parts].double()
    hits = torch.bincount(index, weights=decided, minlength=parts + 1)[:parts]
    shares = torch.where(count > 0, hits / count.clamp(min=1), torch.zeros_like(hits))
    return (shares, count) if return_counts else shares


def share_lower_bound(shares: Tensor, counts: Tensor, z: float) -> Tensor:
    r"""The lower end of the Wilson score interval of proportions ``shares`` of ``counts`` trials, ``z`` standard
    errors down:

    .. math:: \frac{\hat p + \frac{z^2}{2n} - z \sqrt{\frac{\hat p (1 - \hat p)}{n} + \frac{z^2}{4n^2}}}{1 + \frac{z^2}{n}}

    It stays in [0, 1], is ``shares`` itself for ``z = 0``, approaches it as ``n`` grows, and is 0 for a share of 0
    (and for an empty part, ``n = 0``). ``parts="auto"`` scores each part's decided share by it
    (:mod:`artiseg.core.partcount`): 3 decided voxels of 7 score 0.26 at ``z = 1``, 300 of 700 score 0.41.

    Args:
        shares: ``(R,)`` in [0, 1]; counts: ``(R,)`` trials (voxels) of each; z: >= 0.

    Returns:
        ``(R,)`` float64.
    """
    p, n = shares.double(), counts.double().clamp(min=1)
    zz = z * z
    centre = p + zz / (2 * n)
    spread = z * torch.sqrt(p * (1 - p) / n + zz / (4 * n * n))
    low = ((centre - spread) / (1 + zz / n)).clamp(0.0, 1.0)
    return torch.where((counts > 0) & (p > 0), low, torch.zeros_like(low))


def neighbour_parts(labels: Tensor, parts: int) -> Tensor:
    """``(R, R)`` bool: the parts that touch across a voxel face in the label grid ``(D, H, W)`` (0..R)."""
    touch = torch.zeros(parts + 1, parts + 1, dtype=torch.bool, device=labels.device)
    for axis in range(3):
        a = labels.narrow(axis, 0, labels.shape[axis] - 1).flatten()
        b = labels.narrow(axis, 1, labels.shape[axis] - 1).flatten()
        edge = (a > 0) & (b > 0) & (a != b)
        touch[a[edge], b[edge]] = True
    touch = touch | touch.T
    return touch[1:, 1:]


def relative_motion(poses: Tensor, points: Tensor, own: Tensor, pairs: Tensor, voxel: float) -> Tensor:
    """The separation ``s_ij`` (module docstring) of each pair of parts, in voxels.

    Args:
        poses: ``(T, R, 4, 4)`` ``frame_from_ref`` in the points' frame.
        points: ``(P, 3)`` frame-0 object voxels; own: ``(P,)`` their labels 0..R.
        pairs: ``(K, 2)`` 0-based part indices ``(i, j)``; the voxels of the smaller of the two are moved.
        voxel: the voxel size in the points' units.

    Returns:
        ``(K,)`` float64 (``inf`` for a pair with an empty part).
    """
    poses = poses.double()
    pts = points.double()
    sizes = torch.bincount(own, minlength=poses.shape[1] + 1)[1:]
    out = torch.full((pairs.shape[0],), float("inf"), dtype=torch.float64, device=points.device)
    for k, (i, j) in enumerate(pairs.tolist()):
        if int(sizes[i]) == 0 or int(sizes[j]) == 0:
            continue
        small = i if int(sizes[i]) <= int(sizes[j]) else j
        p = pts[own == small + 1]  # (P_small, 3)
        diff = poses[:, i] - poses[:, j]  # (T, 4, 4): (F_i - F_j) y = dR y + dt
        moved = p @ diff[:, :3, :3].transpose(1, 2) + diff[:, None, :3, 3]  # (T, P_small, 3)
        largest = moved.norm(dim=-1).amax(1)  # (T,)
        out[k] = torch.quantile(largest, _QUANTILE) / voxel
    return out


def merge_costs(
    problem: PoseProblem, rotation: Tensor, translation: Tensor, own: Tensor, squares: Tensor, pairs: Tensor,
    voxel: float, *, iterations: int = 8, damping: float = 1e-3, tol: float = 1e-3,
) -> Tensor:  # fmt: skip
    """The merge cost ``c_ij`` (module docstring) of each pair of parts: :func:`merge_tests`' first tensor."""
    return merge_tests(problem, rotation, translation, own, squares, pairs, voxel, iterations=iterations,
                       damping=damping, tol=tol)[0]  # fmt: skip


def merge_tests(
    problem: PoseProblem, rotation: Tensor, translation: Tensor, own: Tensor, squares: Tensor, pairs: Tensor,
    voxel: float, *, iterations: int = 8, damping: float = 1e-3, tol: float = 1e-3,
) -> tuple[Tensor, Tensor]:  # fmt: skip
    """The merge cost ``c_ij`` and the merge ratio ``rho_ij`` (module docstring) of each pair of parts.

    Args:
        problem: the fields of frames ``1..T-1`` and the frame-0 object voxels (as EM's final refinement reads them).
        rotation: ``(T - 1, R, 3, 3)`` and translation ``(T - 1, R, 3)``: the parts' fitted ``frame_from_ref`` on
            those frames, in the problem's frame.
        own: ``(P,)`` labels 0..R; squares: ``(R, P)`` (only its part count is read: the parts' own sums are taken
            again on the problem's frames, which may be a sample of the sequence).
        pairs: ``(K, 2)`` 0-based part indices; voxel: the voxel size.
        iterations, damping, tol: of the Gauss-Newton fit of each union.

    Returns:
        ``(K,)`` float64 voxel^2 and ``(K,)`` float64 ratios (both ``inf`` for a pair with an empty part).
    """
    sizes = torch.bincount(own, minlength=squares.shape[0] + 1)[1:]
    out = torch.full((pairs.shape[0],), float("inf"), dtype=torch.float64, device=own.device)
    ratio = out.clone()
    if pairs.shape[0] == 0:
        return out, ratio
    i, j = pairs[:, 0], pairs[:, 1]
    ok = (sizes[i] > 0) & (sizes[j] > 0)
    if not bool(ok.any()):
        return out, ratio
    i, j = i[ok], j[ok]
    big = torch.where(sizes[i] >= sizes[j], i, j)
    mask_i, mask_j = own[None] == (i + 1)[:, None], own[None] == (j + 1)[:, None]  # (K, P)
    dtype = problem.points.dtype
    weights = (mask_i | mask_j).to(dtype)
    rot, trans, _ = optimize_poses(
        problem, rotation[:, big], translation[:, big], weights, iterations=iterations, damping=damping,
        tol=tol * voxel,
    )  # fmt: skip
    joint = _sum_squares(problem, rot, trans, weights, voxel)
    # each part's own motion on its own voxels, on the same frames
    own_i = _sum_squares(problem, rotation[:, i], translation[:, i], mask_i.to(dtype), voxel)
    own_j = _sum_squares(problem, rotation[:, j], translation[:, j], mask_j.to(dtype), voxel)
    frames = max(problem.fields.shape[0], 1)
    small = torch.minimum(sizes[i], sizes[j]).double()
    out[ok] = ((joint - own_i - own_j) / (frames * small)).clamp(min=0.0)
    # the floor: a pair fitted exactly by its own motions (noise-free data) has a ratio of 0/0
    apart = own_i + own_j
    tiny = torch.finfo(torch.float32).eps * joint.abs().clamp(min=1.0)
    ratio[ok] = (joint - apart).clamp(min=0.0) / torch.maximum(apart, tiny)
    return out, ratio


def _sum_squares(problem: PoseProblem, rotation: Tensor, translation: Tensor, weights: Tensor, voxel: float) -> Tensor:
    """``(K,)`` float64: the squared residuals (voxels) of each motion ``(F, K, ...)`` over its points (``weights``
    ``(K, P)`` of 0 and 1) and every frame of ``problem``."""
    index, w = pack_points(weights, 0.5)
    total = torch.zeros(weights.shape[0], dtype=torch.float64, device=weights.device)
    for span in problem.chunks(index.numel()):
        res = problem.frames(span).residuals(rotation[span], translation[span], index)  # (F', K, P')
        total += ((res.double() / voxel).square() * w.double()).sum((0, 2))
    return total


@dataclasses.dataclass(frozen=True)
class PartEvidence:
    """How clearly a fit's parts are told apart (module docstring).

    Attributes:
        margin: ``(P,)`` float64 voxel margins.
        decided: ``(R,)`` the fraction of each part's voxels whose margin is decided (0 for an empty part).
        merge_cost: ``(R,)`` voxel^2: the cheapest merge with a neighbour (``inf`` without neighbours, 0 for an
            empty part).
        separation: ``(R,)`` voxels: the separation from that neighbour.
        closest: ``(R,)`` long: that neighbour, 1..R (0: none).
        identified: ``(R,)`` bool.
        pairs: ``(K, 2)`` long, the touching parts (0-based), costs: ``(K,)`` their merge costs and ratios:
            ``(K,)`` their merge ratios.
        merge_ratio: ``(R,)`` the ratio of the part's closest merge (``inf`` without neighbours, 0 when empty).
    """

    margin: Tensor
    decided: Tensor
    merge_cost: Tensor
    separation: Tensor
    closest: Tensor
    identified: Tensor
    pairs: Tensor | None = None
    costs: Tensor | None = None
    ratios: Tensor | None = None
    merge_ratio: Tensor | None = None

    def unidentified(self) -> dict[int, int]:
        """``{part: the part it cannot be told from}``, labels 1..R (0: an empty part)."""
        return {i + 1: int(self.closest[i]) for i in torch.nonzero(~self.identified.cpu()).flatten().tolist()}


def part_evidence(
    problem: PoseProblem, rotation: Tensor, translation: Tensor, squares: Tensor, own: Tensor, labels: Tensor,
    voxel: float, *, decided_margin: float = 1.0, merge_cost: float = 0.1, merge_ratio: float = 0.0,
    iterations: int = 8,
) -> PartEvidence:  # fmt: skip
    """The margins and the identifiability of every part.

    Args:
        problem: frames ``1..T-1`` and the object voxels; rotation ``(T - 1, R, 3, 3)``, translation
            ``(T - 1, R, 3)``: the fitted motions on those frames (:func:`merge_costs`).
        squares: ``(R, P)`` summed squared residuals (voxel^2), :func:`accumulate_squares`.
        own: ``(P,)`` labels 0..R of the object voxels; labels: ``(D, H, W)`` the same on the grid (for the
            neighbours).
        voxel: the voxel size; decided_margin, merge_cost, merge_ratio: the thresholds of the module docstring.
        iterations: Gauss-Newton iterations of each merge test.

    Returns:
        A :class:`PartEvidence` (per-part tensors on the CPU).
    """
    parts = squares.shape[0]
    margin = voxel_margins(squares, own)
    sizes = torch.bincount(own, minlength=parts + 1)[1:].cpu()
    touch = neighbour_parts(labels, parts).cpu()
    pairs = torch.nonzero(torch.triu(touch, diagonal=1))  # (K, 2)
    cost = torch.full((parts, parts), float("inf"), dtype=torch.float64)
    sep = torch.full((parts, parts), float("inf"), dtype=torch.float64)
    rho = torch.full((parts, parts), float("inf"), dtype=torch.float64)
    c = torch.zeros(0, dtype=torch.float64)
    q = c
    if len(pairs):
        dev = own.device
        sample = _frame_sample(problem.fields.shape[0], _MERGE_FRAMES, dev)
        sub = problem.frames(sample)
        c, q = merge_tests(sub, rotation[sample], translation[sample], own, squares, pairs.to(dev), voxel,
                           iterations=iterations)  # fmt: skip
        poses = torch.cat([_eye_like(rotation, translation), to_matrix(rotation, translation)])
        s = relative_motion(poses, problem.points, own, pairs.to(dev), voxel)
        for table, values in ((cost, c.cpu()), (sep, s.cpu()), (rho, q.cpu())):
            table[pairs[:, 0], pairs[:, 1]] = values
            table[pairs[:, 1], pairs[:, 0]] = values
    fails = torch.isfinite(cost) & ((cost < merge_cost) | (rho < merge_ratio))  # (R, R): not told apart
    # the closest neighbour: among the pairs that fail, else among all touching ones, the lowest ratio where the
    # ratio test is on, else the cheapest cost
    order = rho if merge_ratio > 0 else cost
    closest = torch.zeros(parts, dtype=torch.long)
    for p in range(parts):
        pool = fails[p] if bool(fails[p].any()) else torch.isfinite(cost[p])
        if bool(pool.any()):
            closest[p] = int(torch.where(pool, order[p], torch.full_like(order[p], float("inf"))).argmin())
    best = cost.gather(1, closest[:, None])[:, 0]
    best_ratio = rho.gather(1, closest[:, None])[:, 0]
    has = torch.isfinite(best)
    separation = torch.where(has, sep.gather(1, closest[:, None])[:, 0], torch.full_like(best, float("inf")))
    identified = ~fails.any(1)
    m = margin.cpu()
    label = own.cpu()
    decided = torch.stack([((m[label == p + 1] >= decided_margin).double().mean() if int(sizes[p]) else
                            torch.zeros((), dtype=torch.float64)) for p in range(parts)])  # fmt: skip
    empty = sizes == 0
    return PartEvidence(
        margin=margin,
        decided=decided,
        merge_cost=best.masked_fill(empty, 0.0),
        separation=separation.masked_fill(empty, 0.0),
        closest=torch.where(has & ~empty, closest + 1, torch.zeros_like(closest)),
        identified=identified & ~empty,
        pairs=pairs,
        costs=c.cpu(),
        ratios=q.cpu(),
        merge_ratio=torch.where(has, best_ratio, torch.full_like(best, float("inf"))).masked_fill(empty, 0.0),
    )


def _eye_like(rotation: Tensor, translation: Tensor) -> Tensor:
    """``(1, R, 4, 4)`` identities: frame 0's poses."""
    eye = torch.eye(4, dtype=rotation.dtype, device=rotation.device)
    return eye.expand(1, rotation.shape[1], 4, 4)


def merge_targets(
    evidence: PartEvidence, sizes: Tensor, merge_cost: float, merge_ratio: float | None = None
) -> dict[int, int]:
    """Which parts to fold into which in one round: the pairs that cannot be told apart, closest first (the lowest
    merge ratio; the lowest cost without ratios), each part in at most one merge (a matching), the smaller folded
    into the larger.

    One merge per part and round, because costs are of pairs: a piece across a joint merges cheaply with either
    side, and folding every cheap pair at once would join the two links through it. The next round's EM
    reassigns the voxels and tests the new pairs. Empty parts go to 0.

    Args:
        evidence: the parts' :class:`PartEvidence` (with ``pairs``, ``costs`` and, for the ratio test, ``ratios``);
            sizes: ``(R,)`` voxels of each part; merge_cost: the cost threshold (voxel^2); merge_ratio: the ratio
            threshold (None or 0: the cost alone decides).

    Returns:
        ``{part: the part it joins}``, labels 1..R (0: none), for every part that goes.
    """
    count = sizes.tolist()
    out = {p: 0 for p in range(1, len(count) + 1) if count[p - 1] == 0}
    if evidence.pairs is None or evidence.costs is None:
        return out
    costs = evidence.costs
    if not merge_ratio or evidence.ratios is None:
        fails, order = costs < merge_cost, costs
    else:
        fails, order = (costs < merge_cost) | (evidence.ratios < merge_ratio), evidence.ratios
    used: set[int] = set(out)
    for k in torch.argsort(order, stable=True).tolist():
        if not bool(fails[k]):
            continue
        a, b = (int(x) + 1 for x in evidence.pairs[k])
        if a in used or b in used:
            continue
        big, small = (a, b) if count[a - 1] >= count[b - 1] else (b, a)
        out[small] = big
        used.update((a, b))
    return out
