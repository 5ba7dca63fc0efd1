"""The confidence of a fit without ground truth (artiseg.core.confidence), the parts the motion cannot tell apart,
and the automatic part count (artiseg.core.partcount)."""

import dataclasses
import warnings

import numpy as np
import pytest
import torch

import artiseg
from artiseg.core.confidence import (
    PartEvidence,
    decided_shares,
    merge_targets,
    merge_tests,
    neighbour_parts,
    share_lower_bound,
    voxel_margins,
)
from artiseg.errors import InputError, ResultFileError


def test_voxel_margins_are_the_best_other_part_minus_the_own():
    squares = torch.tensor([[1.0, 5.0, 2.0, 0.0], [3.0, 1.0, 9.0, 0.0], [4.0, 2.0, 1.5, 0.0]], dtype=torch.float64)
    own = torch.tensor([1, 2, 3, 0])
    m = voxel_margins(squares, own)
    assert m[:3].tolist() == [2.0, 1.0, 0.5] and torch.isnan(m[3])
    one = voxel_margins(squares[:1], torch.tensor([1, 1, 0, 1]))
    assert torch.isinf(one[0]) and torch.isnan(one[2])


def test_share_lower_bound_is_the_wilson_interval_s_lower_end():
    shares = torch.tensor([3 / 7, 300 / 700, 6 / 7, 1.0, 0.0, 0.5])
    counts = torch.tensor([7, 700, 7, 10, 5, 0])
    low = share_lower_bound(shares, counts, 1.0)
    # by hand: (p + z^2/2n - z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n), z = 1
    n, p = counts[:4].double(), shares[:4].double()
    want = (p + 0.5 / n - torch.sqrt(p * (1 - p) / n + 0.25 / n**2)) / (1 + 1 / n)
    torch.testing.assert_close(low[:4], want, rtol=1e-12, atol=0)
    assert low[0] < 0.35 < low[1] < shares[1]  # 3 of 7 fails the default share, 300 of 700 passes it
    assert low[3] < 1.0 and low[4] == 0 and low[5] == 0  # all decided of few voxels; none decided; an empty part
    assert torch.equal(share_lower_bound(shares, counts, 0.0)[:5], shares[:5].double())  # z = 0: the shares
    more = share_lower_bound(torch.full((3,), 0.5), torch.tensor([10, 100, 1000]), 1.0)
    assert bool((more.diff() > 0).all()) and bool((more < 0.5).all())  # nearer the share with more voxels


def test_the_automatic_count_scores_a_small_part_by_its_share_s_lower_bound():
    # Two parts: 100 voxels all decided, and 7 voxels of which 3 are decided (a link cut into 7 and 19 voxels, as on
    # the quadruped of 7): share 0.43 passes parts.decided_share 0.35, its Wilson bound 0.26 does not.
    from artiseg.core.partcount import least_decided
    from artiseg.core.state import EMState

    own = torch.tensor([1] * 100 + [2] * 7)
    squares = torch.zeros(2, 107, dtype=torch.float64)
    squares[1, :100] = 1e9  # part 1's voxels: the other part's motion misfits them by far
    squares[0, 100:103] = 1e9  # 3 of part 2's 7 voxels decided, 4 not (both motions fit them alike)
    post = torch.nn.functional.one_hot(own, 3).T.float()
    state = EMState(rotation=torch.eye(3).expand(6, 2, 3, 3), translation=torch.zeros(6, 2, 3), sigma=torch.ones(6, 2),
                    alpha=torch.zeros(3), beta=torch.zeros(()), posterior=post, squares=squares)  # fmt: skip
    config = artiseg.FitConfig()
    assert config.parts.share_z == 1.0
    score = least_decided(state, 6, config)
    assert score == pytest.approx(0.2623, abs=1e-4) and score < config.parts.decided_share
    raw = dataclasses.replace(config, parts=dataclasses.replace(config.parts, share_z=0.0))
    assert least_decided(state, 6, raw) == pytest.approx(3 / 7)


