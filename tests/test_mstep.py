"""The M-step recovers a known motion of a two-part phantom; sigma and MRF updates are the closed forms."""

import math

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from artiseg.config.fit import PoseOptimizer
from artiseg.core.distance import signed_distance
from artiseg.core.grid import voxel_centres
from artiseg.core.mrf import mrf_log_prior
from artiseg.core.mstep import PoseProblem, cheapest_starts, optimize_poses, pack_points, update_mrf, update_sigma
from artiseg.core.poses import identity_poses, transform_points

N = 32


def _ellipsoid(idx, centre, semi):
    return (((idx - torch.tensor(centre)) / torch.tensor(semi)) ** 2).sum(-1) <= 1


def phantom():
    """Two asymmetric blobs; blob 2 turns by 8 degrees about a skew axis and shifts by (1, -1.5, 0.5)."""
    idx = torch.stack(torch.meshgrid(*[torch.arange(N, dtype=torch.float64)] * 3, indexing="ij"), -1)
    rot = axis_angle_to_rotation_matrix(
        (torch.tensor([[0.3, 1.0, 0.5]], dtype=torch.float64) / math.sqrt(1.34)) * math.radians(8)
    )[0]
    centre = torch.tensor([16.0, 16.0, 20.0], dtype=torch.float64)
    trans = centre - rot @ centre + torch.tensor([1.0, -1.5, 0.5], dtype=torch.float64)

    def blobs(points):
        return _ellipsoid(points, (16.0, 16.0, 20.0), (5.0, 3.0, 6.0)) | _ellipsoid(
            points, (19.0, 16.0, 24.0), (2.0, 2.0, 3.0)
        )

    a0 = _ellipsoid(idx, (16.0, 14.0, 9.0), (4.0, 6.0, 3.0)) | _ellipsoid(idx, (12.0, 14.0, 8.0), (2.0, 2.0, 2.0))
    b0 = blobs(idx) & ~a0
    back = (idx - trans) @ rot  # ref_from_frame applied to frame-1 voxels
    b1 = blobs(back)
    occ = torch.stack([a0 | b0, a0 | b1])
    return occ, a0, b0, rot, trans


def phantom_problem(fields=None):
    """The phantom's pose problem (frame 1's field, or ``fields``) and its two parts' weights ``(2, P)``."""
    occ, a0, b0, _, _ = phantom()
    sdf = signed_distance(occ, smooth=0.6)
    spacing, origin = torch.ones(3), torch.zeros(3)
    pts, flat = voxel_centres(occ[0], spacing, origin)
    fields = sdf[1:] if fields is None else fields(sdf)
    problem = PoseProblem(fields, pts, sdf[0].flatten()[flat], spacing, origin)
    return problem, torch.stack([a0.flatten()[flat], b0.flatten()[flat]]).float()


@pytest.mark.parametrize(
    "optimizer,iterations", [("gauss_newton", 15), ("lbfgs", 60), pytest.param("adam", 300, marks=pytest.mark.slow)]
)
def test_recovers_known_motion_of_two_part_phantom(optimizer, iterations):
    _, _, _, rot_true, trans_true = phantom()
    problem, weights = phantom_problem()
    pts = problem.points
    rot, trans = identity_poses(1, 2, like=pts)
    r, t, info = optimize_poses(
        problem, rot, trans, weights, optimizer=PoseOptimizer(optimizer), iterations=iterations, lr=0.01
    )
    b_pts = pts[weights[1] > 0].double()
    est = transform_points(r[0, 1].double(), t[0, 1].double(), b_pts)
    ref = transform_points(rot_true, trans_true, b_pts)
    epe_b = (est - ref).norm(dim=-1).mean()
    a_pts = pts[weights[0] > 0]
    epe_a = (transform_points(r[0, 0], t[0, 0], a_pts) - a_pts).norm(dim=-1).mean()
    start = (ref - b_pts).norm(dim=-1).mean()
    assert start > 1.5  # the motion to recover is real
    assert epe_b < 0.25, f"moving part end-point error {epe_b:.3f} voxel"
    assert epe_a < 0.1, f"fixed part end-point error {epe_a:.3f} voxel"
    assert info.cost.shape == (1, 2)
    if optimizer == "gauss_newton":
        assert bool(info.converged.all()) and int(info.iterations.max()) < iterations


@pytest.mark.parametrize("optimizer", ["gauss_newton", "lbfgs", "adam"])
def test_optimize_poses_returns_rotations_from_a_drifted_start(optimizer):
    # a start 1e-4 off orthonormal, as float32 updates leave it after a long fit: the solver repairs it
    problem, weights = phantom_problem()
    pts = problem.points
    rot, trans = identity_poses(1, 2, like=pts)
    rot = rot + 1e-4 * torch.randn(rot.shape, generator=torch.Generator().manual_seed(0))
    r, _, _ = optimize_poses(problem, rot, trans, weights, optimizer=PoseOptimizer(optimizer), iterations=3)
    assert float((r.transpose(-1, -2) @ r - torch.eye(3)).abs().max()) < 1e-6


