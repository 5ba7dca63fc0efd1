"""Robot scenes from pybullet's bundled URDFs and a user's own (skipped without the 'scenes' extra)."""

import math

import pytest
import torch

from artiseg.errors import InputError

pytest.importorskip("pybullet_data")
pytest.importorskip("yourdfpy")

from artiseg.core.grid import voxel_centres  # noqa: E402
from artiseg.core.poses import transform_points  # noqa: E402
from artiseg.core.warp import sample_points  # noqa: E402
from artiseg.scenes.robots import load_robot, make_robot, rigid_groups  # noqa: E402


def test_fixed_links_form_one_part():
    groups, part_of = rigid_groups(load_robot("panda"))
    assert part_of["panda_link7"] == part_of["panda_link8"] == part_of["panda_hand"]
    assert part_of["panda_link6"] != part_of["panda_link7"]
    assert groups[0][0] == "panda_link0"


def test_xarm_scene_ground_truth_is_consistent():
    s = make_robot("xarm6", frames=5, grid=40)
    parts = len(s.part_names)
    assert s.poses.shape == (5, parts, 4, 4) and sorted(torch.unique(s.labels).tolist()) == list(range(parts + 1))
    assert torch.allclose(s.poses[0], torch.eye(4, dtype=torch.float64).expand(parts, 4, 4), atol=1e-9)
    last = s.volumes[-1].double()[None]
    for i in range(parts):
        pts, _ = voxel_centres(s.labels == i + 1, s.spacing, s.origin)
        moved = transform_points(s.poses[-1, i, :3, :3], s.poses[-1, i, :3, 3], pts)
        inside = sample_points(last, moved[None], s.spacing, s.origin)[0]
        # every moved voxel touches the last frame's occupancy; most lie well inside (a 30-voxel flange aliases)
        assert (inside > 0).float().mean() > 0.98 and (inside > 0.5).float().mean() > 0.7


def test_unknown_robot():
    with pytest.raises(InputError, match="choose one of panda, xarm6, a1, mini_cheetah, or give a path to a .urdf"):
        make_robot("r2d2")
    with pytest.raises(InputError, match="no URDF file 'nowhere/robot.urdf'"):
        make_robot("nowhere/robot.urdf")


URDF = """<?xml version="1.0"?>
<robot name="toy">
  <link name="world"/>
  <joint name="mount" type="{mount}"><parent link="world"/><child link="base"/><axis xyz="0 0 1"/>
    <limit lower="-0.5" upper="0.5" effort="1" velocity="1"/></joint>
  <link name="base"><visual><geometry><box size="0.4 0.4 0.2"/></geometry></visual></link>
  <joint name="elbow" type="revolute"><parent link="base"/><child link="arm"/>
    <origin xyz="0 0 0.1"/><axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <link name="arm"><visual><origin xyz="0 0 0.3"/><geometry><cylinder radius="0.06" length="0.6"/></geometry>
    </visual></link>
  <joint name="tip_mount" type="fixed"><parent link="arm"/><child link="tip"/><origin xyz="0 0 0.6"/></joint>
  <link name="tip"><visual><geometry><sphere radius="0.1"/></geometry></visual></link>
  {extra}
</robot>
"""


@pytest.mark.parametrize("mount", ["fixed", "revolute"])
def test_a_users_urdf_of_boxes_cylinders_and_spheres_makes_a_scene(tmp_path, mount):
    # a base link without geometry ("world") is no part, fixed to its child or moving it: the child's group takes
    # it in; the fixed sphere is one part with the cylinder it sits on
    path = tmp_path / "toy.urdf"
    path.write_text(URDF.format(mount=mount, extra=""))
    s = make_robot(path, frames=5, grid=48)
    assert s.part_names == ("base", "arm")  # named after the links they move with
    assert sorted(torch.unique(s.labels).tolist()) == [0, 1, 2]
    sizes = torch.bincount(s.labels.flatten())[1:].double() * float(s.spacing[0]) ** 3
    # the box, and the cylinder with the sphere, voxelised (surface voxels count whole: a little more)
    assert 0.8 < float(sizes[0]) / (0.4 * 0.4 * 0.2) < 1.6
    assert 0.8 < float(sizes[1]) / (math.pi * 0.06**2 * 0.6 + 4 / 3 * math.pi * 0.1**3) < 1.6  # 1.38 here
    (j,) = s.joints
    assert (j.parent, j.child, j.type) == (1, 2, "hinge")
    rel = torch.linalg.inv(s.poses[-1, 0]) @ s.poses[-1, 1]
    assert torch.allclose(rel[:3, :3] @ j.axis, j.axis, atol=1e-6)  # the hinge turns about its true axis
    assert torch.allclose(rel[:3, :3] @ j.point + rel[:3, 3], j.point, atol=1e-6)
    assert not torch.allclose(rel[:3, :3], torch.eye(3, dtype=rel.dtype), atol=1e-3)  # and it turns


