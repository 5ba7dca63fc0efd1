"""Procedural trees of many links (artiseg.scenes.trees): structure, ground truth, determinism, refusals, the CLI."""

import math

import numpy as np
import pytest
import torch

from artiseg.cli.app import main
from artiseg.core.grid import voxel_centres
from artiseg.core.poses import transform_points
from artiseg.errors import InputError
from artiseg.io.readers import read_npz
from artiseg.scenes import TREE_KINDS, design_tree, make_tree, tree_link_counts
from artiseg.scenes.trees import _link_sdf

# the grid at which every link of a kind's default tree covers voxels enough to test (legs and fingers are thin)
GRID = {"chain": 48, "hand": 48, "hexapod": 48, "insect": 64, "quadruped": 48, "creature": 64}
DEFAULT_LINKS = {"chain": 8, "hand": 16, "hexapod": 19, "insect": 31, "quadruped": 15, "creature": 12}


@pytest.fixture(scope="module")
def scenes():
    return {kind: make_tree(kind, frames=6, grid=GRID[kind]) for kind in TREE_KINDS}


def test_link_counts_per_kind():
    assert tree_link_counts("hand") == (16,)
    assert tree_link_counts("hexapod")[:3] == (7, 13, 19) and max(tree_link_counts("hexapod")) <= 60
    assert tree_link_counts("insect")[:2] == (29, 31) and max(tree_link_counts("insect")) == 59
    assert tree_link_counts("quadruped")[:3] == (7, 11, 15)
    assert tree_link_counts("chain") == tree_link_counts("creature") == tuple(range(2, 61))
    for kind, links in (("hexapod", 7), ("insect", 29), ("quadruped", 7), ("chain", 2), ("creature", 2)):
        assert len(design_tree(kind, links=links, frames=2).links) == links
    for kind in ("chain", "creature"):
        assert len(design_tree(kind, links=60, frames=2).links) == 60
    names = design_tree("insect", links=33, frames=2).links
    assert sum(link.name.startswith("antenna_l") for link in names) == 3  # 27 + 2 * 3
    assert sum("_tarsus" in link.name for link in names) == 6


def test_every_part_has_voxels_and_the_object_stays_inside(scenes):
    for kind, s in scenes.items():
        parts = len(s.part_names)
        assert parts == DEFAULT_LINKS[kind] and s.poses.shape == (6, parts, 4, 4), kind
        counts = torch.bincount(s.labels.flatten(), minlength=parts + 1)
        assert int(counts[1:].min()) >= 8, (kind, counts)
        assert torch.equal(s.labels > 0, s.volumes[0]), kind  # labels exactly the frame-0 occupancy
        v = s.volumes
        for axis in (1, 2, 3):  # no frame touches the grid's faces
            assert not v.narrow(axis, 0, 1).any() and not v.narrow(axis, v.shape[axis] - 1, 1).any(), kind


def test_poses_are_rigid_and_move_the_labels_onto_each_frame(scenes):
    for kind, s in scenes.items():
        rot = s.poses[..., :3, :3]
        assert s.poses.dtype == torch.float64
        assert torch.allclose(s.poses[0], torch.eye(4, dtype=torch.float64).expand_as(s.poses[0]), atol=1e-9)
        assert torch.allclose(rot @ rot.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(rot), atol=1e-9)
        assert torch.allclose(torch.linalg.det(rot), torch.ones(rot.shape[:2], dtype=torch.float64), atol=1e-9)
        for t in (3, 5):
            frame = s.volumes[t]
            grown = torch.nn.functional.max_pool3d(frame[None, None].float(), 3, stride=1, padding=1)[0, 0] > 0
            moved_at, still_at = [], []
            for i in range(len(s.part_names)):
                pts, _ = voxel_centres(s.labels == i + 1, s.spacing, s.origin)
                moved = transform_points(s.poses[t, i, :3, :3], s.poses[t, i, :3, 3], pts)
                moved_at.append(((moved - s.origin) / s.spacing).round().long())
                still_at.append(torch.nonzero(s.labels == i + 1))
            moved, still = torch.cat(moved_at), torch.cat(still_at)
            assert int(moved.min()) >= 0 and int(moved.max()) < frame.shape[0], (kind, t)
            hit = frame[moved[:, 0], moved[:, 1], moved[:, 2]].double().mean()
            near = grown[moved[:, 0], moved[:, 1], moved[:, 2]].double().mean()
            # the true motions carry frame 0 onto frame t: every moved voxel lands within a voxel of the occupancy,
            # most on it (links 2 to 4 voxels thick alias by a voxel at their rim: 82-90 % at 48^3, 92-94 % at 96^3
            # in frames 3 and 5); not moving the voxels does not
            assert hit > 0.75 and near > 0.995, (kind, t, float(hit), float(near))
            assert frame[still[:, 0], still[:, 1], still[:, 2]].double().mean() < hit - 0.15, (kind, t)


