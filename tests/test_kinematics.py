"""Joint models recovered from known relative motions; forward kinematics reproduces the arm's poses."""

import math

import numpy as np
import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from artiseg.core.poses import to_matrix
from artiseg.errors import InputError
from artiseg.kinematics import JointType, contacts, fit_joint, kinematic_tree, pose_parts, repose
from artiseg.scenes.arm import _AXES, _JOINTS, make_arm

T = 12
SPACING = torch.ones(3, dtype=torch.float64)
ORIGIN = torch.zeros(3, dtype=torch.float64)


def two_blocks():
    labels = torch.zeros(12, 12, 20, dtype=torch.long)
    labels[3:9, 3:9, 2:10] = 1
    labels[4:8, 4:8, 10:17] = 2
    return labels


def about(rot, point):
    return to_matrix(rot, point - rot @ point)


def poses_with_child(child_motion):
    poses = torch.eye(4, dtype=torch.float64).expand(T, 2, 4, 4).clone()
    base = about(
        axis_angle_to_rotation_matrix(torch.tensor([[0.0, 0.0, 0.3]], dtype=torch.float64))[0],
        torch.zeros(3, dtype=torch.float64),
    )
    for t in range(T):
        poses[t, 0] = base if t else torch.eye(4, dtype=torch.float64)
        poses[t, 1] = poses[t, 0] @ child_motion(t)
    return poses


