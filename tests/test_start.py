"""The starts of EM: the cluster start, and how init.method=best chooses between starts."""

import dataclasses

import pytest
import torch
from conftest import arm_scores

import artiseg
from artiseg.config.fit import FitConfig, InitMethod, InitOptions, PartsOptions
from artiseg.core import em
from artiseg.core.distance import signed_distance
from artiseg.core.engine import EMEngine
from artiseg.core.grid import voxel_centres
from artiseg.core.mstep import PoseProblem
from artiseg.core.starts import Start, Starts, farthest_points, kmeans, merge_clusters
from artiseg.core.state import EMState


def _starts(volumes, parts):
    fields = signed_distance(volumes, torch.ones(3, dtype=torch.float64), smooth=0.0)
    pts, flat = voxel_centres(volumes[0], torch.ones(3), torch.zeros(3))
    problem = PoseProblem(fields, pts, fields[0].flatten()[flat], torch.ones(3), torch.zeros(3))
    return Starts(EMEngine(problem, flat, tuple(volumes.shape[1:]), parts, FitConfig(), 1.0, None)), pts


@pytest.mark.parametrize(
    ("method", "winner", "kept"),
    [("best", "staged", 1), ("best", "clusters", 2), ("best", "tie", 1), ("staged", "clusters", 1)],
)
def test_best_keeps_the_start_whose_fit_decides_more_voxels(monkeypatch, method, winner, kept):
    vol = torch.zeros(3, 16, 16, 16, dtype=torch.bool)
    vol[:, 4:12, 4:12, 3:13] = True
    starts, pts = _starts(vol, 2)
    engine = starts.engine

    def start(self, method):  # each start: one part's voxels
        lam = torch.zeros(3, len(pts))
        lam[1 if method is InitMethod.STAGED else 2] = 1.0
        rot, trans = torch.eye(3).expand(3, 2, 3, 3).clone(), torch.zeros(3, 2, 3)
        state = EMState(rot, trans, torch.ones(3, 2), torch.zeros(3), torch.zeros(()), lam)
        return Start(state, method)

    def share(self, state):  # each start's fit decides a known share of the voxels
        staged = bool(state.posterior[1].any())
        if winner == "tie":
            return 0.5
        return 0.8 if staged == (winner == "staged") else 0.3

    monkeypatch.setattr(Starts, "start", start)
    monkeypatch.setattr(em, "converge", lambda engine, state: state)
    monkeypatch.setattr(EMEngine, "decided_share", share)
    monkeypatch.setattr(EMEngine, "finish", lambda self, state: state)
    config = FitConfig(init=InitOptions(method=method), parts=PartsOptions(moves=0))  # the judge alone
    state = em.run_em(engine.problem, engine.flat, engine.shape, 2, config, voxel=1.0)
    assert int(state.posterior[:, 0].argmax()) == kept  # a tie: staged; init.method=staged runs no other start


def test_decided_share_is_high_for_the_right_labels_and_nothing_for_swapped_ones_or_label_0():
    # Two boxes: one still, one moving by a voxel along every axis a frame, so that no voxel's distance to the
    # surface stays as it was (a box sliding along one of its axes would leave its side voxels undecided). Under the
    # true motions the right labels are decided almost everywhere; the same motions with the labels swapped explain
    # every voxel worse than the other part does (negative margins), and label 0 counts as undecided.
    frames = 4
    vol = torch.zeros(frames, 24, 20, 20, dtype=torch.bool)
    for t in range(frames):
        vol[t, 2:7, 4:12, 4:12] = True
        vol[t, 10 + t : 15 + t, 4 + t : 12 + t, 4 + t : 12 + t] = True
    starts, pts = _starts(vol, 2)
    engine = starts.engine
    moving = pts[:, 0] >= 9
    rot = torch.eye(3).expand(frames, 2, 3, 3).clone()
    trans = torch.zeros(frames, 2, 3)
    trans[:, 1] = torch.arange(frames, dtype=torch.float32)[:, None]
    labels = 1 + moving.long()

    def share(labels):
        lam = torch.nn.functional.one_hot(labels, 3).T.float()
        return engine.decided_share(EMState(rot, trans, torch.ones(frames, 2), torch.zeros(3), torch.zeros(()), lam))

    right, swapped, none = share(labels), share(3 - labels), share(torch.zeros_like(labels))
    assert right >= 0.9, right
    assert swapped == 0.0 and none == 0.0, (swapped, none)