def test_decided_shares_weigh_the_margins_as_the_fit_weighs_frames():
    squares = torch.tensor([[0.0, 4.0, 0.0, 9.0, 1.0], [3.0, 0.0, 2.0, 0.0, 0.0]], dtype=torch.float64)
    own = torch.tensor([1, 2, 1, 2, 0])  # margins 3, 4, 2, 9 (label 0 left out)
    assert decided_shares(squares, own, 1.0, 1.0).tolist() == [1.0, 1.0]
    assert decided_shares(squares, own, 0.25, 1.0).tolist() == [0.0, 1.0]  # part 1: 0.75 and 0.5 < 1
    assert decided_shares(squares, torch.tensor([1, 1, 1, 1, 0]), 1.0, 1.0).tolist() == [0.5, 0.0]  # 2: empty
    shares, counts = decided_shares(squares, torch.tensor([1, 1, 1, 1, 0]), 1.0, 1.0, return_counts=True)
    assert shares.tolist() == [0.5, 0.0] and counts.tolist() == [4.0, 0.0]  # label 0 counts for no part
    assert decided_shares(squares[:1], torch.tensor([1, 1, 0, 1, 1]), 0.01, 1.0).tolist() == [1.0]  # one part


def test_auto_keeps_the_largest_count_whose_parts_are_decided():
    """The paper's arm at 24^3 x 9 (hand 29 voxels): the fits of 2 and 3 parts leave their least-decided part 0.81
    and 0.65 decided (margins weighed as the fit weighs frames), that of 4 parts 0.02 (it cuts the upper arm and
    the forearm): auto keeps 3 (the pairwise merge cost merged the hand, 0.03-0.05 against 0.1, and kept 2)."""
    arm = artiseg.make_arm(frames=9, grid=24)
    r, _ = _fit(arm.volumes, "auto", arm.spacing, max_parts=4)
    pc = r.part_count
    assert r.parts == 3 and pc.chosen == 3, pc
    assert [n for n, _ in pc.tried] == [2, 3, 4], pc  # upward from 2, to the ceiling
    assert len(pc.scores) == 3 and min(pc.scores[:2]) >= 0.35 > pc.scores[2], pc
    assert artiseg.evaluate(r.labels, arm.labels).accuracy >= 0.9  # 0.952 (the fit with parts=3)


@pytest.mark.slow
def test_auto_finds_legs_of_a_few_percent_of_the_object():
    """A 7-link hexapod at 32^3 x 9: a 896-voxel body and legs of 14 to 18 voxels (1.4 to 1.8 % of the object).
    The staged start seeds a part in an unexplained region of at least init.min_part_voxels (1 %) of the object:
    the fits of 2 and 3 parts take two legs (least decided 0.86, 0.88; at the shares' lower bound, which
    parts="auto" reads, 0.68 and 0.68: a leg keeps 6 decided voxels of 7), that of 4 a piece of the body (0.12;
    bound 0.04), and auto keeps 3; measured 0.9185 with 3 parts. With the former 3 % floor no leg reaches it: no leg
    was seeded, the 2-part fit cut the body in two (0.08) and auto chose 1 (accuracy 0.901, the body's share), until
    the regions under the floor were seeded before a split; now the 2-part fit takes a leg there too (0.68),
    measured 2 parts, 0.908."""
    from artiseg.config.fit import FitConfig, InitOptions
    from artiseg.scenes import make_tree

    tree = make_tree("hexapod", links=7, frames=9, grid=32, seed=0)
    body = float((tree.labels == 1).sum() / (tree.labels > 0).sum())

    def auto(config):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return artiseg.fit(
                tree.volumes, "auto", spacing=tree.spacing, origin=tree.origin, max_parts=4, config=config
            )

    r = auto(None)
    pc = r.part_count
    assert r.parts == 3 and [n for n, _ in pc.tried] == [2, 3, 4], pc
    assert min(pc.scores[:2]) >= 0.35 > pc.scores[2], pc
    majority = {int(torch.mode(tree.labels[r.labels == p]).values) for p in (1, 2, 3)}
    assert len(majority) == 3 and 1 in majority, majority  # the body and two different legs
    assert artiseg.evaluate(r.labels, tree.labels).accuracy > body + 0.01
    floor = auto(FitConfig(init=InitOptions(min_part_voxels=0.03)))
    assert floor.parts >= 2 and floor.part_count.scores[0] >= 0.35, floor.part_count
    assert artiseg.evaluate(floor.labels, tree.labels).accuracy > body


def test_neighbours_are_parts_that_share_a_face():
    labels = torch.zeros(4, 4, 4, dtype=torch.long)
    labels[0, 0, 0:2] = 1
    labels[0, 0, 2] = 2  # touches 1 along the last axis
    labels[3, 3, 3] = 3  # touches nothing
    labels[1, 0, 2] = 4  # touches 2 along the first axis
    touch = neighbour_parts(labels, 4)
    assert touch.tolist() == [
        [False, True, False, False],
        [True, False, False, True],
        [False, False, False, False],
        [False, True, False, False],
    ]