def test_a_ros_package_layout_resolves_its_meshes_and_a_lost_mesh_is_left_out(tmp_path, caplog):
    # pkg/urdf/toy.urdf names package://pkg/meshes/box.stl; the arm's mesh is missing: the arm is no part of its
    # own, and moves with the base it hangs from
    import trimesh

    (tmp_path / "pkg" / "urdf").mkdir(parents=True)
    (tmp_path / "pkg" / "meshes").mkdir()
    trimesh.creation.box(extents=(0.4, 0.4, 0.2)).export(tmp_path / "pkg" / "meshes" / "box.stl")
    text = URDF.format(mount="fixed", extra="")
    text = text.replace('<box size="0.4 0.4 0.2"/>', '<mesh filename="package://pkg/meshes/box.stl"/>')
    path = tmp_path / "pkg" / "urdf" / "toy.urdf"
    path.write_text(text)
    s = make_robot(path, frames=3, grid=32)
    assert s.part_names == ("base", "arm")
    assert 0.8 < float((s.labels == 1).sum()) * float(s.spacing[0]) ** 3 / (0.4 * 0.4 * 0.2) < 1.6  # the mesh
    lost = text.replace('<cylinder radius="0.06" length="0.6"/>', '<mesh filename="package://pkg/meshes/arm.stl"/>')
    lost = lost.replace('<sphere radius="0.1"/>', '<mesh filename="package://pkg/meshes/tip.stl"/>')
    path.write_text(lost)
    with caplog.at_level("WARNING", logger="artiseg"):
        s = make_robot(path, frames=3, grid=32)
    assert "did not load, so they are left out" in caplog.text and "arm, tip" in caplog.text
    assert s.part_names == ("base",) and s.joints == ()


@pytest.mark.slow
def test_synth_robot_from_a_urdf_says_what_went_wrong_in_one_line(tmp_path):
    # yourdfpy's and trimesh's own logs (a mesh not found, a parse it retried) stay out of the command's output
    import subprocess
    import sys

    def synth(path):
        out = tmp_path / "x.npz"
        return subprocess.run([sys.executable, "-m", "artiseg.cli", "synth", "robot", str(path), "--out", str(out),
                               "--frames", "3", "--grid", "24"], capture_output=True, text=True, timeout=300)  # fmt: skip

    lost = tmp_path / "lost.urdf"
    lost.write_text(URDF.format(mount="fixed", extra="").replace('<sphere radius="0.1"/>', '<mesh filename="x.stl"/>'))
    p = synth(lost)
    assert p.returncode == 0, p.stderr
    assert p.stderr.strip().splitlines() == [
        f"artiseg: warning: the meshes of these links of {lost} did not load, so they are left out (each moves with "
        "the part it hangs from): tip"
    ]
    broken = tmp_path / "broken.urdf"
    broken.write_text('<robot name="x"><link name="a">\n')
    p = synth(broken)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert p.stderr.startswith("artiseg: error: ")


def test_a_urdf_inside_pybullet_data_is_found_by_its_path_there():
    s = make_robot("kuka_iiwa/model.urdf", frames=2, grid=24)
    assert len(s.part_names) == 8 and len(s.joints) == 7