def _same_partition(a, b):
    """Whether two labellings group the points alike (up to the clusters' names)."""
    pairs = torch.unique(torch.stack([a, b]), dim=1)
    return pairs.shape[1] == len(torch.unique(a)) == len(torch.unique(b))


def test_kmeans_depends_on_the_points_positions_not_their_order_or_axis_order():
    gen = torch.Generator().manual_seed(0)
    pts = torch.rand(600, 3, generator=gen) * torch.tensor([12.0, 5.0, 7.0])
    base = kmeans(pts, 9)
    order = torch.randperm(len(pts), generator=gen)
    assert _same_partition(base[order], kmeans(pts[order], 9))  # the points in another order
    assert _same_partition(base, kmeans(pts[:, [2, 0, 1]], 9))  # the axes in another order
    assert _same_partition(base, kmeans(pts * torch.tensor([1.0, -1.0, 1.0]), 9))  # an axis flipped
    assert len(torch.unique(base)) == 9
    other = kmeans(pts, 9, seed=3)  # another seed starts the sampling elsewhere: still 9 clusters
    assert len(torch.unique(other)) == 9


def test_farthest_points_spread_from_the_point_farthest_from_the_centroid():
    pts = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [10.0, 0.0, 0.0], [9.0, 1.0, 0.0]])
    picked = farthest_points(pts, 3).tolist()
    assert picked[0] == 3  # 5.6 from the centroid (4.4, 0.2, 0)
    assert picked[1] == 0  # 10 from the first
    assert picked[2] == 2  # 2 from its nearest pick (0, 0, 0): farther from both picks than any other point
    assert farthest_points(pts, 2, first=1).tolist() == [1, 3]


@pytest.mark.slow
def test_cluster_start_fits_the_arm(small_arm):
    # On the arm the staged start is better (0.94 at this size); the cluster start is for long trees of small links.
    r = artiseg.fit(small_arm.volumes, 3, config=FitConfig(init=InitOptions(method="clusters")))
    s = arm_scores(r, small_arm)
    assert len(torch.unique(r.labels)) == 4
    assert s.accuracy >= 0.6 and s.epe <= 1.0, s


def test_merge_clusters_groups_clusters_that_share_a_motion():
    import numpy as np

    # Six clusters in a chain; 0-2 move as one body, 3-5 as another: under the other body's motions they misfit.
    body = np.array([0, 0, 0, 1, 1, 1])
    cost = np.where(body[:, None] == body[None, :], 1.0, 50.0)  # (motion, cluster)
    cost[2, 2] = 0.5  # cluster 2's own motion fits its body best
    touch = np.zeros((6, 6), dtype=bool)
    for i in range(5):
        touch[i, i + 1] = touch[i + 1, i] = True
    labels, pick = merge_clusters(cost, touch, 2)
    assert labels.tolist() in ([0, 0, 0, 1, 1, 1], [1, 1, 1, 0, 0, 0])
    assert sorted(body[pick].tolist()) == [0, 1]  # each group moves with a motion of its own body
    assert 2 in pick.tolist()  # the group of 0-2 keeps the motion that explains it best
    # nothing touches: the cheapest pair merges all the same
    labels, _ = merge_clusters(cost, np.zeros((6, 6), dtype=bool), 2)
    assert labels.tolist() in ([0, 0, 0, 1, 1, 1], [1, 1, 1, 0, 0, 0])


