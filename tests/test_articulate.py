"""The kinematic model refitted to the volumes: a tilted axis and a shifted point come back to the truth."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from artiseg.core.grid import voxel_centres
from artiseg.core.poses import to_matrix
from artiseg.core.warp import move_labels
from artiseg.errors import InputError
from artiseg.kinematics import JointType, KinematicTree, kinematic_tree, pose_parts
from artiseg.kinematics.articulate import fit_articulated
from artiseg.scenes.arm import make_arm


@pytest.fixture(scope="module")
def arm():
    return make_arm(frames=9, grid=32)


def one_hot(labels, parts):
    return torch.nn.functional.one_hot(labels, parts + 1).permute(3, 0, 1, 2).float()


def angle(a, b):
    return math.degrees(math.acos(min(1.0, abs(float(a.double() @ b.double())))))


def tilted(joint, degrees, shift):
    """The joint with its axis turned by ``degrees`` about a perpendicular and its point moved by ``shift``."""
    perp = torch.linalg.cross(joint.axis, torch.tensor([0.3, 0.5, 0.8], dtype=torch.float64))
    perp = perp / perp.norm()
    turn = axis_angle_to_rotation_matrix((math.radians(degrees) * perp)[None])[0]
    off = torch.linalg.cross(joint.axis, perp)
    return dataclasses.replace(joint, axis=turn @ joint.axis, point=joint.point + shift * off)


def blocks(relative, frames=6):
    """A box (part 1) that turns and shifts a little, and a box (part 2) on top of it whose motion relative to it is
    ``relative(s)`` ``(4, 4)`` for s from 0 to 1: labels, occupancy volumes ``(T, 24, 24, 28)`` (the frame-0 labels
    moved onto the grid), poses ``(T, 2, 4, 4)``, spacing 1 and origin 0."""
    sp, org = torch.ones(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    labels = torch.zeros(24, 24, 28, dtype=torch.long)
    labels[6:16, 7:17, 2:12] = 1
    labels[8:14, 9:13, 12:24] = 2
    poses = torch.eye(4, dtype=torch.float64).expand(frames, 2, 4, 4).clone()
    centre = torch.tensor([11.0, 11.0, 8.0], dtype=torch.float64)
    for t in range(1, frames):
        s = t / (frames - 1)
        base = axis_angle_to_rotation_matrix(torch.tensor([[0.0, 0.0, 0.15 * s]], dtype=torch.float64))[0]
        poses[t, 0] = to_matrix(base, centre - base @ centre + torch.tensor([0.5 * s, 0.0, 0.0], dtype=torch.float64))
        poses[t, 1] = poses[t, 0] @ relative(s)
    volumes = torch.stack([move_labels(labels, poses[t], sp, org) > 0 for t in range(frames)])
    return labels, volumes, poses, sp, org


AXIS = torch.tensor([0.9, 0.3, 0.1], dtype=torch.float64) / math.sqrt(0.91)
POINT = torch.tensor([11.0, 11.0, 12.0], dtype=torch.float64)


def about(vec, point):
    rot = axis_angle_to_rotation_matrix(vec[None])[0]
    return to_matrix(rot, point - rot @ point)


def hinged_blocks(frames=6):
    """The blocks hinged about a skew axis, 57 degrees (1 rad) at the end: labels, volumes, poses, the true axis and
    a point on it, spacing, origin."""
    labels, volumes, poses, sp, org = blocks(lambda s: about(s * AXIS, POINT), frames)
    return labels, volumes, poses, AXIS, POINT, sp, org


@pytest.mark.slow
def test_a_tilted_hinge_axis_and_a_shifted_point_are_fitted_back_to_the_volumes():
    labels, volumes, poses, axis, point, sp, org = hinged_blocks()
    tree = kinematic_tree(poses, labels, sp, org)
    assert tree.joints[0].type is JointType.HINGE and angle(tree.joints[0].axis, axis) < 1e-6
    bad = dataclasses.replace(tree, joints=[tilted(tree.joints[0], 15.0, 2.0)])
    assert angle(bad.joints[0].axis, axis) > 14.9
    fit = fit_articulated(bad, volumes, one_hot(labels, 2), sp, org, free_poses=poses, iterations=50)
    assert fit.loss < 0.7 * fit.loss_start
    j = fit.tree.joints[0]
    # Back from 15 degrees to within 5.5, and from 2 voxels to within 0.5: the data term's own optimum lies 4.5
    # degrees from the true axis here (started from the truth, the refit moves there: the voxels alias).
    assert angle(j.axis, axis) < 5.5, angle(j.axis, axis)
    off = point - j.point
    assert float((off - (off @ j.axis) * j.axis).norm()) < 0.5  # the true point lies near the refitted axis
    assert abs(float(j.values[-1]) - 1.0) < 0.1  # the angle at the end: 1 rad (within 5.7 degrees, as the axis)


def test_the_poses_are_forward_kinematics_on_the_refitted_tree(arm):
    tree = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin)
    fit = fit_articulated(tree, arm.volumes, one_hot(arm.labels, 3), arm.spacing, arm.origin, iterations=10)
    assert torch.equal(fit.poses[0], torch.eye(4, dtype=torch.float64).expand(3, 4, 4))
    t = 5
    values = {j.child: j.values[t] for j in fit.tree.joints}
    assert torch.allclose(pose_parts(fit.tree, values, fit.tree.root_poses[t]), fit.poses[t], atol=1e-9)
    for i in range(3):  # started from the true tree, each part's centre stays near its true motion
        pts, _ = voxel_centres(arm.labels == i + 1, arm.spacing, arm.origin)
        c = pts.mean(0)
        gap = (fit.poses[:, i, :3, :3] @ c + fit.poses[:, i, :3, 3]) - (
            arm.poses[:, i, :3, :3] @ c + arm.poses[:, i, :3, 3]
        )
        assert float(gap.norm(dim=-1).max()) < 0.5, (i, gap.norm(dim=-1))


def test_the_refit_keeps_the_tree_and_each_joints_type_and_direction(arm):
    tree = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin, prefer={3: "ball"})
    fit = fit_articulated(tree, arm.volumes, one_hot(arm.labels, 3), arm.spacing, arm.origin, iterations=20)
    assert [(j.parent, j.child, j.type) for j in fit.tree.joints] == [(j.parent, j.child, j.type) for j in tree.joints]
    for old, new in zip(tree.joints, fit.tree.joints, strict=True):
        assert new.values.shape == old.values.shape
        assert float(new.values[0].abs().max()) == 0.0
        if new.type is JointType.HINGE:
            assert float(new.axis @ old.axis) > 0  # the direction (and the sign of the angles) kept
    assert math.isnan(fit.loss_free) and fit.loss <= fit.loss_start


def test_a_slider_is_refitted_along_its_direction():
    arm = make_arm(frames=5, grid=24)
    tree = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin, prefer={2: "slider"})
    fit = fit_articulated(tree, arm.volumes, one_hot(arm.labels, 3), arm.spacing, arm.origin, iterations=10)
    j = {j.child: j for j in fit.tree.joints}[2]
    assert j.type is JointType.SLIDER and abs(float(j.axis.norm()) - 1.0) < 1e-6
    assert fit.loss <= fit.loss_start and torch.isfinite(fit.poses).all()


def test_inputs_that_disagree_are_refused(arm):
    tree = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin)
    post = one_hot(arm.labels, 3)
    with pytest.raises(InputError, match=r"posterior must be \(R \+ 1, D, H, W\)"):
        fit_articulated(tree, arm.volumes, post[:3], arm.spacing, arm.origin)
    with pytest.raises(InputError, match=r"must hold values \(5,\) for the volumes' 5 frames, got \(9,\)"):
        fit_articulated(tree, arm.volumes[:5], post, arm.spacing, arm.origin)
    empty = post.clone()
    empty[0] += empty[2]
    empty[2] = 0
    with pytest.raises(InputError, match=r"part\(s\) \[2\] have no voxel"):
        fit_articulated(tree, arm.volumes, empty, arm.spacing, arm.origin)
    with pytest.raises(InputError, match="scale"):
        fit_articulated(tree, arm.volumes, post, arm.spacing, arm.origin, scale=0.0)
    with pytest.raises(InputError, match="free_poses"):
        fit_articulated(tree, arm.volumes, post, arm.spacing, arm.origin, free_poses=arm.poses[:, :2])


def test_a_slider_with_a_tilted_direction_and_short_values_is_fitted_back():
    d = torch.tensor([0.2, 0.3, 0.93], dtype=torch.float64)
    d = d / d.norm()
    labels, volumes, poses, sp, org = blocks(lambda s: to_matrix(torch.eye(3, dtype=torch.float64), 4.0 * s * d))
    tree = kinematic_tree(poses, labels, sp, org, prefer={2: "slider"})
    j = tree.joints[0]
    assert j.type is JointType.SLIDER and angle(j.axis, d) < 1.0
    bad = dataclasses.replace(tilted(j, 12.0, 0.0), values=0.7 * j.values)
    fit = fit_articulated(dataclasses.replace(tree, joints=[bad]), volumes, one_hot(labels, 2), sp, org, iterations=50)
    j = fit.tree.joints[0]
    assert angle(j.axis, d) < 4.0, angle(j.axis, d)
    # world units (here voxels): 2.8 given, 4 true; the box slides along its own faces, so the volumes change in
    # steps of a voxel, and started from the truth the refit ends at 4.3
    assert abs(float(j.values[-1]) - 4.0) < 0.6, j.values


@pytest.mark.slow
def test_a_ball_joints_centre_moved_off_is_fitted_back():
    def turn(s):
        return about(torch.tensor([0.9 * s, 0.6 * math.sin(3 * s), 0.3 * s], dtype=torch.float64), POINT)

    labels, volumes, poses, sp, org = blocks(turn, frames=7)
    tree = kinematic_tree(poses, labels, sp, org, prefer={2: "ball"})
    j = tree.joints[0]
    assert j.type is JointType.BALL and float((j.point - POINT).norm()) < 0.1
    off = torch.tensor([1.5, -1.0, 1.0], dtype=torch.float64)
    bad = dataclasses.replace(j, point=j.point + off)
    fit = fit_articulated(dataclasses.replace(tree, joints=[bad]), volumes, one_hot(labels, 2), sp, org)
    assert fit.loss < 0.7 * fit.loss_start
    # 2.1 voxels off to within 0.9 (started from the truth, the refit moves 0.3 away)
    assert float((fit.tree.joints[0].point - POINT).norm()) < 0.9, fit.tree.joints[0].point


def test_the_refit_does_not_depend_on_where_the_grid_lies_in_the_world():
    labels, volumes, poses, axis, point, sp, org = hinged_blocks()
    tree = kinematic_tree(poses, labels, sp, org)
    bad = dataclasses.replace(tree, joints=[tilted(tree.joints[0], 15.0, 2.0)])
    near = fit_articulated(bad, volumes, one_hot(labels, 2), sp, org, iterations=30)
    o = torch.tensor([3.0e4, -2.0e4, 1.0e4], dtype=torch.float64)  # the same scene, the grid far from the origin
    shift = to_matrix(torch.eye(3, dtype=torch.float64), o)
    far_tree = dataclasses.replace(
        bad, joints=[dataclasses.replace(bad.joints[0], point=bad.joints[0].point + o)],
        root_poses=shift @ bad.root_poses @ torch.linalg.inv(shift),
    )  # fmt: skip
    far = fit_articulated(far_tree, volumes, one_hot(labels, 2), sp, org + o, iterations=30)
    assert (
        abs(far.loss - near.loss) < 1e-3 * near.loss and angle(far.tree.joints[0].axis, near.tree.joints[0].axis) < 0.05
    )
    assert float((far.tree.joints[0].point - o - near.tree.joints[0].point).norm()) < 0.02
    assert torch.allclose(torch.linalg.inv(shift) @ far.poses @ shift, near.poses, atol=1e-3)
    # the hinge point stays level with the given one along the axis
    j, given = near.tree.joints[0], bad.joints[0]
    assert abs(float((j.point - given.point) @ j.axis)) < 1e-6


def test_a_tree_that_is_not_a_tree_or_holds_nan_is_refused(arm):
    tree = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin)
    post = one_hot(arm.labels, 3)

    def call(t, **kw):
        return fit_articulated(t, arm.volumes, post, arm.spacing, arm.origin, **kw)

    with pytest.raises(InputError, match="list parents before children"):
        call(dataclasses.replace(tree, joints=tree.joints[::-1]))
    with pytest.raises(InputError, match="root must be one of its parts 1..3"):
        call(dataclasses.replace(tree, root=7))
    twice = [tree.joints[0], dataclasses.replace(tree.joints[1], child=tree.joints[0].child)]
    with pytest.raises(InputError, match="each part but the root ends one joint"):
        call(dataclasses.replace(tree, joints=twice))
    nan = dataclasses.replace(tree.joints[1], values=tree.joints[1].values * float("nan"))
    with pytest.raises(InputError, match="values must be finite"):
        call(dataclasses.replace(tree, joints=[tree.joints[0], nan]))
    ball = dataclasses.replace(tree.joints[1], type=JointType.BALL)  # angles where a ball joint holds vectors
    with pytest.raises(InputError, match=r"ball joint .* must hold values \(9, 3\)"):
        call(dataclasses.replace(tree, joints=[tree.joints[0], ball]))
    with pytest.raises(InputError, match="iterations must be a whole number"):
        call(tree, iterations=0)
    with pytest.raises(InputError, match="posterior holds NaN"):
        fit_articulated(tree, arm.volumes, post * float("nan"), arm.spacing, arm.origin)


def test_one_part_and_inference_mode(arm):
    labels = (arm.labels > 0).long()
    tree = kinematic_tree(arm.poses[:, :1], labels, arm.spacing, arm.origin)
    assert tree.joints == []
    with torch.inference_mode():  # a caller's inference mode does not reach the optimiser
        fit = fit_articulated(tree, arm.volumes, one_hot(labels, 1), arm.spacing, arm.origin, iterations=10)
    assert fit.poses.shape == (9, 1, 4, 4) and fit.loss <= fit.loss_start


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_on_cuda_as_on_the_cpu():
    labels, volumes, poses, axis, point, sp, org = hinged_blocks()
    tree = kinematic_tree(poses, labels, sp, org)
    bad = dataclasses.replace(tree, joints=[tilted(tree.joints[0], 15.0, 2.0)])
    cpu = fit_articulated(bad, volumes, one_hot(labels, 2), sp, org, iterations=30)
    gpu = fit_articulated(bad, volumes.cuda(), one_hot(labels, 2).cuda(), sp, org, iterations=30)
    assert gpu.poses.device.type == "cpu" and abs(gpu.loss - cpu.loss) < 1e-2 * cpu.loss
    assert angle(gpu.tree.joints[0].axis, cpu.tree.joints[0].axis) < 0.5


def test_volumes_other_than_the_fits_are_refused(arm):
    tree = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin)
    post = one_hot(arm.labels, 3)
    with pytest.raises(InputError, match="lie outside frame 0 of the volumes"):  # the frames in reverse order
        fit_articulated(tree, arm.volumes.flip(0), post, arm.spacing, arm.origin)
    with pytest.raises(InputError, match="lie outside frame 0"):  # the object moved along the grid
        fit_articulated(tree, arm.volumes.roll(5, dims=1), post, arm.spacing, arm.origin)
    with pytest.raises(InputError, match="negative values"):
        fit_articulated(tree, arm.volumes, post - 1, arm.spacing, arm.origin)


def test_joint_fields_are_checked_and_plain_types_taken(arm):
    tree = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin)
    post = one_hot(arm.labels, 3)
    j = tree.joints[1]
    for bad, match in (
        (dataclasses.replace(j, point=j.point[:2]), "point and axis must be 3 numbers"),
        (dataclasses.replace(j, type="twist"), "unknown type 'twist'"),
        (dataclasses.replace(j, child=2.0), "ends in part 2.0"),
        (dataclasses.replace(j, values=j.values[0]), r"must hold values \(9,\)"),
    ):
        with pytest.raises(InputError, match=match):
            fit_articulated(dataclasses.replace(tree, joints=[tree.joints[0], bad]), arm.volumes, post, arm.spacing,
                            arm.origin)  # fmt: skip
    plain = dataclasses.replace(tree, joints=[dataclasses.replace(k, type=k.type.value) for k in tree.joints])
    fit = fit_articulated(plain, arm.volumes, post, arm.spacing, arm.origin, iterations=np.int64(3))
    assert all(k.type is JointType.HINGE for k in fit.tree.joints)


@pytest.mark.slow
def test_a_root_motion_off_by_a_voxel_and_two_degrees_is_fitted_back():
    labels, volumes, poses, axis, point, sp, org = hinged_blocks()
    tree = kinematic_tree(poses, labels, sp, org)
    centre = torch.tensor([11.0, 11.0, 8.0], dtype=torch.float64)
    off = about(torch.tensor([0.0, math.radians(2.0), 0.0], dtype=torch.float64), centre)
    off[:3, 3] += torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    moved = tree.root_poses.clone()
    moved[1:] = off @ moved[1:]
    fit = fit_articulated(dataclasses.replace(tree, root_poses=moved), volumes, one_hot(labels, 2), sp, org)

    def gap(p):
        return float(
            ((p[1:, :3, :3] @ centre + p[1:, :3, 3]) - (poses[1:, 0, :3, :3] @ centre + poses[1:, 0, :3, 3]))
            .norm(dim=-1)
            .max()
        )

    assert gap(moved) > 0.99 and gap(fit.tree.root_poses) < 0.3, (gap(moved), gap(fit.tree.root_poses))


def test_an_axis_that_turns_past_a_right_angle_keeps_the_given_direction():
    from artiseg.kinematics.articulate import _all_poses, _Model

    labels, volumes, poses, axis, point, sp, org = hinged_blocks()
    tree = kinematic_tree(poses, labels, sp, org)
    model = _Model(tree, torch.zeros(3), 1.0, org, device=torch.device("cpu"))
    with torch.no_grad():  # the optimiser's axis flipped, with its angles: the same motion
        model.params[2]["axis"].neg_()
        model.params[2]["value"].neg_()
    flipped = KinematicTree(tree.root, model.joints(), model.root_poses())
    assert float(flipped.joints[0].axis @ tree.joints[0].axis) > 0.99
    assert float(flipped.joints[0].values[-1]) > 0.9  # the angles flipped back with it
    assert torch.allclose(_all_poses(flipped), poses, atol=1e-5)