def test_a_urdf_that_cannot_make_a_scene_is_refused(tmp_path):
    bad = tmp_path / "broken.urdf"
    bad.write_text("a robot")
    with pytest.raises(InputError, match="is not a URDF that yourdfpy can read"):
        make_robot(bad, frames=2, grid=16)
    lost = tmp_path / "lost.urdf"
    lost.write_text('<robot name="x"><link name="a"><visual><geometry><mesh filename="package://x/gone.stl"/>'
                    "</geometry></visual></link></robot>")  # fmt: skip
    with pytest.raises(InputError, match="no link of .*lost.urdf has geometry to voxelise"):
        make_robot(lost, frames=2, grid=16)
    free = tmp_path / "free.urdf"
    free.write_text(URDF.format(mount="floating", extra=""))
    with pytest.raises(InputError, match=r"joints of several degrees of freedom: mount \(floating\)"):
        make_robot(free, frames=2, grid=16)
    two = tmp_path / "two.urdf"
    extra = (
        '<joint name="other" type="revolute"><parent link="world"/><child link="side"/><axis xyz="0 1 0"/>'
        '<limit lower="-1" upper="1" effort="1" velocity="1"/></joint>'
        '<link name="side"><visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual></link>'
    )
    two.write_text(URDF.format(mount="revolute", extra=extra))
    with pytest.raises(InputError, match="base link 'world' has no geometry and 2 moving child links"):
        make_robot(two, frames=2, grid=16)


@pytest.mark.slow
def test_true_joints_are_fixed_by_the_relative_motions():
    # A hinge's point and axis stay put under the child's motion relative to its parent; a slider's rotation is 0.
    s = make_robot("panda", frames=4, grid=40)
    assert len(s.joints) == len(s.part_names) - 1
    for j in s.joints:
        rel = torch.linalg.inv(s.poses[-1, j.parent - 1]) @ s.poses[-1, j.child - 1]
        rot, trans = rel[:3, :3], rel[:3, 3]
        if j.type == "hinge":
            assert torch.allclose(rot @ j.point + trans, j.point, atol=1e-6)
            assert torch.allclose(rot @ j.axis, j.axis, atol=1e-6)
        else:
            assert torch.allclose(rot, torch.eye(3, dtype=rot.dtype), atol=1e-6)
            step = trans / trans.norm()
            assert abs(float(step @ j.axis)) > 1 - 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("name", ["a1", "mini_cheetah"])
def test_legged_robots_load_with_one_part_per_moving_link_group(name, caplog):
    with caplog.at_level("WARNING", logger="artiseg"):
        coarse = make_robot(name, frames=2, grid=16)  # links of a voxel or two: named, not silently lost
    assert any("too few to segment" in r.getMessage() for r in caplog.records)
    assert coarse.labels.shape == (16, 16, 16)
    s = make_robot(name, frames=3, grid=32)
    parts = len(s.part_names)
    assert parts == 13 and len(s.joints) == parts - 1  # a body and four legs of three moving links
    assert sorted(torch.unique(s.labels).tolist()) == list(range(parts + 1))  # every part has voxels
    assert not torch.equal(s.poses[-1, 0], s.poses[0, 0])  # the base moves too


@pytest.mark.slow
def test_staggered_joints_keep_their_sweeps_but_not_their_timing():
    # In step, the mini cheetah's right front and hind abductors turn about one line by the same angle: their
    # links move identically. Staggered, each joint has its own stretch of the sequence; the end pose is the same.
    together = make_robot("mini_cheetah", frames=9, grid=32)
    staggered = make_robot("mini_cheetah", frames=9, grid=32, staggered=True)
    fr, hr = together.part_names.index("abduct_fr"), together.part_names.index("abduct_hr")
    assert torch.allclose(together.poses[:, fr], together.poses[:, hr], atol=1e-9)
    assert not torch.allclose(staggered.poses[:, fr], staggered.poses[:, hr], atol=1e-3)
    assert together.part_names == staggered.part_names
    assert torch.allclose(together.poses[-1], staggered.poses[-1], atol=1e-9)  # every sweep ends where it did
    assert not torch.allclose(together.poses[4], staggered.poses[4], atol=1e-3)