def test_merge_clusters_folds_an_isolated_cluster_instead_of_keeping_it():
    import numpy as np

    # Two 3-cluster bodies in a chain and a 7th cluster that touches nothing and costs nothing (an empty cluster):
    # with 2 groups the bodies stay apart and the empty cluster joins one of them.
    body = np.array([0, 0, 0, 1, 1, 1, 2])
    cost = np.where(body[:, None] == body[None, :], 1.0, 50.0)
    cost[:, 6] = 0.0
    touch = np.zeros((7, 7), dtype=bool)
    for i in range(5):
        touch[i, i + 1] = touch[i + 1, i] = True
    labels, _ = merge_clusters(cost, touch, 2)
    assert labels[0] == labels[1] == labels[2] != labels[3] == labels[4] == labels[5]


def test_merge_clusters_weighs_misfit_per_voxel_so_a_small_link_outlasts_a_split_body():
    import numpy as np

    # A rigid body of four 100-voxel clusters (0-3), each tracked a little off: under another body cluster's motion
    # a cluster misfits by 0.01 voxel^2 a voxel (1 summed). At the chain's end a 5-voxel link (4) moves on its own:
    # under any body motion it misfits by 0.19 a voxel (0.95 summed, less than the body's 1). Summed, the link is
    # the cheapest merge and two groups keep the body cut in two; per voxel the body's pieces merge first.
    size = np.array([100.0, 100, 100, 100, 5])
    per_voxel = np.full((5, 5), 0.01)
    per_voxel[:, 4] = per_voxel[4, :4] = 0.19
    np.fill_diagonal(per_voxel, 0.0)
    cost = per_voxel * size[None, :]  # (motion, cluster) summed misfit
    touch = np.zeros((5, 5), dtype=bool)
    for i in range(4):
        touch[i, i + 1] = touch[i + 1, i] = True
    labels, pick = merge_clusters(cost, touch, 2, sizes=size)
    assert labels[0] == labels[1] == labels[2] == labels[3] != labels[4]
    assert pick[labels[4]] == 4  # the link keeps its own motion
    summed, _ = merge_clusters(cost, touch, 2)  # the summed criterion, for contrast: the link joins the body
    assert summed[3] == summed[4]


@pytest.mark.parametrize(("frames", "stride"), [(41, 1), (81, 2), (201, 4)])
def test_cluster_start_tracks_at_least_forty_steps(monkeypatch, frames, stride):
    vol = torch.zeros(frames, 12, 12, 12, dtype=torch.bool)
    vol[:, 3:9, 3:9, 2:10] = True
    starts, pts = _starts(vol, 2)
    seen = []

    def track(self, rotation, translation, weights, parent, stride=None):
        seen.append(stride)
        raise StopIteration  # the stride is all this test needs

    monkeypatch.setattr(Starts, "track", track)
    with pytest.raises(StopIteration):
        starts.start(InitMethod.CLUSTERS)
    assert seen == [stride]  # every frame of a short sequence, every track_stride-th (4) of a long one


def test_the_staged_start_counts_the_parts_it_had_to_guess():
    # One rigid block that does not move, fitted with 3 parts: the first part explains every voxel, so the other two
    # are seeded by splitting a part at its far end (nothing left unexplained), each a guess.
    vol = torch.zeros(5, 12, 12, 20, dtype=torch.bool)
    vol[:, 3:9, 3:9, 2:18] = True
    starts, _ = _starts(vol, 3)
    assert starts.start(InitMethod.STAGED).guessed == 2
    assert starts.start(InitMethod.CLUSTERS).guessed == 0  # only the staged start guesses