def _set_partitions(items):
    """Every partition of the list ``items`` into non-empty groups."""
    if not items:
        yield []
        return
    first, rest = items[0], items[1:]
    for part in _set_partitions(rest):
        yield [[first], *part]
        for i in range(len(part)):
            yield [*part[:i], [first, *part[i]], *part[i + 1 :]]


def test_part_groups_partition_the_parts_at_the_least_cost():
    from artiseg.core.mstep import part_groups

    g = torch.Generator().manual_seed(0)
    for trial in range(30):
        parts = int(torch.randint(1, 7, (1,), generator=g))
        sizes = torch.randint(0, 3000, (parts,), generator=g).tolist()
        frames, overhead = 1 + trial, [0, 5000, 10**9][trial % 3]

        def cost(groups, sizes=sizes, frames=frames, overhead=overhead):
            return sum(frames * len(k) * max(max(sizes[i], 1) for i in k) + overhead for k in groups)

        groups = part_groups(sizes, frames, overhead)
        assert sorted(i for k in groups for i in k) == list(range(parts))
        assert cost(groups) == min(cost(p) for p in _set_partitions(list(range(parts))))  # every partition tried
    assert part_groups([500] * 4, 10) == [[0, 1, 2, 3]]  # alike: one batch
    assert part_groups([1200, 50, 60, 40], 40, 1000) == [[0], [2, 1, 3]]  # a body among small links: apart


def _random_starts(frames, seed, per_frame_weights):
    """The phantom on ``frames`` (a function of its fields), random starts and, optionally, per-frame weights: the
    problem, its points, the start's translation and a solver run from there."""
    problem, weights = phantom_problem(frames)
    pts = problem.points
    n = len(problem.fields)
    g = torch.Generator().manual_seed(seed)
    frame_weights = torch.rand(n, 2, len(pts), generator=g) if per_frame_weights else None
    rot, trans = identity_poses(n, 2, like=pts)
    trans = trans + torch.randn(n, 2, 3, generator=g)

    def solve():
        return optimize_poses(problem, rot, trans, weights, iterations=30, frame_weights=frame_weights)

    return problem, weights, pts, trans, solve


def _assert_same_solution(one, other, pts, start):
    """Two solves of the same problems agree (batched float32 reductions round differently with the batch's size and
    padding, which can change when a (frame, part) meets the convergence test, hence not its iteration count)."""
    moved = [transform_points(r, t, pts) for r, t in (one[:2], other[:2])]
    assert float((moved[0] - moved[1]).norm(dim=-1).max()) < 1e-3, "voxel"
    assert torch.allclose(one[2].cost, other[2].cost, rtol=1e-4, atol=1e-6)
    assert one[2].iterations.shape == other[2].iterations.shape == one[2].converged.shape == start.shape[:2]
    assert float((one[1] - start).abs().max()) > 0.1  # the solver moved: the comparison is not of two starts


@pytest.mark.parametrize("per_frame_weights", [False, True])
def test_parts_solved_in_groups_reach_the_poses_of_one_batch(monkeypatch, per_frame_weights):
    import artiseg.core.mstep as mstep

    fields = lambda sdf: torch.cat([sdf[1:], sdf[1:].flip(1)])  # noqa: E731  (2 frames)
    problem, weights, pts, start, solve = _random_starts(fields, 5, per_frame_weights)
    assert int((weights[0] > 0).sum()) != int((weights[1] > 0).sum())  # parts of unlike size
    monkeypatch.setattr(mstep, "_GROUP_OVERHEAD", 10**12)  # one batch, padded to the larger part
    whole = solve()
    monkeypatch.setattr(mstep, "_GROUP_OVERHEAD", 0)  # each part alone
    assert len(mstep.part_groups(mstep.pack_sizes(weights, 1e-3).tolist(), 2, 0)) == 2
    _assert_same_solution(whole, solve(), pts, start)


@pytest.mark.parametrize("per_frame_weights", [False, True])
def test_gauss_newton_solves_frames_in_chunks_with_the_same_result(monkeypatch, per_frame_weights):
    import artiseg.core.mstep as mstep

    fields = lambda sdf: torch.cat([sdf[1:], sdf[1:].flip(1), sdf[:1]])  # noqa: E731  (3 frames)
    problem, weights, pts, start, solve = _random_starts(fields, 3, per_frame_weights)
    whole = solve()
    monkeypatch.setattr(mstep, "_GAUSS_NEWTON_POINTS", 1)  # one frame a chunk
    _assert_same_solution(whole, solve(), pts, start)