def _evidence(pairs, costs, parts):
    z = torch.zeros(parts, dtype=torch.float64)
    return PartEvidence(z, z, z, z, torch.zeros(parts, dtype=torch.long), torch.ones(parts, dtype=torch.bool),
                        torch.tensor(pairs), torch.tensor(costs, dtype=torch.float64))  # fmt: skip


def test_merges_take_the_cheapest_pairs_one_per_part_and_keep_the_larger_label():
    # a chain of pieces 1-2-3-4, all cheap: one round merges the cheapest pair 2-3 (3 into the larger 2), and
    # neither 1 nor 4 joins through it; they wait for the next round's EM
    ev = _evidence([[0, 1], [1, 2], [2, 3]], [0.01, 0.005, 0.02], 5)
    sizes = torch.tensor([10, 30, 20, 5, 0])
    assert merge_targets(ev, sizes, 0.1) == {3: 2, 5: 0}
    ev = _evidence([[0, 1], [1, 2], [2, 3]], [0.01, 0.05, 0.02], 5)
    assert merge_targets(ev, sizes, 0.1) == {1: 2, 4: 3, 5: 0}  # two disjoint pairs merge in one round
    assert merge_targets(ev, sizes, 0.004) == {5: 0}  # none below the threshold; the empty part goes
    assert merge_targets(_evidence([[0, 1]], [0.05], 2), torch.tensor([3, 8]), 0.1) == {1: 2}


def test_merge_targets_by_ratio_closest_first():
    # with ratios the lowest ratio goes first and either test failing merges: 1-2 (ratio 0.2) before 2-3 (0.9,
    # cheaper in cost); 3-4 fails only the absolute floor
    ev = dataclasses.replace(_evidence([[0, 1], [1, 2], [2, 3]], [0.5, 0.01, 0.02], 4),
                             ratios=torch.tensor([0.2, 0.9, 3.0], dtype=torch.float64))  # fmt: skip
    sizes = torch.tensor([10, 30, 20, 5])
    assert merge_targets(ev, sizes, 0.0, 1.5) == {1: 2}
    assert merge_targets(ev, sizes, 0.05, 1.5) == {1: 2, 4: 3}
    assert merge_targets(ev, sizes, 0.0, 0.1) == {}
    assert merge_targets(ev, sizes, 0.1) == {3: 2}  # no ratio threshold: the cost alone, as before


def _cut_along_length(labels, part):
    """The labels with the far half of ``part`` (along its longest axis) as a new part R + 1."""
    out = labels.clone()
    pts = torch.nonzero(labels == part).double()
    along = (pts - pts.mean(0)) @ torch.linalg.svd(pts - pts.mean(0), full_matrices=False).Vh[0]
    far = pts[along > along.median()].long()
    out[far[:, 0], far[:, 1], far[:, 2]] = int(labels.max()) + 1
    return out


def test_the_merge_ratio_tells_a_cut_link_from_a_true_joint(chain3):
    """The upper arm cut in two, every part's motion fitted freely to its own voxels (so the pieces fit the
    voxelisation's artefacts): the two pieces' merge ratio is below 1.5, the elbow's above it (1.6 and 2.7 here;
    the pieces 0.3)."""
    from artiseg.core.fit import _initial_guess, _inputs, _problems
    from artiseg.core.mstep import optimize_poses

    vols, labels, poses, sp = chain3
    cut = _cut_along_length(labels, 1)
    volumes, spacing64, origin64 = _inputs(vols, sp, None)
    config = artiseg.FitConfig()
    _, final, flat = _problems(volumes, volumes[0] != 0, spacing64, config)
    start = _initial_guess(cut, torch.cat([poses, poses[:, :1]], 1), flat, origin64)
    own = start.labels
    later = final.frames(slice(1, None))
    weights = torch.stack([(own == p).float() for p in range(1, 5)])
    rot, trans, _ = optimize_poses(later, start.rotation[1:], start.translation[1:], weights, iterations=8)
    touch = neighbour_parts(cut, 4)
    assert touch[0, 3] and touch[0, 1]  # the two pieces touch, and the upper arm's piece touches the forearm
    pairs = torch.tensor([[0, 3], [0, 1], [3, 1]])  # piece-piece, then the elbow from either piece
    squares = torch.zeros(4, own.numel(), dtype=torch.float64)
    cost, ratio = merge_tests(later, rot, trans, own, squares, pairs, float(spacing64.min()))
    elbow = ratio[1:][touch[[0, 3], [1, 1]]]
    limit = 1.5
    assert float(ratio[0]) < limit <= float(elbow.min()), (ratio, cost)


