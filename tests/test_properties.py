"""Property tests of artiseg.fit over small random scenes (issue tracker: invariances and robustness).

Properties:

1. No NaN or inf in any output (labels, posterior, poses, diagnostics.loglik / sigma, alpha, beta): every fit in
   this module is checked (:func:`run_fit`), plus dedicated edge cases (noise, anisotropic spacing, origins far
   from 0, one moving part, nothing moving, one part).
2. Equivariance under grid-axis permutations (labels permuted, poses conjugated by the permutation P:
   R' = P R P^T, t' = P t, spacing and origin permuted) and flips (labels flipped, world axis negated, origin at
   the new first voxel: R' = F R F, t' = F t).
3. Origin shift d: t' = t + d - R d, labels and posterior identical; spacing scale s: t' = s t, labels identical.
4. A sequence played twice over (0..T-1, T-1..0) gives the same frame-0 segmentation.

Labels are compared up to renumbering: parts are matched by the Hungarian assignment on the confusion matrix of
parts 1..R (label 0 stays 0), and the share of object voxels (either side) whose matched labels differ is
counted. Poses are compared part by part after matching: the rotation angle between them (degrees) and the
largest difference of the displacements they give the part's frame-0 voxels (in voxels of the smallest
spacing), worst over frames and parts.

Scenes: :func:`chain_scene`, a chain of rigid rounded boxes with off-axis bumps (no symmetry), 24^3 world units,
5 frames (681 object voxels for seed 0); the 3-part arm of make_arm only where a property is exact or for NaN
checks: on a 20-24^3 grid the arm's hand is 20-30 voxels and its fit is chaotic (a last-bit change of the input,
spacing * 2, moved 11% of its labels and the hand's pose by 53 degrees, measured), so it cannot carry
tolerance-based comparisons.

Tolerances: where only float32 rounding differs (the same start, a permuted grid: the M-step's sums run in
another order) EM may move a few boundary voxels; each test states the worst figure measured over 3-5 seeds and
all transforms (torch 2.13 CPU, one thread) and a margin of 2-5 times it, and ``make test`` reruns this module under
every SIMD kernel set the CPU has. Exact properties (an origin shift) are tested exactly. About 25 s on one core.
One known issue is a strict xfail (IDENTITY_FRAME below): a frame identical to frame 0 outweighs the others.
"""

from __future__ import annotations

import functools
import math

import pytest
import torch
from scipy.optimize import linear_sum_assignment

import artiseg