def test_a_hinge_that_wobbles_stays_a_hinge_and_its_fit_is_refined():
    # a hinge plus a small wobble about other axes: the ball fits a little better, by less than the tolerance, so
    # the simpler hinge is chosen
    axis = torch.tensor([0.3, 1.0, 0.2], dtype=torch.float64)
    axis = axis / axis.norm()
    point = torch.tensor([6.0, 6.0, 10.0], dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    wobble = [0.004 * torch.randn(1, 3, generator=g, dtype=torch.float64) for _ in range(T)]
    poses = poses_with_child(
        lambda t: about(axis_angle_to_rotation_matrix(axis[None] * 0.08 * t + wobble[t])[0], point)
    )
    j = fit_joint(poses, two_blocks(), 1, 2, SPACING, ORIGIN)
    assert j.residuals["ball"] < j.residuals["hinge"] < j.residuals["ball"] + 0.5
    assert j.type is JointType.HINGE and math.degrees(math.acos(min(1.0, abs(float(j.axis @ axis))))) < 1.0


def test_the_hinge_is_refined_by_least_squares_on_the_childs_points(monkeypatch):
    # the child's translations jitter by 0.08 voxel: the closed form (the axis from the rotations, the point from
    # the translations) is not the hinge that fits the child's points best, and the refinement lowers the residual
    import artiseg.kinematics.joints as kin

    axis = torch.tensor([0.3, 1.0, 0.2], dtype=torch.float64)
    axis = axis / axis.norm()
    point = torch.tensor([6.0, 6.0, 10.0], dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    jitter = [0.08 * torch.randn(3, generator=g, dtype=torch.float64) for _ in range(T)]

    def child(t):
        m = about(axis_angle_to_rotation_matrix((axis * 0.08 * t)[None])[0], point).clone()
        m[:3, 3] += jitter[t]
        return m

    poses = poses_with_child(child)
    refined = fit_joint(poses, two_blocks(), 1, 2, SPACING, ORIGIN, prefer="hinge")
    monkeypatch.setattr(kin, "_refine_hinge", lambda moved, pts, axis, point, theta, centre: (axis, point, theta))
    closed = fit_joint(poses, two_blocks(), 1, 2, SPACING, ORIGIN, prefer="hinge")
    assert refined.residuals["hinge"] < 0.97 * closed.residuals["hinge"]  # 0.94 here, 0.82-0.94 over 8 jitters
    assert math.degrees(math.acos(min(1.0, abs(float(refined.axis @ axis))))) < 2.0


def test_contacts():
    c = contacts(two_blocks())
    assert list(c) == [(1, 2)] and c[(1, 2)] > 0


def test_hinge_is_found_with_its_axis_and_point():
    axis = torch.tensor([0.3, 1.0, 0.2], dtype=torch.float64)
    axis = axis / axis.norm()
    point = torch.tensor([6.0, 6.0, 10.0], dtype=torch.float64)
    poses = poses_with_child(lambda t: about(axis_angle_to_rotation_matrix((axis * 0.08 * t)[None])[0], point))
    j = fit_joint(poses, two_blocks(), 1, 2, SPACING, ORIGIN)
    assert j.type is JointType.HINGE
    assert math.degrees(math.acos(min(1.0, float(j.axis @ axis)))) < 0.1
    off = j.point - point
    assert float((off - (off @ axis) * axis).norm()) < 1e-6  # on the true axis
    assert torch.allclose(j.values, 0.08 * torch.arange(T, dtype=torch.float64), atol=1e-9)
    assert j.residuals["hinge"] < 1e-6 and j.residuals["rigid"] > 1.0


def test_a_hinge_turning_past_half_a_circle_counts_on_instead_of_wrapping():
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    point = torch.tensor([6.0, 6.0, 10.0], dtype=torch.float64)
    step = math.radians(270) / (T - 1)  # 0 -> 270 degrees: axis-angle alone jumps from +pi to -pi on the way
    poses = poses_with_child(lambda t: about(axis_angle_to_rotation_matrix((axis * step * t)[None])[0], point))
    j = fit_joint(poses, two_blocks(), 1, 2, SPACING, ORIGIN)
    assert j.type is JointType.HINGE
    sign = float(j.axis @ axis)
    assert torch.allclose(sign * j.values, step * torch.arange(T, dtype=torch.float64), atol=1e-6)


def test_slider_rigid_and_ball():
    d = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    slider = poses_with_child(lambda t: to_matrix(eye, 0.3 * t * d))
    assert fit_joint(slider, two_blocks(), 1, 2, SPACING, ORIGIN).type is JointType.SLIDER
    rigid = poses_with_child(lambda t: torch.eye(4, dtype=torch.float64))
    assert fit_joint(rigid, two_blocks(), 1, 2, SPACING, ORIGIN).type is JointType.RIGID
    centre = torch.tensor([6.0, 6.0, 10.0], dtype=torch.float64)
    ball = poses_with_child(
        lambda t: about(
            axis_angle_to_rotation_matrix(
                torch.tensor([[0.3 * math.sin(t), 0.3 * math.cos(t) - 0.3, 0.05 * t]], dtype=torch.float64)
            )[0],
            centre,
        )
    )
    j = fit_joint(ball, two_blocks(), 1, 2, SPACING, ORIGIN)
    assert j.type is JointType.BALL and float((j.point - centre).norm()) < 1e-4


def test_a_ball_forced_on_a_hinge_takes_the_axis_point_nearest_the_contact():
    # a hinge fixes a line, not a point: the ball's least squares leave the point free along the axis, and the
    # fit takes the one nearest the parts' contact (about (5.5, 5.5, 9.5) voxels from the grid's origin), not
    # the one nearest the world's origin, here 60 voxels away
    origin = torch.tensor([50.0, -40.0, 30.0], dtype=torch.float64)
    axis = torch.tensor([0.3, 1.0, 0.2], dtype=torch.float64)
    axis = axis / axis.norm()
    point = origin + torch.tensor([6.0, 6.0, 10.0], dtype=torch.float64)
    poses = poses_with_child(lambda t: about(axis_angle_to_rotation_matrix((axis * 0.08 * t)[None])[0], point))
    j = fit_joint(poses, two_blocks(), 1, 2, SPACING, origin, prefer="ball")
    assert j.type is JointType.BALL and j.residuals["ball"] < 1e-6
    off = j.point - point
    assert float((off - (off @ axis) * axis).norm()) < 1e-4  # on the axis
    contact = origin + torch.tensor([5.5, 5.5, 9.5], dtype=torch.float64)
    nearest = point + ((contact - point) @ axis) * axis
    assert float((j.point - nearest).norm()) < 0.5


def test_a_slide_with_a_wobble_is_a_slider():
    # A 5-voxel slide with a 0.2 degree wobble: slider and hinge have one degree of freedom each, and the one that
    # fits better wins (a hinge about a far axis mimics a slide, but less well).
    def slide(t):
        wobble = axis_angle_to_rotation_matrix(torch.tensor([[0.0, math.radians(0.2) * math.sin(t), 0.0]]))[0]
        return to_matrix(wobble.double(), torch.tensor([0.0, 0.0, 5.0 * t / (T - 1)], dtype=torch.float64))

    j = fit_joint(poses_with_child(slide), two_blocks(), 1, 2, SPACING, ORIGIN)
    assert j.type is JointType.SLIDER, j.residuals
    assert j.residuals["slider"] < 0.1 and j.residuals["slider"] < j.residuals["hinge"]
    assert abs(float(j.axis[2])) > 0.999 and float(j.values[-1]) == pytest.approx(5.0, abs=0.05)
    assert j.residuals["slider"] <= j.residuals["rigid"]  # the slider fit is least squares
    # anisotropic voxels: residuals are in voxels of the smallest spacing, the slider still the least-squares one
    aniso = fit_joint(poses_with_child(slide), two_blocks(), 1, 2, torch.tensor([1.0, 1.0, 4.0]), ORIGIN)
    assert aniso.type is JointType.SLIDER and aniso.residuals["slider"] <= aniso.residuals["rigid"]


def test_a_pair_that_no_joint_model_fits_is_flagged(caplog):
    # The child turns about a point that wanders 3 voxels a frame: no rigid, slider, hinge or ball joint holds.
    def wander(t):
        rot = axis_angle_to_rotation_matrix(torch.tensor([[0.1 * t, 0.05 * t * (-1) ** t, 0.0]]))[0].double()
        return about(rot, torch.tensor([6.0, 6.0, 10.0 + 3.0 * (t % 3)], dtype=torch.float64))

    with caplog.at_level("WARNING", logger="artiseg"):
        tree = kinematic_tree(poses_with_child(wander), two_blocks(), SPACING, ORIGIN)
    assert min(tree.joints[0].residuals.values()) > 1.0
    assert any("no joint model fits within 1.00 voxel" in r.getMessage() for r in caplog.records)
    caplog.clear()
    still = poses_with_child(lambda t: torch.eye(4, dtype=torch.float64))
    with caplog.at_level("WARNING", logger="artiseg"):
        kinematic_tree(still, two_blocks(), SPACING, ORIGIN)
    assert [r.getMessage() for r in caplog.records] == [  # a clean rigid pair: the parts are probably one
        "joint 1-2 is rigid (residual 0.00 voxel): the two parts move as one and are probably one part; fit with one "
        "part fewer"
    ]
    caplog.clear()
    with caplog.at_level("WARNING", logger="artiseg"):
        kinematic_tree(still, two_blocks(), SPACING, ORIGIN, prefer={2: "rigid"})
    assert not caplog.records  # asked for: no warning


def test_a_part_without_voxels_is_an_error():
    labels = two_blocks()
    labels[labels == 2] = 1
    with pytest.raises(InputError, match="part 2 has no voxels"):
        fit_joint(poses_with_child(lambda t: torch.eye(4, dtype=torch.float64)), labels, 1, 2, SPACING, ORIGIN)


def test_a_tolerance_may_be_any_real_scalar():
    poses = poses_with_child(lambda t: torch.eye(4, dtype=torch.float64))
    for tol in (torch.tensor(0.5), np.float32(0.5), 1):
        assert fit_joint(poses, two_blocks(), 1, 2, SPACING, ORIGIN, tolerance=tol).type is JointType.RIGID


@pytest.mark.parametrize("tolerance", [-1.0, float("nan"), float("inf"), True, "0.5"])
def test_a_bad_tolerance_is_an_error(tolerance):
    poses = poses_with_child(lambda t: torch.eye(4, dtype=torch.float64))
    with pytest.raises(InputError, match="tolerance"):
        fit_joint(poses, two_blocks(), 1, 2, SPACING, ORIGIN, tolerance=tolerance)
    with pytest.raises(InputError, match="tolerance"):
        kinematic_tree(poses, two_blocks(), SPACING, ORIGIN, tolerance=tolerance)


def test_arm_tree_joints_and_forward_kinematics():
    arm = make_arm(frames=T, grid=32)
    tree = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin)
    assert tree.root == 1 and [(j.parent, j.child) for j in tree.joints] == [(1, 2), (2, 3)]
    scale = 32 / 64
    for joint, true_point, true_axis in zip(tree.joints, _JOINTS[1:], _AXES[1:], strict=True):
        assert joint.type is JointType.HINGE
        a = torch.tensor(true_axis, dtype=torch.float64)
        a = a / a.norm()
        assert math.degrees(math.acos(min(1.0, float((joint.axis @ a).abs())))) < 0.5
        off = joint.point - torch.tensor(true_point, dtype=torch.float64) * scale
        assert float((off - (off @ a) * a).norm()) < 0.05
    for t in (0, T // 2, T - 1):
        posed = pose_parts(tree, {j.child: j.values[t] for j in tree.joints}, tree.root_poses[t])
        assert torch.allclose(posed, arm.poses[t], atol=1e-6)


def test_repose_moves_the_volume_and_the_meshes_like_the_observed_poses():
    from artiseg.core.warp import move_labels
    from artiseg.export.meshes import part_meshes

    arm = make_arm(frames=T, grid=32)
    tree = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin)
    onehot = torch.nn.functional.one_hot(arm.labels, 4).permute(3, 0, 1, 2).float()
    meshes = part_meshes(onehot, arm.spacing, arm.origin)
    t = T - 1
    posed = repose(tree, {j.child: j.values[t] for j in tree.joints}, arm.labels, arm.spacing, arm.origin,
                   meshes=meshes, root_pose=tree.root_poses[t])  # fmt: skip
    assert torch.equal(posed.labels, move_labels(arm.labels, arm.poses[t], arm.spacing, arm.origin))
    assert 0 < int((posed.labels != arm.labels).sum())  # the last frame is bent: the volume moved
    for i, mesh in enumerate(posed.meshes):
        want = meshes[i].vertices @ arm.poses[t, i, :3, :3].numpy().T + arm.poses[t, i, :3, 3].numpy()
        assert np.allclose(mesh.vertices, want, atol=1e-5)
    assert not np.allclose(meshes[2].vertices, posed.meshes[2].vertices)  # the input meshes are left alone
    with pytest.raises(InputError, match="one mesh"):
        repose(tree, {}, arm.labels, arm.spacing, arm.origin, meshes=meshes[:2])
    with pytest.raises(InputError, match="labelling of 0..3"):
        repose(tree, {}, arm.labels + 1, arm.spacing, arm.origin)


def test_a_part_that_touches_nothing_is_joined_to_its_nearest(caplog):
    # Three blocks in a row with a one-voxel gap between the second and third: the tree still spans them.
    labels = torch.zeros(8, 8, 16, dtype=torch.long)
    labels[2:6, 2:6, 1:5] = 1
    labels[2:6, 2:6, 5:9] = 2
    labels[2:6, 2:6, 10:14] = 3
    poses = torch.eye(4, dtype=torch.float64).expand(5, 3, 4, 4).clone()
    poses[:, 2, 0, 3] = torch.linspace(0, 2, 5)  # part 3 slides
    tree = kinematic_tree(poses, labels, torch.ones(3), torch.zeros(3))
    edges = sorted((j.parent, j.child) for j in tree.joints)
    assert len(edges) == 2 and (2, 3) in [tuple(sorted(e)) for e in edges]
    assert any(
        "touches none of parts" in r.getMessage() and "2.0 voxel apart" in r.getMessage() for r in caplog.records
    )


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_tree_of_tensors_on_the_fit_device():
    # A fit's tensors stay on its device and the tree must take them (it once failed on CUDA tensors).
    arm = make_arm(frames=T, grid=32)
    cpu = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin)
    dev = torch.device("cuda")
    on = kinematic_tree(arm.poses.to(dev), arm.labels.to(dev), arm.spacing.to(dev), arm.origin.to(dev))
    assert [(j.parent, j.child, j.type) for j in on.joints] == [(j.parent, j.child, j.type) for j in cpu.joints]
    assert all(torch.allclose(a.axis, b.axis) for a, b in zip(on.joints, cpu.joints, strict=True))