def _body_and_arms(second: int):
    """Starts of 3 parts on a body with a 40-voxel arm on one side and a ``second``-voxel one on the other, and the
    state of one part holding the body, the arms unexplained (label 0); the voxel centres and the two arms' masks."""
    vol = torch.zeros(3, 12, 12, 30, dtype=torch.bool)
    vol[:, 4:8, 4:8, 10:20] = True  # body
    vol[:, 5:7, 5:7, 0:10] = True  # the long arm (40 voxels)
    vol[:, 5:7, 5:7, 20 : 20 + second // 4] = True  # the other arm
    starts, pts = _starts(vol, 3)
    body = (pts[:, 2] >= 9.5) & (pts[:, 2] < 19.5)
    post = torch.stack([(~body).float(), body.float()])
    state = EMState(rotation=torch.eye(3).expand(3, 1, 3, 3), translation=torch.zeros(3, 1, 3),
                    sigma=torch.ones(3, 1), alpha=torch.zeros(2), beta=torch.zeros(()), posterior=post)  # fmt: skip
    return starts, state, pts[:, 2] < 9.5, pts[:, 2] >= 19.5


def test_the_staged_start_seeds_every_separate_unexplained_region_at_once():
    # One seed in each arm, the larger first, both attached to the body; capped at the parts left.
    starts, state, long_arm, short_arm = _body_and_arms(24)
    for limit in (3, 2):  # parts to spare, or just enough: both arms (alike in size) in one round
        seeds = starts.seeds(state, limit=limit)
        assert [(parent, guess) for _, parent, guess in seeds] == [(0, False), (0, False)]
        assert bool(seeds[0][0].any()) and not bool((seeds[0][0] & ~long_arm).any())
        assert bool(seeds[1][0].any()) and not bool((seeds[1][0] & ~short_arm).any())
    (seed, _, _), *rest = starts.seeds(state, limit=1)
    assert not rest and bool((seed & long_arm).any())


def test_when_parts_run_short_a_round_leaves_regions_far_smaller_than_the_largest_for_later():
    # A long arm and an 8-voxel nub (a fifth of it) unexplained: with parts to spare both are seeded; when they would
    # take every part left, the arm alone (the carved arm: a phantom region beside the forearm took the hand's part).
    starts, state, long_arm, nub = _body_and_arms(8)
    assert len(starts.seeds(state, limit=3)) == 2
    (seed, parent, guess), *rest = starts.seeds(state, limit=2)
    assert not rest and (parent, guess) == (0, False)
    assert bool(seed.any()) and not bool((seed & ~long_arm).any())


def test_a_region_under_the_floor_is_seeded_before_a_part_is_split():
    # A 2000-voxel body and a 16-voxel arm left unexplained: the arm is under the 1 % floor (20 voxels) but holds
    # 8 or more, so it seeds the next part, attached to the body, instead of a split of the body. It counts as a
    # guess, as a split does.
    vol = torch.zeros(3, 14, 14, 30, dtype=torch.bool)
    vol[:, 2:12, 2:12, 4:24] = True  # body
    vol[:, 6:8, 6:8, 24:28] = True  # arm
    starts, pts = _starts(vol, 2)
    arm = pts[:, 2] >= 23.5
    post = torch.stack([arm.float(), (~arm).float()])
    state = EMState(rotation=torch.eye(3).expand(3, 1, 3, 3), translation=torch.zeros(3, 1, 3),
                    sigma=torch.ones(3, 1), alpha=torch.zeros(2), beta=torch.zeros(()), posterior=post)  # fmt: skip
    assert int(arm.sum()) == 16 < int(0.01 * len(pts)) + 1
    (seed, parent, guess), *rest = starts.seeds(state, limit=1)
    assert not rest and (parent, guess) == (0, True)
    assert bool(seed.any()) and not bool((seed & ~arm).any())
    post = torch.stack([(arm & (pts[:, 0] < 6.5) & (pts[:, 1] < 6.5)).float(), (~arm).float()])  # 4 voxels: too few
    post[1] = 1 - post[0]
    (seed, parent, guess), *rest = starts.seeds(dataclasses.replace(state, posterior=post), limit=1)
    assert not rest and guess and bool((seed & ~arm).any())  # nothing of 8 voxels left: the body split


@pytest.mark.parametrize("corner", [False, True])
def test_seed_grids_on_the_objects_box_are_the_whole_grids(corner):
    # _compact's distance transform and _components' labels run on the object's box and one voxel more within the
    # grid: the same as on the whole grid, for an object in the middle and one touching the grid's faces
    import numpy as np
    from scipy import ndimage

    g = torch.Generator().manual_seed(2)
    occ = torch.zeros(3, 14, 12, 16, dtype=torch.bool)
    where = (slice(0, 9), slice(4, 12), slice(9, 16)) if corner else (slice(3, 10), slice(2, 9), slice(4, 12))
    occ[(slice(None), *where)] = torch.rand(3, *[s.stop - s.start for s in where], generator=g) < 0.7
    starts, _ = _starts(occ.float(), 2)
    shape, flat = tuple(occ.shape[1:]), starts.engine.flat.numpy()
    region = torch.rand(len(flat), generator=g) < 0.6
    whole = np.zeros(int(np.prod(shape)), dtype=bool)
    whole[flat] = region.numpy()
    whole = whole.reshape(shape)
    box, local = starts._grid(region)
    assert box.size < whole.size
    assert np.array_equal(ndimage.distance_transform_edt(box).ravel()[local],
                          ndimage.distance_transform_edt(whole).ravel()[flat])  # fmt: skip
    structure = np.ones((3, 3, 3), dtype=bool)
    assert np.array_equal(ndimage.label(box, structure)[0].ravel()[local],
                          ndimage.label(whole, structure)[0].ravel()[flat])  # fmt: skip


def _turning_ell(frames: int, rate: float):
    """An L of voxels (a 16-voxel bar and a 6-voxel foot) turning about the world z axis through the bar's end by
    ``rate`` radians a frame: its volumes ``(T, 16, 28, 28)`` and true rotations ``(T, 3, 3)``."""
    import math

    centre = torch.tensor([8.0, 13.5, 13.5])
    idx = torch.stack(torch.meshgrid(*(torch.arange(n, dtype=torch.float64) for n in (16, 28, 28)), indexing="ij"), -1)
    rel = idx.reshape(-1, 3) - centre.double()
    vol, rots = [], []
    for t in range(frames):
        a = rate * t
        rot = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        rots.append(rot.float())
        q = rel @ rot.double()  # the inverse rotation of each voxel centre (rows times R = R^T applied)
        bar = (q[:, 0].abs() <= 2.5) & (q[:, 1].abs() <= 1.5) & (q[:, 2] >= -0.5) & (q[:, 2] <= 13.5)
        foot = (q[:, 0].abs() <= 2.5) & (q[:, 1] >= -1.5) & (q[:, 1] <= 6.5) & (q[:, 2] >= 10.5) & (q[:, 2] <= 13.5)
        vol.append((bar | foot).reshape(16, 28, 28))
    return torch.stack(vol), torch.stack(rots), centre


@pytest.mark.parametrize(("step", "kept"), [(0.0, "all"), (4.0, "all"), (4.0, "strides")])
def test_tracking_takes_more_frames_where_the_motion_outruns_the_stride(caplog, step, kept):
    # The foot's far end (7 voxels from the axis) moves 2.1 voxels a frame, 8.4 between tracked frames
    # (init.track_stride = 4): too far for one step, so frames between are tracked first (init.track_step), and the
    # motion is followed to the last frame. Tracked well, a frame is off by the voxelisation's 0.4-0.6 voxel. Where
    # the EM fields hold only the strides' frames (kept="strides", as a fit keeps them), the frames between are
    # solved on the final fields.
    import logging

    from artiseg.core.distance import FrameFields

    vol, rots, centre = _turning_ell(13, 0.3)
    fields = signed_distance(vol, torch.ones(3, dtype=torch.float64), smooth=0.0)
    pts, flat = voxel_centres(vol[0], torch.ones(3), torch.zeros(3))
    final = PoseProblem(fields, pts, fields[0].flatten()[flat], torch.ones(3), torch.zeros(3))
    problem = final
    if kept == "strides":
        stored = [0, 4, 8, 12]
        rows = tuple(stored.index(t) if t in stored else -1 for t in range(13))
        problem = PoseProblem(FrameFields(fields[stored], rows), pts, final.ref_values, torch.ones(3), torch.zeros(3))
    cfg = artiseg.config_from_dict({"init": {"track_step": step}})
    starts = Starts(EMEngine(problem, flat, tuple(vol.shape[1:]), 1, cfg, 1.0, None, final))
    eye = torch.eye(3).expand(13, 0, 3, 3)
    with caplog.at_level(logging.DEBUG, logger="artiseg"):
        rot, trans = starts.track(eye, torch.zeros(13, 0, 3), torch.ones(1, len(pts)), None)
    true = (pts - centre) @ rots.transpose(-1, -2) + centre  # (T, P, 3)
    error = ((pts @ rot[:, 0].transpose(-1, -2) + trans[:, 0, None]) - true).norm(dim=-1).mean(-1)  # (T,) voxels
    subdivided = sum(r.getMessage().endswith("(kept)") for r in caplog.records if "moved by over" in r.getMessage())
    if step == 0:  # one solve per stride: the step is too long and the track is lost (the contrast)
        assert subdivided == 0 and float(error.max()) > 3.0
    else:
        assert subdivided > 0 and float(error.max()) < 1.0


def test_a_long_step_that_one_solve_gets_right_is_kept_as_it_was(caplog):
    # A notched block sliding 1.25 voxels a frame, 5 between tracked frames: each solve moves it by more than the
    # trust region (init.track_step = 4), but reaches the same pose as the track through the frame halfway (costs
    # of 1e-10 to 4e-7, under the floor of a 0.01-voxel residual at every voxel): the one solve is kept, and the
    # track is the one of track_step = 0.
    import logging

    idx = torch.stack(torch.meshgrid(*(torch.arange(n, dtype=torch.float64) for n in (16, 20, 44)), indexing="ij"), -1)
    vol = []
    for t in range(13):
        q = idx.reshape(-1, 3) - torch.tensor([0.0, 0.0, 1.25 * t], dtype=torch.float64)
        box = (q[:, 0] >= 4) & (q[:, 0] <= 11) & (q[:, 1] >= 5) & (q[:, 1] <= 14) & (q[:, 2] >= 4) & (q[:, 2] <= 12)
        notch = (q[:, 0] >= 8) & (q[:, 1] >= 10) & (q[:, 2] >= 9)
        vol.append((box & ~notch).reshape(16, 20, 44))
    vol = torch.stack(vol)
    fields = signed_distance(vol, torch.ones(3, dtype=torch.float64), smooth=0.0)
    pts, flat = voxel_centres(vol[0], torch.ones(3), torch.zeros(3))
    problem = PoseProblem(fields, pts, fields[0].flatten()[flat], torch.ones(3), torch.zeros(3))
    tracks = {}
    for step in (0.0, 4.0):
        cfg = artiseg.config_from_dict({"init": {"track_step": step}})
        starts = Starts(EMEngine(problem, flat, tuple(vol.shape[1:]), 1, cfg, 1.0, None))
        with caplog.at_level(logging.DEBUG, logger="artiseg"):
            tracks[step] = starts.track(torch.eye(3).expand(13, 0, 3, 3), torch.zeros(13, 0, 3),
                                        torch.ones(1, len(pts)), None)  # fmt: skip
    said = [r.getMessage() for r in caplog.records if "moved by over" in r.getMessage()]
    assert said and all(m.endswith("(not kept)") for m in said)
    assert torch.equal(tracks[0.0][0], tracks[4.0][0]) and torch.equal(tracks[0.0][1], tracks[4.0][1])
    true = 1.25 * torch.arange(13.0)
    assert float((tracks[4.0][1][:, 0, 2] - true).abs().max()) < 0.1