F64 = torch.float64


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One intra-op thread for this module (the measured figures are single-threaded); restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ----------------------------------------------------------------------------------------------- scenes
def _rot(axis, angle):
    a = torch.as_tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    k = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def chain_scene(grid=24, frames=5, moving=(False, True), seed=0, angle=35.0, spacing=(1.0, 1.0, 1.0), axis=2):
    """A chain of len(moving) parts along world axis ``axis``, each a rounded box of unequal cross-section with
    an off-axis bump (so that no part is symmetric and every motion is observable). Part k turns about a hinge at
    its junction with part k-1 (the first part about its end), about a random axis across the chain, by up to
    ``angle`` degrees (ease-in/out over the frames), if moving[k]; each part carries the ones after it.
    The scene fills a world box of ``grid`` units a side, sampled at ``spacing`` (origin 0: voxel centres at
    ``spacing * index``); voxelised from the analytic distance like make_arm.

    Returns (volumes (T, D, H, W) bool, labels (D, H, W) 0..R, poses (T, R, 4, 4) in world units, spacing (3,)).
    """
    g = torch.Generator().manual_seed(seed)
    dt = torch.float64
    sp = torch.tensor(spacing, dtype=dt)
    shape = [int(round(grid / float(s))) for s in sp]
    r = len(moving)
    length = (grid - 8) / r
    mid = (grid - 1) / 2

    def along(u):  # a point on the chain's axis at coordinate u
        p = torch.full((3,), mid, dtype=dt)
        p[axis] = u
        return p

    x0 = 4.0
    centres = [along(x0 + length * (k + 0.5)) for k in range(r)]
    semi = []
    for k in range(r):
        across = [grid * 0.17 - 0.5 * k, grid * 0.12]
        s = torch.empty(3, dtype=dt)
        s[[a for a in range(3) if a != axis]] = torch.tensor(across, dtype=dt)
        s[axis] = length / 2 + 0.2
        semi.append(s)
    others = [a for a in range(3) if a != axis]
    bumps = []
    for k in range(r):
        ang = float(torch.rand(1, generator=g)) * 2 * math.pi
        off = torch.zeros(3, dtype=dt)
        off[others[0]] = math.cos(ang) * float(semi[k][others[0]])
        off[others[1]] = math.sin(ang) * float(semi[k][others[1]])
        off[axis] = (float(torch.rand(1, generator=g)) - 0.5) * length * 0.6
        bumps.append((centres[k] + off, grid * 0.09))
    axes = []
    for _ in range(r):
        a = torch.randn(3, generator=g, dtype=dt)
        a[axis] *= 0.3  # mostly across the chain: a bend, not a twist
        axes.append(a)
    hinges = [along(x0 + length * k) for k in range(r)]
    s = torch.linspace(0, 1, frames, dtype=dt)
    ease = 0.5 - 0.5 * torch.cos(math.pi * s)
    poses = torch.eye(4, dtype=dt).repeat(frames, r, 1, 1)
    for t in range(frames):
        chain = torch.eye(4, dtype=dt)
        for k in range(r):
            if moving[k]:
                rot = _rot(axes[k], math.radians(angle) * float(ease[t]))
                m = torch.eye(4, dtype=dt)
                m[:3, :3] = rot
                m[:3, 3] = hinges[k] - rot @ hinges[k]
                chain = chain @ m
            poses[t, k] = chain
    idx = torch.stack(torch.meshgrid(*[torch.arange(n, dtype=dt) for n in shape], indexing="ij"), -1) * sp
    vols = torch.zeros(frames, *shape, dtype=torch.bool)
    labels = torch.zeros(*shape, dtype=torch.long)
    for t in range(frames):
        sdfs = []
        for k in range(r):
            p = (idx - poses[t, k, :3, 3]) @ poses[t, k, :3, :3]  # R^T (x - t): the point in frame 0
            d = ((p - centres[k]) / semi[k]).abs()
            box = ((d**4).sum(-1) ** 0.25 - 1) * float(semi[k].min())
            ball = (p - bumps[k][0]).norm(dim=-1) - bumps[k][1]
            sdfs.append(torch.minimum(box, ball))
        best, arg = torch.stack(sdfs).min(0)
        vols[t] = best < 0
        if t == 0:
            labels = torch.where(best < 0, arg + 1, 0)
    occ = vols.any(0)
    for a in range(3):
        assert not bool(occ.narrow(a, 0, 1).any() or occ.narrow(a, shape[a] - 1, 1).any()), "the chain leaves the grid"
    return vols, labels, poses, sp


def anisotropic_arm(frames=5, noise=0.0, seed=0):
    """The arm on a grid of spacing (1.0, 0.5, 2.0): make_arm(grid=40, spacing=0.5) point-sampled every 2nd voxel
    along axis 0 and every 4th along axis 2 (its voxel i then sits at world 0.5 * (2i, j, 4k) = (1.0 i, 0.5 j,
    2.0 k), so the arm's true poses hold unchanged). Returns (volumes (T, 20, 40, 10), spacing, labels,
    poses)."""
    arm = artiseg.make_arm(frames=frames, grid=40, spacing=0.5, noise=noise, seed=seed)
    vols = arm.volumes[:, ::2, :, ::4].contiguous()
    return vols, torch.tensor([1.0, 0.5, 2.0], dtype=torch.float64), arm.labels[::2, :, ::4], arm.poses


# ----------------------------------------------------------------------------------------------- fits
def finite_outputs(result):
    """Names of the outputs that hold NaN or inf (empty: all finite)."""
    d = result.diagnostics
    items = {
        "labels": result.labels,
        "posterior": result.posterior,
        "poses": result.poses,
        "loglik": d.loglik,
        "sigma": d.sigma,
        "alpha": result.alpha,
        "beta": torch.tensor(float(result.beta)),
    }
    return [name for name, v in items.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]


