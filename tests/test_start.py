"""The starts of EM: the cluster start, the distinctness that chooses between starts."""

import torch
from conftest import arm_scores

import artiseg
from artiseg.config import FitConfig, InitOptions
from artiseg.distance import signed_distance
from artiseg.em import _Engine
from artiseg.grid import voxel_centres
from artiseg.mstep import PoseProblem
from artiseg.start import Starts, merge_clusters
from artiseg.state import EMState


def _starts(volumes, parts):
    fields = signed_distance(volumes, torch.ones(3, dtype=torch.float64), smooth=0.0)
    pts, flat = voxel_centres(volumes[0], torch.ones(3), torch.zeros(3))
    problem = PoseProblem(fields, pts, fields[0].flatten()[flat], torch.ones(3), torch.zeros(3))
    return Starts(_Engine(problem, flat, tuple(volumes.shape[1:]), parts, FitConfig(), 1.0, None)), pts


def test_distinctness_is_zero_for_parts_that_move_as_one():
    vol = torch.zeros(3, 16, 16, 16, dtype=torch.bool)
    vol[:, 4:12, 4:12, 3:8] = True
    vol[:, 4:12, 4:12, 8:13] = True
    starts, pts = _starts(vol, 2)
    labels = (pts[:, 2] >= 8).long() + 1
    lam = torch.cat([torch.zeros(1, len(pts)), torch.nn.functional.one_hot(labels - 1, 2).T.float()])
    rot = torch.eye(3).expand(3, 2, 3, 3).clone()
    trans = torch.zeros(3, 2, 3)
    state = EMState(rot, trans, torch.ones(3, 2), torch.zeros(3), torch.zeros(()), lam)
    assert starts.distinctness(state) == 0.0
    trans[1:, 1] = torch.tensor([0.0, 3.0, 0.0])  # part 2 moves 3 voxels away in frames 1 and 2
    state = EMState(rot, trans, torch.ones(3, 2), torch.zeros(3), torch.zeros(()), lam)
    assert abs(starts.distinctness(state) - 3.0) < 1e-4  # every EM frame (here: the last) sees 3 voxels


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