def test_pack_points_leaves_out_the_points_below_the_relative_weight():
    w = torch.tensor([[1.0, 0.5, 1e-4, 0.0, 2e-3], [0.0, 4.0, 0.0, 0.0, 0.0]])
    index, packed = pack_points(w, 1e-3)
    # part 1 keeps points 0, 1 and 4 (at least 1e-3 of its largest weight); part 2 keeps point 1, padded with
    # point 0 at weight 0
    assert index.tolist() == [[0, 1, 4], [1, 0, 0]]
    assert torch.allclose(packed, torch.tensor([[1.0, 0.5, 2e-3], [4.0, 0.0, 0.0]]))
    index, packed = pack_points(w, 0.0)  # no threshold: every point of positive weight
    assert index.tolist() == [[0, 1, 2, 4], [1, 0, 0, 0]]


def test_a_gauss_newton_step_never_raises_the_cost_nor_moves_a_point_past_its_trust_region():
    # starts some 60 degrees and 7 voxels off, one undamped step each: a full Gauss-Newton step overshoots
    # on some of them, and the solver must keep the start there; none may move a point by more than 4 voxels
    problem, weights = phantom_problem()
    n = 24
    g = torch.Generator().manual_seed(1)
    rot = axis_angle_to_rotation_matrix(0.6 * torch.randn(n * 2, 3, generator=g)).reshape(n, 2, 3, 3)
    trans = 4.0 * torch.randn(n, 2, 3, generator=g)
    problem = PoseProblem(problem.fields.dense().expand(n, -1, -1, -1), problem.points, problem.ref_values,
                          problem.spacing, problem.origin)  # fmt: skip

    def cost(r, t):
        return (weights * 0.5 * problem.residuals(r, t) ** 2).sum(-1)

    before = cost(rot, trans)
    r, t, info = optimize_poses(problem, rot, trans, weights, iterations=1, damping=1e-8)
    after = cost(r, t)
    assert torch.allclose(info.cost, after, rtol=1e-4)
    assert bool((after <= before * (1 + 1e-5)).all())
    moved = (transform_points(r, t, problem.points) - transform_points(rot, trans, problem.points)).norm(dim=-1)
    moved = torch.where(weights > 0, moved, torch.zeros(())).amax(-1)  # (T, K): over each part's own points
    assert float(moved.max()) <= 4.0 + 1e-3
    assert int((moved > 3.5).sum()) > 0  # steps were taken to the bound: it is not met by standing still
    kept = int((moved < 1e-3).sum())
    assert 0 < kept < n  # some starts kept (the step would have raised their cost), most moved


def test_cheapest_starts_picks_each_frame_and_parts_best_candidate(monkeypatch):
    # candidates: the identity (right for the fixed part), the true motion (right for the moving part) and one
    # 5 voxels off; every (frame, part) gets its own best, and the far one never wins
    _, _, _, rot_true, trans_true = phantom()
    problem, weights = phantom_problem(lambda sdf: torch.cat([sdf[1:], sdf[1:]]))  # 2 frames alike
    eye, zero = torch.eye(3).expand(2, 2, 3, 3), torch.zeros(2, 2, 3)
    true_r, true_t = rot_true.float().expand(2, 2, 3, 3), trans_true.float().expand(2, 2, 3)
    far_t = true_t + torch.tensor([5.0, 0.0, 0.0])
    # frame 1 lists the candidates in another order: the choice follows the cost, not the position
    rots = torch.stack([torch.stack([eye[0], true_r[0]]), torch.stack([true_r[1], eye[1]]), true_r])
    trans = torch.stack([torch.stack([zero[0], true_t[0]]), torch.stack([true_t[1], zero[1]]), far_t])
    r, t = cheapest_starts(problem, rots, trans, weights, cap=2.0)
    assert r.shape == (2, 2, 3, 3) and t.shape == (2, 2, 3)
    import artiseg.core.mstep as mstep

    monkeypatch.setattr(mstep, "_GAUSS_NEWTON_POINTS", 1)  # a frame a batch: the same choice
    r1, t1 = cheapest_starts(problem, rots, trans, weights, cap=2.0)
    assert torch.equal(r1, r) and torch.equal(t1, t)
    for f in range(2):
        torch.testing.assert_close(t[f, 0], torch.zeros(3))  # the fixed part: the identity
        torch.testing.assert_close(t[f, 1], trans_true.float())  # the moving part: its true motion
        torch.testing.assert_close(r[f, 1], rot_true.float())