def run_fit(volumes, parts, spacing=None, origin=None, **kw):
    """artiseg.fit, with property 1 checked on every result of this module."""
    result = artiseg.fit(volumes, parts, spacing=spacing, origin=origin, **kw)
    bad = finite_outputs(result)
    assert not bad, f"NaN/inf in {bad}"
    return result


# ----------------------------------------------------------------------------------------------- comparison
def match_parts(labels_a, labels_b, parts):
    """perm (R+1,) with perm[b] = the part of a that part b of labels_b is matched to (Hungarian on the
    confusion matrix of parts 1..R; label 0 maps to 0), so that perm[labels_b] is comparable to labels_a."""
    a = labels_a.flatten().long()
    b = labels_b.flatten().long()
    conf = torch.zeros(parts + 1, parts + 1, dtype=torch.long)
    conf.index_put_((a, b), torch.ones_like(a), accumulate=True)
    rows, cols = linear_sum_assignment(-conf[1:, 1:].numpy())
    perm = torch.zeros(parts + 1, dtype=torch.long)
    perm[torch.as_tensor(cols) + 1] = torch.as_tensor(rows) + 1
    return perm


def label_diff(labels_a, labels_b, parts):
    """(fraction of frame-0 object voxels whose labels differ after matching, count, perm)."""
    perm = match_parts(labels_a, labels_b, parts)
    mapped = perm[labels_b]
    obj = (labels_a > 0) | (labels_b > 0)
    n = int((mapped != labels_a)[obj].sum())
    return n / max(int(obj.sum()), 1), n, perm


def pose_diff(poses_a, poses_b, perm, labels_a, spacing, origin):
    """Worst differences between poses_a (T,R,4,4) and poses_b (same world as a, parts numbered as labels_b,
    perm from match_parts) over every frame and part: rotation angle in degrees, and the largest displacement
    difference over the part's frame-0 voxels (of labels_a) in voxels of the smallest spacing."""
    spacing = torch.as_tensor(spacing, dtype=torch.float64)
    origin = torch.as_tensor(origin, dtype=torch.float64)
    voxel = float(spacing.min())
    worst_deg = worst_vox = 0.0
    parts = poses_a.shape[1]
    for pb in range(1, parts + 1):
        pa = int(perm[pb])
        idx = torch.nonzero(labels_a == pa).double()
        if len(idx) == 0:
            continue
        x = origin + spacing * idx
        ra, ta = poses_a[:, pa - 1, :3, :3], poses_a[:, pa - 1, :3, 3]
        rb, tb = poses_b[:, pb - 1, :3, :3], poses_b[:, pb - 1, :3, 3]
        rel = ra.transpose(-1, -2) @ rb
        cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
        worst_deg = max(worst_deg, float(torch.rad2deg(torch.acos(cos)).max()))
        # displacements relative to origin to avoid cancellation: (R x + t) with x = o + y
        ya = x - origin
        da = ya @ ra.transpose(-1, -2) + (ra @ origin + ta - origin)[:, None]
        db = ya @ rb.transpose(-1, -2) + (rb @ origin + tb - origin)[:, None]
        worst_vox = max(worst_vox, float((da - db).norm(dim=-1).max()) / voxel)
    return worst_deg, worst_vox


# ----------------------------------------------------------------------------------------------- transforms
def permutation_matrix(perm):
    """P with (P x)_a = x_{perm[a]}."""
    p = torch.zeros(3, 3, dtype=torch.float64)
    for a, src in enumerate(perm):
        p[a, src] = 1.0
    return p


def conjugate(poses, m, shift=None):
    """Poses of the world x' = M x + shift: R' = M R M^T, t' = M t + shift - R' shift."""
    out = poses.clone()
    r = m @ poses[..., :3, :3] @ m.T
    t = poses[..., :3, 3] @ m.T
    if shift is not None:
        t = t + shift - r @ shift
    out[..., :3, :3] = r
    out[..., :3, 3] = t
    return out