def test_merge_targets_cheapest_first():
    ev = _evidence([[0, 1], [1, 2]], [0.03, 0.01], 3)
    assert merge_targets(ev, torch.tensor([5, 9, 7]), 0.1) == {3: 2}  # 2-3 first; 1 waits for the next round


@pytest.fixture(scope="module")
def chain3():
    """The paper's arm, 31 frames of 32^3: (volumes, labels, poses, spacing). Its motion decides most voxels (a
    short or small motion does not: a 3-link chain turning 40 degrees over 9 frames of 24^3 leaves two thirds of
    every link's voxels undecided, and the merge test rightly calls its links inseparable)."""
    arm = artiseg.make_arm(frames=31, grid=32)
    return arm.volumes, arm.labels, arm.poses, arm.spacing


def _fit(vols, parts, sp, **kw):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = artiseg.fit(vols, parts, spacing=sp, **kw)
    return r, [str(w.message) for w in caught]


@pytest.mark.slow
def test_a_true_part_cut_in_two_is_flagged_and_merged_back(chain3):
    vols, labels, poses, sp = chain3
    split = labels.clone()
    moving = labels == 2  # the forearm: its far half as part 4
    far = torch.nonzero(moving).double()
    axis = int(far.std(0).argmax())  # along its length
    cut = far[:, axis].median()
    index = torch.arange(labels.shape[axis]).view([-1 if a == axis else 1 for a in range(3)])
    split[moving & (index > cut)] = 4
    start = torch.cat([poses, poses[:, 1:2]], 1)
    r, warned = _fit(vols, 4, sp, init_labels=split, init_poses=start)
    c = r.confidence
    assert c.identified.tolist()[0] and c.identified.tolist()[2], c  # the upper arm and the hand
    lost = c.unidentified()
    assert lost and set(lost) <= {2, 4} and all(q in (2, 4) for q in lost.values()), lost
    assert any("does not tell apart" in w for w in warned)
    assert float(c.merge_cost[0]) >= 0.1 and float(c.merge_cost[lost.popitem()[0] - 1]) < 0.1
    # parts.unidentified=merge: the result keeps 4 parts, the folded one empty, with its partner's poses
    cfg = artiseg.config_from_dict({"parts": {"unidentified": "merge"}})
    m, warned = _fit(vols, 4, sp, init_labels=split, init_poses=start, config=cfg)
    sizes = [int((m.labels == k).sum()) for k in range(1, 5)]
    gone = [k + 1 for k, n in enumerate(sizes) if n == 0]
    assert len(gone) == 1 and gone[0] in (2, 4) and m.parts == 4
    kept = 6 - gone[0]
    assert torch.equal(m.poses[:, gone[0] - 1], m.poses[:, kept - 1])
    assert not bool(m.confidence.identified[gone[0] - 1]) and int(m.confidence.closest[gone[0] - 1]) == kept
    assert any("folded" in w and f"part {gone[0]} from {kept}" in w for w in warned)
    acc = artiseg.evaluate(m.labels, labels).accuracy
    assert acc >= 0.9, acc


@pytest.mark.slow
def test_auto_chooses_the_parts_the_motion_shows(chain3, tmp_path):
    vols, labels, _, sp = chain3
    r, _ = _fit(vols, "auto", sp, max_parts=6)
    assert r.parts == 3, r.part_count
    pc = r.part_count
    # 2, 3 and 4, the first whose least-decided part falls below parts.decided_share (measured, the share's lower
    # bound: 0.84, 0.55 for 2 and 3 parts; 0.16 for 4); 5 and 6 are never fitted
    assert pc.chosen == 3 and pc.max_parts == 6 and [n for n, _ in pc.tried] == [2, 3, 4], pc
    assert artiseg.evaluate(r.labels, labels).accuracy >= 0.9  # 0.951, the fit with parts=3
    back = artiseg.FitResult.load(r.save(tmp_path / "r.npz"))
    assert back.part_count == pc
    for name in ("margin", "decided", "merge_cost", "separation", "closest", "identified"):
        a, b = getattr(back.confidence, name), getattr(r.confidence, name)
        assert torch.equal(a.to(b.dtype), b) or torch.allclose(a.double(), b.double(), equal_nan=True), name


