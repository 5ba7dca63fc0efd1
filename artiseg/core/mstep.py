r"""The M-step: maximise the expected complete-data log-likelihood (the paper's eq. 6) over the parameters.

.. math::
    Q = \sum_{y,i} \lambda_i(y) \Big[ \sum_t w_t \log \mathcal N\big(r_{ti}(y); 0, \sigma_{ti}^2\big)
        + \log \pi_i(y) \Big]

splits into independent pieces:

* **motions** -- for each frame ``t`` and part ``i``, a weighted non-linear least squares :math:`\min \sum_y
  \lambda_i(y)\, r_{ti}(y)^2` over the 6 parameters of :math:`F_{ti}`. The default solver is Levenberg-Marquardt,
  batched over every (frame, part) (the parts in groups of like size, :func:`part_groups`): with the spatial
  gradient :math:`g` of :math:`S_t` at the moved point :math:`q` (from autograd through ``grid_sample``) and a left
  twist :math:`(\omega, v)` about the pivot :math:`c`, the Jacobian row is :math:`[(q - c) \times g,\; g]` and the
  step solves :math:`(H + \mu\,\mathrm{diag} H)\,\delta = -J^\top W r` (summed in float64). A step that raises the
  cost is refused and :math:`\mu` grows tenfold, to 1 at least. A step below ``tol``, or whose predicted gain is
  below the float32 rounding of the cost, has converged. Adam and LBFGS on the same objective are selectable
  (:class:`~artiseg.config.PoseOptimizer`).
* **noise** -- closed form, :math:`\sigma_{ti}^2 = \sum_y \lambda_i r_{ti}^2 / \sum_y \lambda_i`, floored.
* **MRF** -- :math:`\alpha, \beta` maximise :math:`\sum_{y,i} \lambda_i \log \pi_i`, a concave multinomial
  logistic likelihood, solved by projected Newton with :math:`0 \le \beta \le \beta_{max}` and
  :math:`\alpha_0 = 0`.

For tracking (no posterior yet) the pose solver takes Cauchy weights
:math:`1 / (1 + (r / c)^2)` (iteratively reweighted least squares), so it locks onto the dominant motion.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from torch import Tensor

from ..config.fit import PoseOptimizer
from .distance import CHUNK_VOXELS, BlockFields, FrameFields
from .grid import grid_affine
from .poses import PoseField, apply_twist, reorthonormalize, transform_points
from .robust import cauchy_rho, cauchy_weight
from .state import PoseStepInfo
from .warp import distance_residuals, sample_points

__all__ = [
    "PoseProblem",
    "pack_points",
    "pack_sizes",
    "part_groups",
    "frame_chunks",
    "reads_are_free",
    "cheapest_starts",
    "optimize_poses",
    "update_sigma",
    "update_mrf",
]


@dataclasses.dataclass
class PoseProblem:
    """The fixed data of a motion estimate.

    Attributes:
        fields: ``(T, D, H, W)`` signed distance of the frames whose poses are sought, a
            :class:`~artiseg.core.distance.FrameFields` (a tensor given is wrapped, not copied) or
            :class:`~artiseg.core.distance.BlockFields`.
        points: ``(P, 3)`` frame-0 world points of the object voxels.
        ref_values: ``(P,)`` frame-0 signed distance at those points.
        spacing, origin: ``(3,)`` of the grid.
    """

    fields: FrameFields | BlockFields
    points: Tensor
    ref_values: Tensor
    spacing: Tensor
    origin: Tensor

    def __post_init__(self) -> None:
        if isinstance(self.fields, Tensor):
            self.fields = FrameFields.of(self.fields)

    def residuals(self, rotation: Tensor, translation: Tensor, index: Tensor | None = None) -> Tensor:
        """``r = S_t(F y) - S_0(y)``: ``(T, R, P')`` for poses ``(T, R, 3, 3)``, ``(T, R, 3)`` and point indices
        ``(R, P')`` (default: all points for every part)."""
        pts, ref = self._points(index, rotation.shape[1])
        return distance_residuals(self.fields.dense(), rotation, translation, pts, ref, self.spacing, self.origin)

    def frame(self, t: int) -> PoseProblem:
        """The same points on frame ``t`` alone."""
        return self.frames(slice(t, t + 1))

    def frames(self, index: slice | Tensor) -> PoseProblem:
        """The same points on the frames ``index`` (a slice, or a long tensor of frame numbers); nothing is
        copied until the fields are read."""
        return PoseProblem(self.fields.frames(index), self.points, self.ref_values, self.spacing, self.origin)

    def chunks(self, per_frame: int, budget: int = 1 << 22, copied: int = CHUNK_VOXELS) -> list[slice]:
        """The problem's frames a chunk at a time (:func:`frame_chunks`): at most ``budget`` of ``per_frame``
        samples, and, where reading the fields copies them (:attr:`FrameFields.copies`), a float32 copy of at most
        ``copied`` voxels (one frame at least)."""
        return frame_chunks(
            len(self.fields), per_frame, budget, self.fields.shape[1:].numel() if self.fields.copies else 0, copied
        )

    def dense(self) -> PoseProblem:
        """The same problem with its fields materialised (:meth:`FrameFields.dense`), for solvers that read them
        many times."""
        return PoseProblem(self.fields.dense(), self.points, self.ref_values, self.spacing, self.origin)

    def _points(self, index: Tensor | None, parts: int) -> tuple[Tensor, Tensor]:
        if index is None:
            return self.points.expand(parts, -1, -1), self.ref_values.expand(parts, -1)
        return self.points[index], self.ref_values[index]


_GAUSS_NEWTON_POINTS = 1 << 18  # (frame, part, point) triples Gauss-Newton solves (or costs are taken) at once
# Field voxels a Gauss-Newton chunk copies where the fields are kept compact (2 frames at 128^3, 16 at 64^3): packed in
# groups, a chunk's samples allow more frames than one padded batch did, and at 128^3 x 200 the 8 frames that
# CHUNK_VOXELS allows took the EM's pose solves from 8-11 MB over the fit's memory to 134-147 MB (2 frames: 6-8 MB).
_GAUSS_NEWTON_COPIED = 1 << 22


def frame_chunks(
    frames: int, per_frame: int, budget: int = 1 << 22, voxels: int = 0, copied: int = CHUNK_VOXELS
) -> list[slice]:  # fmt: skip
    """The frames ``0..frames-1`` a chunk at a time, each at most ``budget`` of ``per_frame`` samples and ``copied``
    (default :data:`~artiseg.core.distance.CHUNK_VOXELS`) of ``voxels`` field voxels a frame (one frame at least):
    bounded working memory where each frame is computed alone."""
    step = max(1, min(budget // max(per_frame, 1), copied // max(voxels, 1)))
    return [slice(s, min(s + step, frames)) for s in range(0, frames, step)]


def pack_sizes(weights: Tensor, min_weight: float) -> Tensor:
    """``(R,)`` long: the number of points :func:`pack_points` keeps for each part. Read them with the other values
    an EM iteration reads back, and the packing itself waits on nothing."""
    return _kept(weights, min_weight).sum(1)


_GROUP_OVERHEAD = 1 << 14  # a pose solve's fixed cost, in (frame, part, point) samples: about 10 ms on a 2-core CPU


def part_groups(sizes: Sequence[int], frames: int, overhead: int = _GROUP_OVERHEAD) -> list[list[int]]:
    """The parts ``0..R-1`` in groups that the pose solver packs and solves apart, each padded to its largest part's
    ``sizes`` (points kept, :func:`pack_sizes`), the largest parts first.

    One batch pads every part's points to the largest part's: a tree's body of 1,200 voxels among links of 50 to 500
    made the 30-link creature's batches 5.4 times its points. Each group instead costs ``frames`` times its parts
    times its largest size, plus ``overhead`` samples (the operations of a solve, whatever its size); the partition
    of the parts sorted by size into runs that costs least is found by dynamic programming (R^2 steps). Each (frame,
    part) is its own problem, so a part solved in any group reaches the same poses up to the rounding of the float32
    sums over its padded points."""
    order = sorted(range(len(sizes)), key=lambda k: -max(int(sizes[k]), 1))
    big = [max(int(sizes[k]), 1) for k in order]
    n = len(order)
    best = [0.0] + [float("inf")] * n  # best[i]: the cheapest partition of the i largest parts
    cut = [0] * (n + 1)
    for i in range(1, n + 1):
        for j in range(i):  # the last group: sorted parts j..i-1, padded to big[j]
            c = best[j] + frames * (i - j) * big[j] + overhead
            if c < best[i]:
                best[i], cut[i] = c, j
    groups, i = [], n
    while i > 0:
        groups.append(order[cut[i] : i])
        i = cut[i]
    return groups[::-1]


def _kept(weights: Tensor, min_weight: float) -> Tensor:
    keep = weights >= min_weight * weights.amax(dim=1, keepdim=True).clamp(min=1e-12)
    return keep & (weights > 0)


def pack_points(weights: Tensor, min_weight: float, size: int | None = None) -> tuple[Tensor, Tensor]:
    """For each part, the points whose weight reaches ``min_weight`` (times the part's largest weight).

    Args:
        weights: ``(R, P)`` non-negative.
        size: the padded length, at least the largest of :func:`pack_sizes` (read here when not given: a host read).

    Returns:
        ``index`` ``(R, P')`` long and ``w`` ``(R, P')``: each part's points padded to the longest list; the
        padding repeats point 0 with weight 0.
    """
    keep = _kept(weights, min_weight)
    n = int(keep.sum(1).max().clamp(min=1)) if size is None else size
    order = torch.argsort(keep.to(torch.int8), dim=1, descending=True, stable=True)[:, :n]
    valid = torch.gather(keep, 1, order)
    w = torch.where(valid, torch.gather(weights, 1, order), torch.zeros((), dtype=weights.dtype, device=weights.device))
    return torch.where(valid, order, torch.zeros_like(order)), w


def reads_are_free(device: torch.device) -> bool:
    """Whether reading a value back to Python costs nothing on ``device``: on the CPU there is no queue to drain, so
    the pose solver stops as soon as every problem has converged; on an accelerator it runs its iteration count
    (converged problems take no step, so the result is the same) and never waits on the device."""
    return device.type == "cpu"


def _evaluate(
    problem: PoseProblem, rot: Tensor, trans: Tensor, pts: Tensor, ref: Tensor, affine: tuple[Tensor, Tensor]
) -> tuple[Tensor, ...]:
    """Residuals ``(T, R, P')``, moved points and the gradient of the field there, both ``(T, R, P', 3)``;
    ``affine``: the fields' :func:`~artiseg.core.grid.grid_affine`."""
    with torch.enable_grad():
        moved = transform_points(rot, trans, pts).detach().requires_grad_(True)
        values = sample_points(problem.fields.data, moved, problem.spacing, problem.origin, affine=affine)
        (grad,) = torch.autograd.grad(values.sum(), moved)
    return values.detach() - ref, moved.detach(), grad


@dataclasses.dataclass(frozen=True)
class _Linearisation:
    """The Gauss-Newton model of every (frame, part) problem at its current poses, all ``(T, R, ...)``: the normal
    equations ``hess`` ``(6, 6)`` and ``grad`` ``(6,)`` of the twist about ``pivot`` ``(3,)``, the farthest point's
    distance from it ``radius`` and ``flat``, the model gain below which a step is lost in the float32 rounding of
    the cost. A refused step leaves it as it was, so an iteration keeps these and not the ``(T, R, P)`` residuals,
    points and gradients they come from."""

    hess: Tensor
    grad: Tensor
    pivot: Tensor
    radius: Tensor
    flat: Tensor

    def where(self, accept: Tensor, other: _Linearisation) -> _Linearisation:
        """This model where ``accept`` ``(T, R)``, else ``other``'s."""
        pick = [accept[(...,) + (None,) * (x.ndim - accept.ndim)] for x in (self.hess, self.grad, self.pivot)]
        return _Linearisation(
            torch.where(pick[0], self.hess, other.hess), torch.where(pick[1], self.grad, other.grad),
            torch.where(pick[2], self.pivot, other.pivot), torch.where(accept, self.radius, other.radius),
            torch.where(accept, self.flat, other.flat),
        )  # fmt: skip


def _linearise(
    w: Tensor, r: Tensor, q: Tensor, g: Tensor, robust_scale: float | None, rounding: Tensor
) -> _Linearisation:
    """The Gauss-Newton model at residuals ``r`` ``(T, R, P)``, moved points ``q`` and field gradients there ``g``
    ``(T, R, P, 3)``, with weights ``w`` ``(T, R, P)``."""
    we = w * cauchy_weight(r, robust_scale)
    norm = we.sum(-1, keepdim=True).clamp(min=1e-12)
    pivot = (we.unsqueeze(-1) * q).sum(-2) / norm
    arm = q - pivot.unsqueeze(-2)
    (a0, a1, a2), (g0, g1, g2) = arm.unbind(-1), g.unbind(-1)  # [arm x g, g], written out: 40% quicker
    jac = torch.stack([a1 * g2 - a2 * g1, a2 * g0 - a0 * g2, a0 * g1 - a1 * g0, g0, g1, g2, r], dim=-1)
    # The normal equations summed in float64: a float32 sum over the points rounds with the kernel the batch
    # size picks (a chunk of frames solved alone would take another path), a float64 one far below float32.
    # One product gives both: J^T W [J, r].
    wjac = (we.unsqueeze(-1) * jac[..., :6]).double()
    normal = wjac.transpose(-1, -2) @ jac.double()
    # Rounding the points moves a cost by about rounding * sqrt(sum_p (w_p rho'(r_p) |g_p|)^2) (a random walk; the
    # sum's own rounding is far less). A step whose model gain is no more has converged and is not taken:
    # comparing the two costs would decide it, and whether the solve goes on, by their last bits.
    flat = rounding * ((we * r).square() * g.square().sum(-1)).sum(-1).sqrt()
    return _Linearisation(normal[..., :6], normal[..., 6], pivot, arm.norm(dim=-1).amax(-1), flat)


def _gauss_newton(
    problem: PoseProblem,
    rot: Tensor,
    trans: Tensor,
    index: Tensor,
    weights: Tensor,
    *,
    iterations: int,
    damping: float,
    tol: float,
    robust_scale: float | None,
) -> tuple[Tensor, Tensor, PoseStepInfo]:
    problem = problem.dense()  # read many times below: materialised once (its .fields.data are the frames')
    pts, ref = problem.points[index], problem.ref_values[index]
    w = weights.expand(rot.shape[0], -1, -1) if weights.ndim == 2 else weights
    max_step = 4.0 * problem.spacing.min()  # tensors, not floats: nothing here is read back to the host
    # float32 rounds a moved point (its world coordinates, then its place in the grid) by about eps * span
    span = (problem.origin.abs() + problem.spacing * problem.spacing.new_tensor(problem.fields.shape[-3:])).max()
    rounding = 4.0 * torch.finfo(problem.fields.dtype).eps * span
    early_exit = reads_are_free(rot.device)
    affine = grid_affine(problem.fields.shape[-3:], problem.spacing.to(pts.dtype), problem.origin.to(pts.dtype))
    r, q, g = _evaluate(problem, rot, trans, pts, ref, affine)
    cost = (w * cauchy_rho(r, robust_scale)).sum(-1)
    model = _linearise(w, r, q, g, robust_scale, rounding)
    del r, q, g  # the model holds what the iterations read of them: one (T, R, P) set alive at a time, the trial's
    mu = torch.full_like(cost, damping)
    # A (frame, part) without weight has nothing to fit: leave it where it is.
    done = w.sum(-1) <= 1e-6
    its = torch.zeros_like(cost, dtype=torch.long)
    for it in range(iterations):
        diag = torch.diagonal(model.hess, dim1=-2, dim2=-1)
        lm = model.hess + (mu.double().unsqueeze(-1) * diag + 1e-9 * diag.sum(-1, keepdim=True) + 1e-12).diag_embed()
        # a failed solve: not finite, no step
        step = -torch.linalg.solve_ex(lm, model.grad.unsqueeze(-1))[0].squeeze(-1)
        hess, grad, step = model.hess.to(cost.dtype), model.grad.to(cost.dtype), step.to(cost.dtype)
        step = torch.where(done.unsqueeze(-1) | ~torch.isfinite(step), torch.zeros_like(step), step)
        # Trust region: no step moves a point by more than `max_step` (a few voxels).
        moved_by = step[..., :3].norm(dim=-1) * model.radius + step[..., 3:].norm(dim=-1)
        step = step * (max_step / moved_by.clamp(min=max_step)).unsqueeze(-1)
        new_rot, new_trans = apply_twist(rot, trans, step, model.pivot)
        new_r, new_q, new_g = _evaluate(problem, new_rot, new_trans, pts, ref, affine)
        new_cost = (w * cauchy_rho(new_r, robust_scale)).sum(-1)
        gain = -(grad * step).sum(-1) - 0.5 * torch.einsum("tka,tkab,tkb->tk", step, hess, step)
        flat = gain <= model.flat
        accept = (new_cost <= cost) & ~done & ~flat
        moved_by = moved_by.clamp(max=max_step)
        its = its + (~done).long()
        # A refused step is followed by one about half as long at most (mu >= 1), however low mu had fallen.
        mu = torch.where(accept, mu * 0.3, (mu * 10).clamp(min=1.0)).clamp(1e-8, 1e8)
        done = done | flat | (accept & (moved_by < tol)) | (mu >= 1e8)
        last = it == iterations - 1 or (early_exit and bool(done.all()))
        if early_exit and bool(accept.all()):  # on the CPU: the common case without selecting
            rot, trans, cost = new_rot, new_trans, new_cost
            if not last:
                model = _linearise(w, new_r, new_q, new_g, robust_scale, rounding)
        elif not early_exit or bool(accept.any()):  # (on the CPU, a step none took changes nothing)
            rot = torch.where(accept[..., None, None], new_rot, rot)
            trans = torch.where(accept[..., None], new_trans, trans)
            cost = torch.where(accept, new_cost, cost)
            if not last:  # the model at the new poses where the step was taken, else the old one
                model = _linearise(w, new_r, new_q, new_g, robust_scale, rounding).where(accept, model)
        del new_r, new_q, new_g
        if last:
            break
    return rot, trans, PoseStepInfo(its, done, cost)


def _torch_optimizer(
    problem: PoseProblem,
    rot: Tensor,
    trans: Tensor,
    index: Tensor,
    weights: Tensor,
    *,
    optimizer: PoseOptimizer,
    iterations: int,
    lr: float,
    tol: float,
    robust_scale: float | None,
) -> tuple[Tensor, Tensor, PoseStepInfo]:
    problem = problem.dense()  # read many times below: materialised once (its .fields.data are the frames')
    pts, ref = problem.points[index], problem.ref_values[index]
    w = weights.expand(rot.shape[0], -1, -1) if weights.ndim == 2 else weights
    with torch.no_grad():
        q = transform_points(rot, trans, pts)
        pivot = (w.unsqueeze(-1) * q).sum(-2) / w.sum(-1, keepdim=True).clamp(min=1e-12)
        scale = float((q - pivot.unsqueeze(-2)).norm(dim=-1).max().clamp(min=1e-6))
    field = PoseField(rot, trans, pivot, scale)
    norm = w.sum().clamp(min=1e-12)

    def loss() -> Tensor:
        new_rot, new_trans = field()
        r = distance_residuals(problem.fields.data, new_rot, new_trans, pts, ref, problem.spacing, problem.origin)
        return (w * cauchy_rho(r, robust_scale)).sum() / norm

    def run(steps: int) -> None:
        if steps <= 0:
            return
        if optimizer is PoseOptimizer.LBFGS:

            def closure() -> Tensor:
                opt.zero_grad()
                value = loss()
                value.backward()
                return value

            opt.param_groups[0]["max_iter"] = steps
            opt.step(closure)
        else:
            for _ in range(steps):
                opt.zero_grad()
                loss().backward()
                opt.step()

    if optimizer is PoseOptimizer.LBFGS:
        opt: torch.optim.Optimizer = torch.optim.LBFGS(
            field.parameters(), lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe", tolerance_change=1e-12
        )
    else:
        opt = torch.optim.Adam(field.parameters(), lr=lr)
    with torch.enable_grad():
        run(iterations - 1)  # all but the last step, whose size tells convergence
        before = field.twist.detach().clone()
        run(1)
    with torch.no_grad():
        new_rot, new_trans = field()
        r = problem.residuals(new_rot, new_trans, index)
        cost = (w * cauchy_rho(r, robust_scale)).sum(-1)
        last = field.twist - before
        moved_by = (last[..., :3].norm(dim=-1) + last[..., 3:].norm(dim=-1)) * scale
    frames, parts = rot.shape[:2]
    its = torch.full((frames, parts), iterations, dtype=torch.long, device=rot.device)
    return new_rot.detach(), new_trans.detach(), PoseStepInfo(its, moved_by < tol, cost)


def optimize_poses(
    problem: PoseProblem,
    rotation: Tensor,
    translation: Tensor,
    weights: Tensor,
    *,
    optimizer: PoseOptimizer = PoseOptimizer.GAUSS_NEWTON,
    iterations: int = 5,
    min_weight: float = 1e-3,
    damping: float = 1e-3,
    lr: float = 0.01,
    tol: float = 1e-3,
    robust_scale: float | None = None,
    frame_weights: Tensor | None = None,
    pack: int | None = None,
) -> tuple[Tensor, Tensor, PoseStepInfo]:
    """Maximise over the motions: ``min sum_y w_i(y) rho(r_ti(y))`` for every frame ``t`` and part ``i``.

    Args:
        problem: the fields and points.
        rotation: ``(T, R, 3, 3)``; translation: ``(T, R, 3)``: the start.
        weights: ``(R, P)`` per-point weight of each part (the posterior), shared by all frames.
        optimizer: Gauss-Newton (Levenberg-Marquardt), LBFGS or Adam.
        iterations: solver iterations.
        min_weight: points below this weight (relative to the part's largest) are left out.
        damping: initial Levenberg-Marquardt damping.
        lr: Adam's learning rate.
        tol: world-unit step below which a (frame, part) has converged (Gauss-Newton also stops where the model's
            gain of a step is below the rounding of the float32 cost).
        robust_scale: Cauchy scale (world units) of reweighting, or None for plain least squares.
        frame_weights: optional ``(T, R, P)`` per-frame factors of the weights (inlier responsibilities).
        pack: the parts' :func:`pack_sizes` ``(R,)`` as ints when the caller has read them (else they are read
            here). Gauss-Newton solves the parts in groups of like size (:func:`part_groups`), each padded to its
            largest part's points.

    Returns:
        The new rotation ``(T, R, 3, 3)``, translation ``(T, R, 3)`` and a :class:`PoseStepInfo`.
    """
    rotation = reorthonormalize(rotation)  # the updates' float32 drift, once per call (not per trial step)
    if optimizer is not PoseOptimizer.GAUSS_NEWTON:
        index, w = pack_points(weights, min_weight, None if pack is None else max([*pack, 1]))
        if frame_weights is not None:
            w = w * torch.gather(frame_weights, 2, index.expand(frame_weights.shape[0], -1, -1))
        return _torch_optimizer(
            problem, rotation, translation, index, w,
            optimizer=optimizer, iterations=iterations, lr=lr, tol=tol, robust_scale=robust_scale,
        )  # fmt: skip
    sizes = pack_sizes(weights, min_weight).tolist() if pack is None else list(pack)
    groups: list[tuple[Tensor | slice, Tensor, Tensor]] = []  # (parts, index, w) of each group packed alike
    found = part_groups(sizes, rotation.shape[0], _GROUP_OVERHEAD)
    for group in found:
        # the parts' places: all of them in order for one group; else copied to the device without waiting on it
        k = slice(None) if len(found) == 1 else torch.tensor(group).to(rotation.device, non_blocking=True)
        index, w = pack_points(weights[k], min_weight, max([*(sizes[g] for g in group), 1]))
        if frame_weights is not None:  # the group's (T, R_g, P'_g) factors, gathered without copying its (T, R_g, P)
            w = w * (frame_weights[:, k[:, None], index] if isinstance(k, Tensor)
                     else torch.gather(frame_weights, 2, index.expand(frame_weights.shape[0], -1, -1)))  # fmt: skip
        groups.append((k, index, w))
    # Each (frame, part) is its own problem: solving the frames a chunk at a time gives the same poses (the
    # normal equations are summed in float64, which float32 batched reductions, rounding with the batch size,
    # would not) and bounds the solver's working memory (some 50 floats per frame, part and point: about 50 MB
    # for a batch of _GAUSS_NEWTON_POINTS; all of the 128^3 arm's 201 frames at once took 1.2 GB). A batch of
    # 2^18 rather than 2^20 took the 19-link hexapod's peak from 920 to 760 MB at the same speed. A chunk's fields
    # are read once for all its groups.
    solve = dict(iterations=iterations, damping=damping, tol=tol, robust_scale=robust_scale)
    rot, trans = torch.empty_like(rotation), torch.empty_like(translation)
    its = torch.empty(rotation.shape[:2], dtype=torch.long, device=rotation.device)
    converged = torch.empty(rotation.shape[:2], dtype=torch.bool, device=rotation.device)
    cost = rotation.new_empty(rotation.shape[:2])
    for s in problem.chunks(sum(int(index.numel()) for _, index, _ in groups), _GAUSS_NEWTON_POINTS,
                            _GAUSS_NEWTON_COPIED):  # fmt: skip
        sub = problem.frames(s).dense()
        for k, index, w in groups:
            r, t, info = _gauss_newton(
                sub, rotation[s][:, k], translation[s][:, k], index, w[s] if w.ndim == 3 else w, **solve
            )  # type: ignore[arg-type]
            rot[s, k], trans[s, k], its[s, k], converged[s, k], cost[s, k] = (
                r, t, info.iterations, info.converged, info.cost
            )  # fmt: skip
    return rot, trans, PoseStepInfo(its, converged, cost)


def cheapest_starts(
    problem: PoseProblem,
    rotations: Tensor,
    translations: Tensor,
    weights: Tensor,
    *,
    cap: float,
    min_weight: float = 1e-3,
) -> tuple[Tensor, Tensor]:
    """Of several candidate poses for every (frame, part), the one whose residuals fit the part's points best.

    The cost is the weighted squared residual capped at ``cap`` (world units): a candidate far off costs the same
    however far. Ties go to the first candidate.

    Args:
        problem: the fields of the T frames and the points.
        rotations: ``(C, T, R, 3, 3)`` and translations ``(C, T, R, 3)``: C candidates.
        weights: ``(R, P)`` per-point weight of each part.

    Returns:
        ``(T, R, 3, 3)`` and ``(T, R, 3)``.
    """
    index, w = pack_points(weights, min_weight)

    def cost(span: slice) -> Tensor:  # (C, F, R) of the frames' span
        sub = problem.frames(span).dense()
        return torch.stack([(w * sub.residuals(r[span], t[span], index).square().clamp(max=cap * cap)).sum(-1)
                            for r, t in zip(rotations, translations, strict=True)])  # fmt: skip

    with torch.no_grad():
        costs = torch.cat([cost(s) for s in problem.chunks(int(index.numel()), _GAUSS_NEWTON_POINTS)], 1)  # (C, T, R)
    best = costs.argmin(0)  # (T, R): the first of equal costs
    pick = best[None, ..., None]
    rot = torch.gather(rotations, 0, pick[..., None].expand(1, *rotations.shape[1:]))[0]
    trans = torch.gather(translations, 0, pick.expand(1, *translations.shape[1:]))[0]
    return rot, trans


def update_sigma(residual: Tensor, weights: Tensor, sigma_min: float) -> Tensor:
    """Closed-form noise levels.

    Args:
        residual: ``(T, R, P)``; weights: ``(R, P)`` posteriors of the parts, or ``(T, R, P)`` (posterior times
            inlier responsibility).
        sigma_min: floor, world units.

    Returns:
        ``(T, R)``: ``sqrt(sum_y w r^2 / sum_y w)``, at least ``sigma_min``.
    """
    w = weights.expand_as(residual)
    num = (w * residual * residual).sum(-1)
    den = w.sum(-1).clamp(min=1e-12)
    return (num / den).sqrt().clamp(min=sigma_min)


_MRF_STEPS = (1.0, 0.5, 0.25, 0.0625, 0.0)  # the step lengths each Newton iteration of update_mrf tries at once
_MRF_CONVERGED = 1e-12  # update_mrf stops on the CPU once a step moves theta by less (relative): 1e-5 of float32's
_MRF_RIDGE = 1e-6  # the objective's ridge on alpha (it keeps alpha finite for a label no voxel takes)


def _mrf_objective(lam: Tensor, kappa: Tensor, linear: Tensor, theta: Tensor) -> Tensor:
    """``-sum_y sum_i lambda_i log pi_i / P + ridge |alpha|^2`` at ``theta = (alpha_1..alpha_{C-1}, beta)``:
    ``sum_y lambda . z`` is linear in ``theta`` (``linear`` ``(C,)``: ``sum_y lambda_i`` for ``i >= 1``, then
    ``sum_y lambda . kappa``), and only the log-partition ``sum_y (sum_i lambda_i) logsumexp_i z`` costs a pass."""
    alpha = torch.cat([theta.new_zeros(1), theta[:-1]])
    partition = (lam.sum(0) * torch.logsumexp(alpha.unsqueeze(-1) + theta[-1] * kappa, dim=0)).sum()
    return (partition - linear @ theta) / lam.shape[1] + _MRF_RIDGE * theta[:-1].square().sum()


def _mrf_newton_step(lam: Tensor, kappa: Tensor, theta: Tensor, beta_max: float) -> Tensor:
    """The Newton step of :func:`_mrf_objective` at ``theta`` ``(C,)``; with ``beta`` held where it lies at a bound
    the objective pushes it past (or always, for ``beta_max <= 0``), the step of the ``alpha`` alone."""
    c, n = lam.shape
    alpha, beta = torch.cat([theta.new_zeros(1), theta[:-1]]), theta[-1]
    pi = torch.softmax(alpha.unsqueeze(-1) + beta * kappa, dim=0)  # (C, P)
    s = lam.sum(0)  # (P,): 1 for posteriors
    sp = s * pi
    err = sp - lam  # d(objective * P)/dz
    pk = (pi * kappa).sum(0)  # (P,) the expected count under the prior
    eye = torch.eye(c - 1, dtype=theta.dtype, device=theta.device)
    grad = torch.cat([err[1:].sum(1) / n + 2 * _MRF_RIDGE * theta[:-1], ((err * kappa).sum() / n).reshape(1)])
    h_aa = (torch.diag(sp[1:].sum(1)) - sp[1:] @ pi[1:].T) / n + 2 * _MRF_RIDGE * eye
    h_ab = (sp[1:] * (kappa[1:] - pk)).sum(1) / n
    h_bb = (s * ((pi * kappa * kappa).sum(0) - pk * pk)).sum() / n + 1e-12
    hess = torch.cat([torch.cat([h_aa, h_ab[:, None]], 1), torch.cat([h_ab, h_bb.reshape(1)])[None]], 0)
    full = -torch.linalg.solve_ex(hess, grad)[0]  # solve_ex: no error check, which would wait on the device
    alone = torch.cat([-torch.linalg.solve_ex(h_aa, grad[:-1])[0], grad.new_zeros(1)])
    held = (beta <= 0) & (grad[-1] > 0) | (beta >= beta_max) & (grad[-1] < 0) | (beta_max <= 0)
    step = torch.where(held, alone, full)
    return torch.where(torch.isfinite(step), step, torch.zeros_like(step))


def update_mrf(
    posterior: Tensor, counts: Tensor, alpha: Tensor, beta: Tensor, *, beta_max: float, iterations: int = 8
) -> tuple[Tensor, Tensor]:
    """Maximise ``sum_y sum_i lambda_i log pi_i(alpha, beta)`` with ``alpha_0 = 0`` and ``0 <= beta <= beta_max``.

    The objective is the log-likelihood of a multinomial logistic model, concave in ``(alpha, beta)``: a fixed number
    of projected Newton iterations (float64), each trying the step lengths :data:`_MRF_STEPS` at once and keeping the
    best (the length 0 among them, so the objective never falls), from the given start. No value is read back to
    the host on an accelerator: the step is chosen on the tensors' device, so the E-M loop does not wait on it (a
    LBFGS line search read its values some 60 times an iteration). On the CPU (:func:`reads_are_free`) it stops once
    a step moves theta by less than :data:`_MRF_CONVERGED` (relative): Newton's steps shrink quadratically, the
    later ones would move it by float64 rounding, and the result is float32 (5.3 of the 8 iterations, on average,
    over the fits of a 12- and a 30-link tree).

    Args:
        posterior: ``(C, P)``; counts: ``(C, P)`` the neighbour counts the prior is computed from.
        alpha: ``(C,)`` start; beta: scalar start.
        beta_max: ``beta``'s upper bound (``<= 0``: ``beta`` is 0).
        iterations: Newton iterations (from a warm start of the last EM iteration, 2-4 reach float64 rounding).

    Returns:
        The new ``alpha`` ``(C,)`` and ``beta`` (scalar tensor).
    """
    lam, kappa = posterior.detach().double(), counts.detach().double()
    top = max(float(beta_max), 0.0)
    theta = torch.cat([alpha[1:].detach().double(), beta.detach().double().clamp(0.0, top).reshape(1)])
    lengths = lam.new_tensor(_MRF_STEPS)
    linear = torch.cat([lam[1:].sum(1), (lam * kappa).sum().reshape(1)])
    value = _mrf_objective(lam, kappa, linear, theta)
    early_exit = reads_are_free(lam.device)
    for _ in range(iterations):
        step = _mrf_newton_step(lam, kappa, theta, top)
        trials = theta + lengths[:, None] * step
        trials[:, -1] = trials[:, -1].clamp(0.0, top)
        values = torch.stack([_mrf_objective(lam, kappa, linear, t) for t in trials[:-1]] + [value])
        best = torch.nan_to_num(values, nan=float("inf")).argmin().reshape(1)  # picked on the device: no read
        new_theta, value = trials.index_select(0, best)[0], values.index_select(0, best)[0]
        moved = (new_theta - theta).abs().max() / (1.0 + theta.abs().max()) if early_exit else None
        theta = new_theta
        if moved is not None and float(moved) < _MRF_CONVERGED:  # far below float32 (alpha's type): stop here
            break
    new_alpha = torch.cat([theta.new_zeros(1), theta[:-1]]).to(alpha.dtype)
    return new_alpha, theta[-1].to(alpha.dtype)