def permute_scene(volumes, spacing, origin, perm):
    """Volumes with their grid axes permuted (new axis a = old axis perm[a]) and spacing/origin to match."""
    vols = volumes.permute(0, *[1 + p for p in perm]).contiguous()
    return vols, spacing[list(perm)], origin[list(perm)]


def flip_scene(volumes, spacing, origin, axis):
    """Volumes flipped along grid axis ``axis``; the world's axis ``axis`` negated and the origin moved to the
    new first voxel: new world x' = F x with F = diag(+-1), origin'_a = -(origin_a + spacing_a (N_a - 1))."""
    vols = volumes.flip(1 + axis).contiguous()
    o = origin.clone()
    o[axis] = -(origin[axis] + spacing[axis] * (volumes.shape[1 + axis] - 1))
    f = torch.eye(3, dtype=torch.float64)
    f[axis, axis] = -1.0
    return vols, spacing.clone(), o, f


# ----------------------------------------------------------------------------------------------- cached scenes and fits
ISO = (1.0, 1.0, 1.0)
ANISO = (1.0, 0.5, 2.0)


def origin_for(seed):
    """The origin of a chain scene's fits (as measured): 0 for seed 0, a few voxels off for the others."""
    return torch.tensor([5.0, -3.0, 2.0], dtype=F64) * seed


@functools.cache
def chain(seed, frames=5, spacing=ISO, axis=2):
    return chain_scene(grid=24, frames=frames, moving=(False, True), seed=seed, spacing=spacing, axis=axis)


@functools.cache
def base_fit(seed, start, spacing=ISO, axis=2):
    """The untransformed fit of a chain scene; ``start`` "auto" (the automatic start) or "truth" (init_labels =
    the true labels: EM alone, without the start's choices)."""
    vols, labels, _, sp = chain(seed, spacing=spacing, axis=axis)
    kw = {"init_labels": labels} if start == "truth" else {}
    return run_fit(vols, 2, spacing=sp, origin=origin_for(seed), **kw)


def transformed_fit(seed, start, transform, spacing=ISO, axis=2):
    """Fit the chain scene with its grid transformed (("perm", p) or ("flip", axis)); returns the labels and poses
    mapped back to the untransformed grid and world."""
    vols, labels, _, sp = chain(seed, spacing=spacing, axis=axis)
    o = origin_for(seed)
    kind, arg = transform
    if kind == "perm":
        v2, sp2, o2 = permute_scene(vols, sp, o, arg)
        lab2 = labels.permute(*arg)
    else:
        v2, sp2, o2, flip = flip_scene(vols, sp, o, arg)
        lab2 = labels.flip(arg)
    kw = {"init_labels": lab2} if start == "truth" else {}
    r = run_fit(v2, 2, spacing=sp2, origin=o2, **kw)
    if kind == "perm":
        inverse = [arg.index(a) for a in range(3)]
        return r.labels.permute(*inverse), conjugate(r.poses, permutation_matrix(arg).T)
    return r.labels.flip(arg), conjugate(r.poses, flip)


def compare(base, labels, poses, spacing, origin, parts=2):
    """(label fraction, label count, worst degrees, worst voxels) of a fit against ``base``."""
    frac, n, perm = label_diff(base.labels, labels, parts)
    deg, vox = pose_diff(base.poses, poses, perm, base.labels, spacing, origin)
    return frac, n, deg, vox


def check(measured, labels_max, voxels_max, degrees_max, what):
    frac, n, deg, vox = measured
    summary = f"{what}: {n} voxels ({frac:.2%}) labelled differently, poses differ by {deg:.2f} deg / {vox:.3f} voxel"
    print(summary)  # shown with pytest -s, or on a failure
    assert frac <= labels_max and vox <= voxels_max and deg <= degrees_max, summary


# ----------------------------------------------------------------------------------------------- property 1
def _arm_far_origin():
    arm = artiseg.make_arm(frames=5, grid=20, noise=0.5, seed=1)
    return arm.volumes, 3, None, (1e4, -2e4, 5e3)