def test_forward_kinematics_refuses_values_it_cannot_use():
    arm = make_arm(frames=T, grid=32)
    tree = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin)
    with pytest.raises(InputError, match=r"part\(s\) \[7\], which end no joint"):
        pose_parts(tree, {7: 0.5})
    with pytest.raises(InputError, match="hinge joint of part 2 takes one number, got shape \\(3,\\)"):
        pose_parts(tree, {2: [0.1, 0.2, 0.3]})
    with pytest.raises(InputError, match="must be finite"):
        pose_parts(tree, {3: float("nan")})


def test_a_tree_refuses_labels_of_more_parts_than_the_poses():
    arm = make_arm(frames=T, grid=32)
    with pytest.raises(InputError, match="labels hold part 3 but the poses only 2 parts"):
        kinematic_tree(arm.poses[:, :2], arm.labels, arm.spacing, arm.origin)


def test_one_frame_says_there_is_no_motion_instead_of_calling_each_joint_rigid(caplog):
    arm = make_arm(frames=T, grid=32)
    with caplog.at_level("WARNING", logger="artiseg"):
        tree = kinematic_tree(arm.poses[:1], arm.labels, arm.spacing, arm.origin)
    messages = [r.getMessage() for r in caplog.records]
    assert all(j.type is JointType.RIGID for j in tree.joints)
    assert messages == ["one frame: there is no motion to tell the joints by, so every joint not forced is rigid"]