def test_joints_form_a_tree_and_hold_their_point_and_axis(scenes):
    types = set()
    for kind, s in scenes.items():
        parts = len(s.part_names)
        children = sorted(j.child for j in s.joints)
        assert children == list(range(2, parts + 1)), kind  # every non-root part has exactly one parent
        for j in s.joints:
            assert 1 <= j.parent < j.child and j.type in ("hinge", "ball"), (kind, j)
            types.add(j.type)
            assert j.point.shape == (3,) and math.isclose(float(j.axis.norm()), 1.0, abs_tol=1e-9)
            # the child's motion relative to its parent keeps the joint's point (and a hinge's axis) fixed
            rel = torch.linalg.inv(s.poses[:, j.parent - 1]) @ s.poses[:, j.child - 1]  # (T, 4, 4)
            at = rel[:, :3, :3] @ j.point + rel[:, :3, 3]
            assert torch.allclose(at, j.point.expand_as(at), atol=1e-9), (kind, j.child)
            if j.type == "hinge":
                axis = rel[:, :3, :3] @ j.axis
                assert torch.allclose(axis, j.axis.expand_as(axis), atol=1e-9), (kind, j.child)
    assert types == {"hinge", "ball"}


@pytest.mark.parametrize("kind", TREE_KINDS)
def test_every_link_moves_visibly_relative_to_its_parent(kind):
    """At the default 64^3 grid each link's far end moves a few voxels relative to its parent at some frame (3.0
    to 5.7 voxels as the least over a tree's links, seeds 0-2), and the root itself moves."""
    s = make_tree(kind, frames=8, grid=64)
    voxel = float(s.spacing[0])
    for j in s.joints:
        pts, _ = voxel_centres(s.labels == j.child, s.spacing, s.origin)
        rel = torch.linalg.inv(s.poses[:, j.parent - 1]) @ s.poses[:, j.child - 1]
        moved = transform_points(rel[:, None, :3, :3], rel[:, None, :3, 3], pts[None])  # (T, P, 3)
        shift = (moved - pts).norm(dim=-1).amax() / voxel
        assert shift >= 2.5, (kind, s.part_names[j.child - 1], float(shift))
    root = s.poses[:, 0]
    assert float((root[:, :3, 3]).norm(dim=-1).amax()) / voxel > 1.0


def test_links_hardly_overlap_in_frame_zero():
    """A voxel lies in two links (beyond a link and its parent, or two siblings at one joint) for under 1 % of the
    object: the overlap rule decides few voxels."""
    for kind in TREE_KINDS:
        for seed in (0, 1):
            design = design_tree(kind, frames=2, seed=seed)
            lo, hi = design.bounds()
            pts = torch.from_numpy(np.stack(np.meshgrid(*[np.linspace(lo[k], hi[k], 40) for k in range(3)],
                                                        indexing="ij"), -1).reshape(-1, 3))  # fmt: skip
            inside = []
            for i, link in enumerate(design.links):
                w = torch.from_numpy(design.world_from_link[0, i])
                local = ((pts - w[:3, 3]) @ w[:3, :3]).float()
                inside.append(_link_sdf(link, local[:, 0], local[:, 1], local[:, 2]) < 0)
            inside = torch.stack(inside)  # (R, P)
            occupied = inside.any(0)
            parent = [link.parent for link in design.links]
            related = torch.zeros(len(parent), len(parent), dtype=torch.bool)
            for a in range(len(parent)):
                for b in range(len(parent)):
                    related[a, b] = a == b or parent[a] == b or parent[b] == a or parent[a] == parent[b]
            # points inside two links that are neither parent and child nor siblings
            clash = ((inside.float() * ((~related).float() @ inside.float())).sum(0) > 0).sum()
            assert float(clash) / float(occupied.sum()) < 0.01, (kind, seed, int(clash), int(occupied.sum()))


def test_same_seed_same_scene_other_seed_other_scene():
    a = make_tree("creature", links=9, frames=4, grid=24, seed=3)
    b = make_tree("creature", links=9, frames=4, grid=24, seed=3)
    for x, y in ((a.volumes, b.volumes), (a.labels, b.labels), (a.poses, b.poses), (a.spacing, b.spacing),
                 (a.origin, b.origin)):  # fmt: skip
        assert torch.equal(x, y)
    assert a.part_names == b.part_names and all(
        torch.equal(p.point, q.point) for p, q in zip(a.joints, b.joints, strict=True)
    )
    c = make_tree("creature", links=9, frames=4, grid=24, seed=4)
    assert not torch.equal(a.volumes, c.volumes) and not torch.equal(a.poses, c.poses)
    # for a fixed kind the seed varies sizes and motion, not the structure
    h1, h2 = make_tree("hand", frames=3, grid=24, seed=0), make_tree("hand", frames=3, grid=24, seed=1)
    assert h1.part_names == h2.part_names and not torch.equal(h1.poses, h2.poses)