def _arm_anisotropic():
    vols, sp, _, _ = anisotropic_arm(frames=5, noise=0.3, seed=1)
    return vols, 3, sp, (-1e6, 3e4, 1e6)


def _one_moving_part():  # a static part and a moving one (the "single moving part" case)
    vols, _, _, sp = chain_scene(grid=16, frames=4, moving=(False, True), seed=5)
    return vols, 2, sp, None


def _static_parts():  # two parts that never move, one that does: the static pair cannot be told apart
    vols, _, _, sp = chain_scene(grid=20, frames=4, moving=(False, False, True), seed=6)
    return vols, 3, sp, None


def _nothing_moves(parts):
    def make():
        arm = artiseg.make_arm(frames=2, grid=16)
        return arm.volumes[:1].expand(4, -1, -1, -1).contiguous(), parts, None, (1e4, 1e4, 1e4)

    return make


def _one_part(parts):
    def make():
        vols, _, _, _ = chain_scene(grid=16, frames=4, moving=(True,), seed=7)  # fitted at spacing 0.7
        return vols, parts, torch.tensor([0.7, 0.7, 0.7], dtype=F64), None

    return make


FINITE_CASES = {
    "arm-noise-0.5-origin-1e4": _arm_far_origin,
    "arm-anisotropic-(1,0.5,2)-noise-origin-1e6": _arm_anisotropic,
    "static-part-and-one-moving-part": _one_moving_part,
    "two-static-parts-3-parts": _static_parts,
    "all-frames-identical-3-parts": _nothing_moves(3),  # parts 2 and 3 end empty (a warning)
    "all-frames-identical-1-part": _nothing_moves(1),
    "one-part-scene": _one_part(1),
    "one-part-scene-fit-2-parts": _one_part(2),
}


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("case", list(FINITE_CASES))
def test_outputs_finite(case):
    """Property 1: no NaN/inf in labels, posterior, poses, loglik, sigma, alpha, beta (run_fit asserts it; every
    other fit of this module is checked the same way). Measured: finite in all 30 such fits over seeds 0-2 (and
    in every fit of the other properties). Also the outputs' basic invariants: a distribution per voxel, poses[0]
    the identity, rotations orthonormal (float64, from an SVD projection)."""
    vols, parts, spacing, origin = FINITE_CASES[case]()
    r = run_fit(vols, parts, spacing=spacing, origin=origin)
    assert r.labels.shape == vols.shape[1:] and int(r.labels.min()) >= 0 and int(r.labels.max()) <= parts
    assert bool((r.posterior >= 0).all()) and bool((r.posterior <= 1).all())
    torch.testing.assert_close(r.posterior.sum(0), torch.ones(vols.shape[1:]), atol=1e-5, rtol=0)
    eye = torch.eye(4, dtype=F64).expand(parts, 4, 4)
    torch.testing.assert_close(r.poses[0], eye, atol=1e-9, rtol=0)
    rot = r.poses[..., :3, :3]
    torch.testing.assert_close(rot.transpose(-1, -2) @ rot, torch.eye(3, dtype=F64).expand_as(rot), atol=1e-9, rtol=0)


# ----------------------------------------------------------------------------------------------- property 2
# From a given start (init_labels transformed with the grid) EM alone is compared. Measured over seeds 0-4 and all
# 6 transforms on the isotropic chain: permutations at most 3 voxels (0.44%), 0.29 deg, 0.037 voxel; flips at most
# 15 voxels (2.2%, seed 3, axis 0), 1.62 deg, 0.26 voxel. A permutation changes only float32 rounding (the order
# of grid_sample's and the M-step's reductions); EM then may move a few boundary voxels near the hinge, where both
# motions fit nearly alike. A flip changes more than rounding: it moves voxel (0, 0, 0), the point the start
# interpolates the poses of untracked frames about (poses.interpolate_poses' default centre, relative to the
# origin), so the final refinement starts elsewhere. Tolerances 2-5x the worst: permutations 1.5% / 0.15 voxel /
# 1.5 deg, flips 4% / 0.6 voxel / 4 deg.
PERM_TOL = (0.015, 0.15, 1.5)
FLIP_TOL = (0.04, 0.6, 4.0)