def test_the_part_count_arguments_are_checked(chain3):
    vols, labels, _, sp = chain3
    with pytest.raises(InputError, match="whole number >= 1 or 'auto'"):
        artiseg.fit(vols, "many", spacing=sp)
    with pytest.raises(InputError, match="max_parts is the ceiling"):
        artiseg.fit(vols, 3, spacing=sp, max_parts=5)
    with pytest.raises(InputError, match="chooses its own start"):
        artiseg.fit(vols, "auto", spacing=sp, init_labels=labels)
    with pytest.raises(artiseg.ConfigError, match="parts.max_parts"):
        artiseg.config_from_dict({"parts": {"max_parts": 0}})
    with pytest.raises(artiseg.ConfigError, match="parts.unidentified"):
        artiseg.config_from_dict({"parts": {"unidentified": "drop"}})


@pytest.fixture(scope="module")
def small_fit(chain3):
    vols, _, _, sp = chain3
    return _fit(vols, 3, sp)[0]


def test_confidence_in_the_file_and_damaged_confidence_refused(small_fit, tmp_path):
    c = small_fit.confidence
    assert c is not None and c.margin.shape == small_fit.labels.shape
    assert bool(torch.isnan(c.margin[small_fit.labels == 0]).all())
    assert bool((~torch.isnan(c.margin[small_fit.labels > 0])).all())
    assert c.identified.shape == (small_fit.parts,) and 0.0 <= c.decided_fraction() <= 1.0
    assert "voxels decided by the motion" in c.summary()
    back = artiseg.FitResult.load(small_fit.save(tmp_path / "r.npz"))
    assert torch.allclose(back.confidence.margin, c.margin, equal_nan=True)
    assert torch.equal(back.confidence.identified, c.identified)
    for key, value in (("part_identified", np.ones(small_fit.parts + 1, bool)), ("margin", np.zeros((2, 2, 2)))):
        arrays = small_fit.arrays()
        arrays[key] = value
        np.savez(tmp_path / "bad.npz", **arrays)
        with pytest.raises(ResultFileError, match=f"{key}.*the file is damaged"):
            artiseg.FitResult.load(tmp_path / "bad.npz")
    arrays = small_fit.arrays()
    del arrays["part_merge_cost"]
    np.savez(tmp_path / "part.npz", **arrays)
    with pytest.raises(ResultFileError, match="incomplete"):
        artiseg.FitResult.load(tmp_path / "part.npz")
    for key in ("margin", "part_decided", "part_merge_cost", "part_separation", "part_closest", "part_identified",
                "decided_margin"):  # fmt: skip
        arrays.pop(key, None)
    np.savez(tmp_path / "old.npz", **arrays)  # a file from before the confidence
    assert artiseg.FitResult.load(tmp_path / "old.npz").confidence is None


def test_a_fit_that_cannot_fit_in_memory_is_refused_before_the_work(monkeypatch):
    import artiseg.core.fit as fit_module
    from artiseg.core.distance import kept_voxels

    arm = artiseg.make_arm(frames=5, grid=16)
    voxels = int(arm.volumes[0].sum())
    kept = kept_voxels(arm.volumes[0], 6.0)
    assert 0 < kept <= 16**3 and kept % 512 == 0  # whole 8^3 blocks
    need = fit_module.memory_estimate(5, 16**3, voxels, 3, kept_voxels=kept)
    # float32 EM fields of all 5 frames (short: the cluster start tracks every frame) and the copy of EM's one
    # frame (frame_stride 4: frame 4), int16 final fields of the kept blocks, that frame's (R, P) inlier weights,
    # the chunks, the interpreter
    assert need == 4 * (5 + 1) * 16**3 + 2 * 5 * kept + 16 * 1 * 3 * voxels + 4 * 4 * 2**24 + 300 * 2**20
    monkeypatch.setattr(fit_module, "machine_memory", lambda device: need - 1)
    monkeypatch.setattr(fit_module, "fit_fields", lambda *a, **k: pytest.fail("the work started"))
    with pytest.raises(InputError, match=r"the fit needs about 0\.5 GiB .* more than the 0\.5 GiB of this machine"):
        artiseg.fit(arm.volumes, 3)