def test_a_finger_hangs_from_the_hand_not_from_the_finger_it_touches_more():
    # A hand (part 1) and two fingers that slide apart (parts 2 and 3, a mimic pair): finger 3 touches finger 2
    # over a wider face than it touches the hand. Both fingers share a small wobble (a fit's pose noise), so the
    # finger-to-finger slider fits exactly and the hand-to-finger one nearly, but finger 3 moves half as much
    # relative to the hand: the hand is its parent.
    labels = torch.zeros(12, 16, 12, dtype=torch.long)
    labels[2:10, 2:14, 1:4] = 1  # the palm
    labels[3:9, 4:8, 4:10] = 2  # finger 2
    labels[3:9, 8:12, 4:10] = 3  # finger 3, against finger 2 over a 6 x 6 face, the palm over 6 x 4
    assert contacts(labels)[(2, 3)] > contacts(labels)[(1, 3)]
    poses = torch.eye(4, dtype=torch.float64).expand(T, 3, 4, 4).clone()
    s = torch.linspace(0, 1.5, T, dtype=torch.float64)
    wobble = axis_angle_to_rotation_matrix(0.01 * torch.sin(torch.arange(T, dtype=torch.float64))[:, None]
                                           * torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))  # fmt: skip
    centre = torch.tensor([6.0, 8.0, 3.0], dtype=torch.float64)
    for t in range(T):
        w = about(wobble[t], centre)
        for part, sign in ((1, -1.0), (2, 1.0)):
            slide = torch.eye(4, dtype=torch.float64)
            slide[1, 3] = sign * s[t]
            poses[t, part] = w @ slide
    assert fit_joint(poses, labels, 2, 3, SPACING, ORIGIN).residuals["slider"] < 1e-9
    assert 1e-3 < fit_joint(poses, labels, 1, 3, SPACING, ORIGIN).residuals["slider"] < 0.05  # fit alike
    tree = kinematic_tree(poses, labels, SPACING, ORIGIN, root=1)
    assert sorted((j.parent, j.child, j.type) for j in tree.joints) == [
        (1, 2, JointType.SLIDER), (1, 3, JointType.SLIDER),
    ]  # fmt: skip