@pytest.mark.parametrize(
    "seed, transform",
    [(3, ("perm", (2, 0, 1))), (3, ("flip", 0)), (3, ("flip", 2)),
     (1, ("perm", (0, 2, 1))), (1, ("flip", 1))],
)  # fmt: skip
def test_em_equivariant_from_given_start(seed, transform):
    base = base_fit(seed, "truth")
    labels, poses = transformed_fit(seed, "truth", transform)
    tol = PERM_TOL if transform[0] == "perm" else FLIP_TOL
    check(compare(base, labels, poses, base.spacing, base.origin), *tol, f"seed {seed} {transform}")


@pytest.mark.parametrize("seed, perm", [(1, (1, 0, 2)), (2, (2, 0, 1))])
def test_em_equivariant_anisotropic_from_given_start(seed, perm):
    """Permuting a grid of spacing (1, 0.5, 2) permutes the spacing with it (a wrong axis of the smoothing, EDT
    sampling or warp would show here and not on an isotropic grid). The chain runs along axis 0. Measured over
    seeds 0-2, the 3 permutations and chains along axis 0 and 2: at most 4 voxels (0.63%), 3.4 deg, 0.91 voxel (of 0.5 world units; seed 1,
    perm (1, 0, 2)): the coarse axis of 2 world units (4 voxels of the smallest spacing) leaves a part's motion
    along it loosely held, so rounding moves the poses more than on the isotropic grid. Tolerances: 2% labels,
    1.5 voxel, 6 deg (1.6x the worst pose figure)."""
    base = base_fit(seed, "truth", ANISO, 0)
    labels, poses = transformed_fit(seed, "truth", ("perm", perm), ANISO, 0)
    check(compare(base, labels, poses, base.spacing, base.origin), 0.02, 1.5, 6.0, f"seed {seed} perm {perm}")


# The automatic start. Measured over seeds 0-4 on the isotropic chain: permutations at most 3 voxels (0.44%),
# 0.88 deg, 0.096 voxel -- tolerances as above. Flips: up to 157 voxels (23%) and 13 deg (seeds 0, 2, 4), and on
# the anisotropic grid permutations too (seed 2: 25 voxels, 120 deg), while the staged start seeded a part at the
# first of many equally deep voxels in grid order; it now takes the one farthest from the region's centroid.


@pytest.mark.parametrize("perm", [(2, 0, 1), (0, 2, 1)])
def test_fit_equivariant_under_permutation(perm):
    base = base_fit(0, "auto")
    labels, poses = transformed_fit(0, "auto", ("perm", perm))
    check(compare(base, labels, poses, base.spacing, base.origin), *PERM_TOL, f"perm {perm}")


@pytest.mark.parametrize(
    "seed, transform, spacing, axis",
    [
        (0, ("flip", 0), ISO, 2),
        (0, ("flip", 2), ISO, 2),
        (2, ("perm", (2, 0, 1)), ANISO, 2),
    ],
)
def test_fit_equivariant_under_flip(seed, transform, spacing, axis):
    """The automatic fit under a flip (and a permutation of an anisotropic grid). Measured: 106 and 150 voxels
    (16%, 22%) for seed 0's flips of axes 0 and 2, 25 voxels (4.0%) and 120 deg for the anisotropic case, while
    the staged start broke ties of depth by grid order; broken by position (here nearest the centroid, in the
    measurement: 0, 0 and 0 voxels, worst over seeds 0-4 and all flips 15 voxels, 2.2%; the start now takes the
    farthest, which passes the same tolerances). Tolerances those of EM from a given start (FLIP_TOL for flips, 2% / 1.5 voxel / 6 deg on the
    anisotropic grid)."""
    base = base_fit(seed, "auto", spacing, axis)
    labels, poses = transformed_fit(seed, "auto", transform, spacing, axis)
    tol = FLIP_TOL if spacing == ISO else (0.02, 1.5, 6.0)
    check(compare(base, labels, poses, base.spacing, base.origin), *tol, f"seed {seed} {transform}")