def test_root_and_amplitude():
    fixed = make_tree("quadruped", links=7, frames=5, grid=24, moving_root=False)
    eye = torch.eye(4, dtype=torch.float64).expand(5, 4, 4)
    assert torch.allclose(fixed.poses[:, 0], eye, atol=1e-12)
    assert not torch.allclose(make_tree("quadruped", links=7, frames=5, grid=24).poses[:, 0], eye, atol=1e-3)
    still = make_tree("chain", links=5, frames=4, grid=24, amplitude=0.0)
    assert torch.equal(still.volumes, still.volumes[:1].expand_as(still.volumes))
    values = design_tree("chain", links=12, frames=30, amplitude=5.0).joint_values
    assert max(float(np.abs(v).max()) for v in values[1:]) <= 1.3 + 1e-12  # clipped at the limits
    assert all(not np.any(v[0]) for v in values)  # frame 0 is the rest pose


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"kind": "tripod"}, "unknown tree kind 'tripod'; choose one of chain, hand"),
        ({"kind": "hand", "links": 15}, "a hand has 16 links"),
        ({"kind": "insect", "links": 30}, "an insect has 27 \\+ 2a .*: 29, 31, 33"),
        ({"kind": "hexapod", "links": 8}, "1 \\+ 6k"),
        ({"kind": "chain", "links": 61}, "a chain has 2 to 60 links; got 61"),
        ({"kind": "creature", "links": 1}, "2 to 60 links; got 1"),
        ({"kind": "chain", "links": 2.5}, "got 2.5"),
        ({"kind": "chain", "links": True}, "got True"),
        ({"frames": 1}, "frames must be a whole number from 2"),
        ({"grid": 8}, "grid must be a whole number of voxels from 16"),
        ({"seed": -1}, "seed must be a whole number"),
        ({"amplitude": -1.0}, "amplitude must be a finite number >= 0"),
        ({"amplitude": float("nan")}, "amplitude must be a finite number"),
        ({"moving_root": "yes"}, "moving_root must be True or False"),
    ],
)
def test_bad_arguments_are_refused_in_one_line(kwargs, message):
    kwargs = {"frames": 2, "grid": 16, **kwargs}
    with pytest.raises(InputError, match=message) as err:
        make_tree(**kwargs)
    assert "\n" not in str(err.value)


def test_cli_synth_tree_writes_a_loadable_file(tmp_path, capsys):
    out = tmp_path / "hand.npz"
    argv = ["synth", "tree", "hand", "--out", str(out), "--frames", "3", "--grid", "24", "--cameras", "2",
            "--image-size", "32"]  # fmt: skip
    assert main(argv) == 0
    assert (
        "hand tree volumes and silhouettes from 2 cameras, 3 frames of 24^3, 16 parts: palm" in capsys.readouterr().out
    )
    data = read_npz(out)
    assert data["volumes"].shape == (3, 24, 24, 24) and data["gt_poses"].shape == (3, 16, 4, 4)
    assert data["masks"].shape == (3, 2, 32, 32) and data["masks"].any()
    same = make_tree("hand", frames=3, grid=24)
    assert np.array_equal(data["volumes"], same.volumes.numpy()) and np.array_equal(data["gt_labels"], same.labels)
    chain = tmp_path / "chain.npz"
    assert main(["synth", "tree", "chain", "--links", "4", "--fixed-root", "--out", str(chain), "--frames", "2",
                 "--grid", "16", "--seed", "2"]) == 0  # fmt: skip
    poses = read_npz(chain)["gt_poses"]
    assert poses.shape == (2, 4, 4, 4) and np.allclose(poses[:, 0], np.eye(4))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["tree"], "synth tree needs a kind: one of chain, hand"),
        (["tree", "hand", "--links", "5"], "a hand has 16 links"),
        (["tree", "chain", "--noise", "1"], "--noise: not for a tree"),
        (["tree", "chain", "--staggered"], "--staggered: not for a tree"),
        (["arm", "--links", "5"], "--links: synth tree only"),
        (["arm", "--fixed-root"], "--fixed-root: synth tree only"),
    ],
)
def test_cli_synth_tree_refusals(argv, message, tmp_path, capsys):
    out = tmp_path / "x.npz"
    assert main(["synth", *argv, "--out", str(out), "--frames", "2", "--grid", "16"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and not out.exists()


def test_the_command_lines_tree_kinds_are_the_scenes():
    from artiseg.cli.synth import TREE_KINDS as CLI_KINDS  # kept there so that --help needs no torch
    from artiseg.scenes.trees import TREE_KINDS

    assert CLI_KINDS == TREE_KINDS