def test_poses_with_nan_or_not_rigid_are_refused():
    good = poses_with_child(lambda t: torch.eye(4, dtype=torch.float64))
    poses = good.clone()
    poses[3, 1, 0, 0] = float("nan")
    with pytest.raises(InputError, match="NaN or infinite"):
        kinematic_tree(poses, two_blocks(), SPACING, ORIGIN)
    with pytest.raises(InputError, match="NaN or infinite"):
        fit_joint(poses, two_blocks(), 1, 2, SPACING, ORIGIN)
    poses[3, 1, 0, 0] = 1.1  # a scaled child: no joint model holds for it
    with pytest.raises(InputError, match=r"poses\[3, 1\] is not a rigid motion: its 3x3 block is not a rotation"):
        kinematic_tree(poses, two_blocks(), SPACING, ORIGIN)
    poses = good.clone()
    poses[3, 1, 3, 0] = 0.5
    with pytest.raises(InputError, match=r"poses\[3, 1\] is not a rigid motion: its last row is not"):
        fit_joint(poses, two_blocks(), 1, 2, SPACING, ORIGIN)


def test_of_two_parents_alike_in_fit_and_motion_the_wider_contact_wins():
    # Part 3 slides against parts 1 and 2, which do not move: the same joint to either, with the same relative
    # motion. It touches part 1 over a 6 x 6 face and part 2 over 6 x 2: part 1 is its parent.
    labels = torch.zeros(12, 16, 14, dtype=torch.long)
    labels[3:9, 2:8, 1:4] = 1
    labels[3:9, 8:10, 1:4] = 2
    labels[3:9, 2:10, 4:8] = 3  # over part 1 (y 2..7) and part 2 (y 8..9)
    assert contacts(labels)[(1, 3)] > contacts(labels)[(2, 3)]
    poses = torch.eye(4, dtype=torch.float64).expand(T, 3, 4, 4).clone()
    poses[:, 2, 0, 3] = torch.linspace(0, 2, T, dtype=torch.float64)
    tree = kinematic_tree(poses, labels, SPACING, ORIGIN, root=1)
    assert tree.parent_of(3) == 1 and tree.parent_of(2) == 1