# ----------------------------------------------------------------------------------------------- property 3
@pytest.mark.parametrize(
    "seed, start, spacing, axis, shift",
    [(0, "auto", ISO, 2, (1e4, -3e4, 7e3)), (1, "truth", ANISO, 0, (1e6, 1e6, -1e6))],
)
def test_origin_shift(seed, start, spacing, axis, shift):
    """Shifting the origin by d moves every world point by d: t' = t + d - R d, R' = R, and nothing else. fit
    works relative to the origin (float32 stays exact for large origins) and converts back in float64 at the end,
    so labels and posterior are bit-identical (measured: identical in all 21 cases, 7 scenes x 3 shifts up to
    1e6) and the poses differ from t + d - R d by float64 rounding of |o + d| ~ 1e6 (about 1e-10; measured 0):
    atol 1e-8 world units."""
    base = base_fit(seed, start, spacing, axis)
    vols, labels, _, sp = chain(seed, spacing=spacing, axis=axis)
    d = torch.tensor(shift, dtype=F64)
    kw = {"init_labels": labels} if start == "truth" else {}
    r = run_fit(vols, 2, spacing=sp, origin=origin_for(seed) + d, **kw)
    assert torch.equal(r.labels, base.labels)
    assert torch.equal(r.posterior, base.posterior)
    expected = conjugate(base.poses, torch.eye(3, dtype=F64), shift=d)
    torch.testing.assert_close(r.poses, expected, atol=1e-8, rtol=0)


@pytest.mark.parametrize("seed, scale", [(0, 3.7), (1, 0.013)])
def test_spacing_scale(seed, scale):
    """Scaling spacing and origin by s scales the world: t' = s t, R' = R, labels the same. Every length in the
    options is in voxels, so the fit is the same up to float32 rounding (and the absolute 1e-12 / 1e-9 * trace
    terms of the M-step's damping, whose units mix rotation and translation). Measured over 3 seeds: s = 2, 0.5,
    3.7 left every label as it was (poses within 0.02 deg / 0.002 voxel); s = 0.013 and 1000 moved at most 4
    voxels (0.59%, seed 1, s = 0.013), 0.71 deg, 0.10 voxel. Tolerances: 1% labels, 0.3 voxel, 2 deg."""
    base = base_fit(seed, "auto")
    vols, _, _, sp = chain(seed)
    r = run_fit(vols, 2, spacing=sp * scale, origin=origin_for(seed) * scale)
    back = r.poses.clone()
    back[..., :3, 3] /= scale
    check(compare(base, r.labels, back, base.spacing, base.origin), 0.01, 0.3, 2.0, f"seed {seed} s {scale}")


# ----------------------------------------------------------------------------------------------- property 4
def _twice(frames):
    return list(range(frames)) + list(range(frames - 1, -1, -1))


PLAYED_TWICE_SEEDS = range(6)