def test_cheapest_starts_caps_each_points_residual():
    # a ramp field S(x) = x_0 and ten points, one of them an outlier whose reference is 100 off: the identity fits
    # nine exactly, a shift of 1 fits none well but the outlier a little better. Capped at 2 the identity costs 4
    # and the shift 13; uncapped, the outlier's 10^4 would make the shift (9.8 10^3) the cheaper.
    ramp = torch.arange(20.0)[:, None, None].expand(20, 20, 20)[None]
    pts = torch.stack([torch.full((10,), 9.0), torch.arange(5.0, 15.0), torch.full((10,), 10.0)], -1)
    ref = pts[:, 0].clone()
    ref[3] += 100.0
    problem = PoseProblem(ramp, pts, ref, torch.ones(3), torch.zeros(3))
    eye = torch.eye(3).expand(2, 1, 1, 3, 3)
    trans = torch.stack([torch.zeros(1, 1, 3), torch.tensor([[[1.0, 0.0, 0.0]]])])
    _, t = cheapest_starts(problem, eye, trans, torch.ones(1, 10), cap=2.0)
    assert float(t.abs().max()) == 0.0
    _, t = cheapest_starts(problem, eye, trans, torch.ones(1, 10), cap=1000.0)
    assert float(t[0, 0, 0]) == 1.0


def test_update_sigma_is_weighted_rms():
    res = torch.tensor([[[1.0, 3.0, 100.0]]])
    w = torch.tensor([[1.0, 1.0, 0.0]])
    assert update_sigma(res, w, 0.01)[0, 0] == pytest.approx(math.sqrt(5.0))
    assert update_sigma(torch.zeros(1, 1, 3), w, 0.05)[0, 0] == pytest.approx(0.05)


def test_update_mrf_increases_objective_and_respects_bounds():
    torch.manual_seed(0)
    lam = torch.softmax(torch.randn(3, 200) * 3, 0)
    counts = lam * 20 + torch.rand(3, 200)  # neighbours agree with the voxel: beta should be positive
    alpha0, beta0 = torch.zeros(3), torch.tensor(0.1)

    def q(a, b):
        return (lam * mrf_log_prior(a, b, counts)).sum()

    alpha, beta = update_mrf(lam, counts, alpha0, beta0, beta_max=2.0)
    assert q(alpha, beta) > q(alpha0, beta0)
    assert 0 < float(beta) <= 2.0 and alpha[0] == 0


def test_per_frame_weights_select_each_parts_points():
    # every point weighs 1 for both parts, and the per-frame weights alone say which part a point is: if they
    # were ignored, both parts would fit the whole object and part B's motion would be lost
    _, _, _, rot_true, trans_true = phantom()
    problem, weights = phantom_problem()
    pts = problem.points
    rot, trans = identity_poses(1, 2, like=pts)
    ones = torch.ones_like(weights)
    r, t, _ = optimize_poses(problem, rot, trans, ones, iterations=15, frame_weights=weights[None])
    b_pts = pts[weights[1] > 0].double()
    epe_b = transform_points(r[0, 1].double(), t[0, 1].double(), b_pts) - transform_points(rot_true, trans_true, b_pts)
    a_pts = pts[weights[0] > 0]
    epe_a = transform_points(r[0, 0], t[0, 0], a_pts) - a_pts
    assert float(epe_b.norm(dim=-1).mean()) < 0.25 and float(epe_a.norm(dim=-1).mean()) < 0.1


@pytest.mark.parametrize("beta_max", [2.0, 0.05, 0.0])
def test_update_mrf_reaches_the_optimum(beta_max):
    # the objective is concave: at its optimum the gradient in alpha_1.. is 0, and so is the one in beta unless beta
    # sits at a bound the objective pushes it against (float64 Newton from a cold start: 1e-6 is far above rounding)
    torch.manual_seed(1)
    lam = torch.softmax(torch.randn(4, 500) * 3, 0)
    counts = lam * 20 + torch.rand(4, 500) * 3
    alpha, beta = update_mrf(lam, counts, torch.zeros(4), torch.tensor(0.3), beta_max=beta_max, iterations=12)
    a = alpha[1:].double().clone().requires_grad_(True)
    b = beta.double().clone().requires_grad_(True)
    q = (lam.double() * mrf_log_prior(torch.cat([a.new_zeros(1), a]), b, counts.double())).sum() / 500
    q = q - 1e-6 * (a * a).sum()
    ga, gb = torch.autograd.grad(q, [a, b])
    assert float(ga.abs().max()) < 1e-6 and alpha[0] == 0
    top = float(torch.tensor(beta_max))  # the bound in float32, as beta is returned
    if 0 < float(beta) < top:
        assert abs(float(gb)) < 1e-6
    else:  # at a bound: the objective rises past it
        assert float(beta) in (0.0, top) and (float(gb) > 0) == (float(beta) == top), float(gb)
