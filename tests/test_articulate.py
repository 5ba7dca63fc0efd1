"""The kinematic model refitted to the volumes: a tilted axis and a shifted point come back to the truth."""

import dataclasses
import math

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from artiseg.articulate import fit_articulated
from artiseg.errors import InputError
from artiseg.grid import voxel_centres
from artiseg.kinematics import JointType, kinematic_tree, pose_parts
from artiseg.poses import to_matrix
from artiseg.synthetic import make_arm
from artiseg.warp import move_labels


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


def hinged_blocks(frames=6):
    """A box (part 1) that turns and shifts a little, and a box (part 2) hinged to it about a skew axis, 57 degrees
    at the end: labels, occupancy volumes ``(T, 24, 24, 28)`` (the frame-0 labels moved onto the grid), poses,
    the true axis and a point on it."""
    sp, org = torch.ones(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    labels = torch.zeros(24, 24, 28, dtype=torch.long)
    labels[6:16, 7:17, 2:12] = 1
    labels[8:14, 9:13, 12:24] = 2
    axis = torch.tensor([0.9, 0.3, 0.1], dtype=torch.float64)
    axis = axis / axis.norm()
    point = torch.tensor([11.0, 11.0, 12.0], dtype=torch.float64)
    poses = torch.eye(4, dtype=torch.float64).expand(frames, 2, 4, 4).clone()
    centre = torch.tensor([11.0, 11.0, 8.0], dtype=torch.float64)
    for t in range(1, frames):
        s = t / (frames - 1)
        base = axis_angle_to_rotation_matrix(torch.tensor([[0.0, 0.0, 0.15 * s]], dtype=torch.float64))[0]
        poses[t, 0] = to_matrix(base, centre - base @ centre + torch.tensor([0.5 * s, 0.0, 0.0], dtype=torch.float64))
        rot = axis_angle_to_rotation_matrix((s * axis)[None])[0]
        poses[t, 1] = poses[t, 0] @ to_matrix(rot, point - rot @ point)
    volumes = torch.stack([move_labels(labels, poses[t], sp, org) > 0 for t in range(frames)])
    return labels, volumes, poses, axis, point, sp, org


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
    with pytest.raises(InputError, match=r"of \[9\] frames but the volumes have 5"):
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