def test_played_twice_same_segmentation():
    """Frames 0..T-1 then T-1..0 (T = 4, 8 frames): the same frame-0 segmentation, and doubled frame j posed as
    frame order[j]. Not the same problem for EM, though: with the default em.frame_stride 4 it samples frames
    {4, 7} of 8 (original frames 3 and 0) instead of {3}, evidence_frames rescales the frame weights, and the last
    frame is frame 0 itself, where every residual is ~0, the noise level clamps to sigma_min and the evidence is
    the sharpest of the sequence (see test_played_twice_every_frame_in_em). So the two fits part ways by chance:
    one seed's outcome moves with any change to the solvers' rounding (over seeds 0-13, 1-36% of the voxels and
    0.1-3.9 voxel, with the LBFGS MRF update and with the Newton one alike). What holds is the typical outcome: the
    median over seeds 0-5, measured 3.0 % of the voxels, 0.26 voxel, 2.3 deg (LBFGS MRF update) and 3.7 %,
    0.25 voxel, 1.7 deg (Newton MRF update: 0.022, 0.053, 0.06,
    0.07, 0.021, 0.013 of the voxels; 0.78, 0.10, 0.89, 0.29, 0.21, 0.10 voxel; 7.9, 0.7, 4.6, 2.2, 1.2, 0.5 deg).
    Tolerances on the medians: 6 % of the labels, 0.5 voxel, 3 deg. (With T = 5, 10 frames, seed 1 moves 147
    voxels, 22%: not tested, over the 9-frame budget; see IDENTITY_FRAME.)"""
    outcomes = []
    for seed in PLAYED_TWICE_SEEDS:
        vols, _, _, sp = chain(seed, frames=4)
        base = run_fit(vols, 2, spacing=sp)
        order = _twice(4)
        r = run_fit(vols[order], 2, spacing=sp)
        frac, n, perm = label_diff(base.labels, r.labels, 2)
        deg, vox = pose_diff(base.poses[order], r.poses, perm, base.labels, sp, torch.zeros(3, dtype=F64))
        outcomes.append((frac, n, deg, vox))
    median = [sorted(column)[len(outcomes) // 2 - 1 : len(outcomes) // 2 + 1] for column in zip(*outcomes, strict=True)]
    check(tuple(sum(pair) / 2 for pair in median), 0.06, 0.5, 3.0, f"median over seeds {list(PLAYED_TWICE_SEEDS)}")


IDENTITY_FRAME = (
    "known issue: a frame identical to frame 0 (a pause at rest, at either end) has residuals ~0, its noise level "
    "clamps to model.sigma_min (0.05 voxel) and its evidence outweighs the others: appended to the sequence it moves "
    "96 of 680 voxels (accuracy 0.907 -> 0.843); raising sigma_min to 0.2 voxel shrinks that to 35, at a lower "
    "accuracy (0.794), so the floor is not the fix"
)


@pytest.mark.parametrize("start", ["truth", "auto"])
def test_played_twice_every_frame_in_em(start):
    """The same with every frame in EM (em.frame_stride = init.track_stride = 1), where the frame subsets cannot
    differ: the evidence is the same frames twice plus frame 0 (the frame weights still rescaled). From the true
    labels, measured over seeds 0-3 and T = 4, 5: at most 9 voxels (1.3%); the automatic fit of seed 1, 5 voxels
    (0.74%; 87 before the staged start's ties were broken by position). Tolerance 3%."""
    cfg = artiseg.config_from_dict({"em": {"frame_stride": 1}, "init": {"track_stride": 1}})
    vols, labels, _, sp = chain(1, frames=4)
    kw = {"init_labels": labels} if start == "truth" else {}
    base = run_fit(vols, 2, spacing=sp, config=cfg, **kw)
    r = run_fit(vols[_twice(4)], 2, spacing=sp, config=cfg, **kw)
    frac, n, _ = label_diff(base.labels, r.labels, 2)
    print(f"every frame in EM, {start} start: {n} voxels ({frac:.2%}) labelled differently")
    assert frac <= 0.03, f"{n} voxels ({frac:.2%}) labelled differently"


@pytest.mark.xfail(strict=True, reason=IDENTITY_FRAME)
def test_a_pause_at_rest_changes_little():
    """Frame 0 appended once more (the object back at rest): the automatic fit with every frame in EM should
    change as little as when the last frame is repeated (10 voxels, 1.5%). Tolerance 3%. A strict xfail: when the
    evidence of such a frame is fixed, this passes and the mark must go."""
    cfg = artiseg.config_from_dict({"em": {"frame_stride": 1}, "init": {"track_stride": 1}})
    vols, _, _, sp = chain(1, frames=4)
    base = run_fit(vols, 2, spacing=sp, config=cfg)
    r = run_fit(vols[[0, 1, 2, 3, 0]], 2, spacing=sp, config=cfg)
    frac, n, _ = label_diff(base.labels, r.labels, 2)
    assert frac <= 0.03, f"{n} voxels ({frac:.2%}) labelled differently"
