import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from artiseg.core.poses import (
    PoseField,
    apply_twist,
    identity_poses,
    interpolate_poses,
    neighbour_poses,
    reorthonormalize,
    rotation_from_axis_angle,
    transform_points,
)
from artiseg.core.warp import sample_points


def test_gradcheck_sample_points_float64():
    torch.manual_seed(0)
    vol = torch.rand(2, 6, 7, 8, dtype=torch.float64, requires_grad=True)
    spacing = torch.tensor([1.0, 0.5, 2.0], dtype=torch.float64)
    origin = torch.zeros(3, dtype=torch.float64)
    # interior points away from voxel faces (trilinear is not differentiable on the faces)
    pts = (torch.rand(2, 5, 3, dtype=torch.float64) * 3 + 1.23) * spacing
    pts.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v, p: sample_points(v, p, spacing, origin), (vol, pts))


def test_gradcheck_through_pose_twist():
    torch.manual_seed(1)
    vol = torch.rand(1, 8, 8, 8, dtype=torch.float64)
    spacing, origin = torch.ones(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    rot, trans = identity_poses(1, 1, like=torch.zeros(1, dtype=torch.float64))
    pts = torch.rand(1, 1, 6, 3, dtype=torch.float64) * 2 + 3.1
    pivot = torch.full((1, 1, 3), 4.0, dtype=torch.float64)

    def f(twist):
        r, t = apply_twist(rot, trans, twist, pivot)
        return sample_points(vol, transform_points(r, t, pts).reshape(1, -1, 3), spacing, origin)

    twist = (torch.rand(1, 1, 6, dtype=torch.float64) * 0.02).requires_grad_(True)
    assert torch.autograd.gradcheck(f, (twist,))


def test_rotation_from_axis_angle_is_kornias_rotation():
    torch.manual_seed(4)
    axes = torch.nn.functional.normalize(torch.randn(40, 3, dtype=torch.float64), dim=-1)
    # both branches and the switch between them (theta^2 = 1e-6), up to half a turn and past it
    angles = torch.tensor([0.0, 1e-7, 1e-4, 9.99e-4, 1.001e-3, 0.01, 0.3, 1.0, 2.5, 3.14159, 4.0]).double()
    vectors = (axes[:, None] * angles[None, :, None]).reshape(-1, 3)
    want = axis_angle_to_rotation_matrix(vectors)
    assert float((rotation_from_axis_angle(vectors) - want).abs().max()) < 1e-14  # float64: the same to rounding
    # float32: within a few eps of the exact rotation (its entries are at most 1)
    assert float((rotation_from_axis_angle(vectors.float()).double() - want).abs().max()) < 8 * 2.0**-23
    assert rotation_from_axis_angle(torch.zeros(2, 5, 3)).shape == (2, 5, 3, 3)


def test_rotation_from_axis_angle_differentiates_at_zero_like_kornia():
    for at in (torch.zeros(1, 3, dtype=torch.float64), torch.full((1, 3), 0.2, dtype=torch.float64)):
        ours = torch.autograd.functional.jacobian(rotation_from_axis_angle, at)
        theirs = torch.autograd.functional.jacobian(axis_angle_to_rotation_matrix, at)
        assert torch.isfinite(ours).all()
        assert torch.allclose(ours, theirs, atol=1e-12)


def test_apply_twist_rotates_about_pivot():
    rot, trans = identity_poses(1, 1, like=torch.zeros(1, dtype=torch.float64))
    pivot = torch.tensor([[[1.0, 2.0, 3.0]]], dtype=torch.float64)
    twist = torch.tensor([[[0.0, 0.0, torch.pi / 2, 0.0, 0.0, 0.0]]], dtype=torch.float64)
    r, t = apply_twist(rot, trans, twist, pivot)
    assert torch.allclose(transform_points(r, t, pivot[:, :, None])[0, 0, 0], pivot[0, 0])
    p = pivot + torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    q = transform_points(r, t, p[:, :, None])[0, 0, 0]
    assert torch.allclose(q, pivot[0, 0] + torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-12)


def test_reorthonormalize_squares_the_drift_of_composed_float32_updates():
    # 3000 small float32 updates composed as the M-step composes them drift ~1.6e-5 off orthonormal (4e-4 for the
    # 64^3 arm's hand over a whole fit); one step brings that to float32 rounding, and exact rotations stay put
    g = torch.Generator().manual_seed(0)
    rot, trans = identity_poses(1, 4, like=torch.zeros(1))
    pivot = torch.zeros(1, 4, 3)
    step = torch.tensor([1e-3] * 3 + [1e-2] * 3)
    for _ in range(3000):
        rot, trans = apply_twist(rot, trans, torch.randn(1, 4, 6, generator=g) * step, pivot)

    def error(r):
        return float((r.transpose(-1, -2) @ r - torch.eye(3)).abs().max())

    assert error(rot) > 5e-6  # the drift is real
    fixed = reorthonormalize(rot)
    assert fixed.dtype == torch.float32 and error(fixed) < 5e-7
    assert torch.allclose(fixed, rot, atol=1e-4)  # a correction, not a different rotation
    exact = axis_angle_to_rotation_matrix(torch.randn(5, 3, dtype=torch.float64, generator=g))
    assert torch.allclose(reorthonormalize(exact), exact, atol=1e-14)


def test_interpolate_poses_hits_known_frames_and_halfway():
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    r_end = axis_angle_to_rotation_matrix(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))
    rot = torch.stack([torch.eye(3, dtype=torch.float64)[None], r_end])
    trans = torch.tensor([[[0.0, 0.0, 0.0]], [[2.0, 0.0, 0.0]]], dtype=torch.float64)
    r, t = interpolate_poses(torch.tensor([0, 4]), rot, trans, 5)
    assert torch.allclose(r[4], r_end) and torch.allclose(t[2, 0], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    half = axis_angle_to_rotation_matrix(torch.tensor([[0.0, 0.0, 0.5]], dtype=torch.float64))
    assert torch.allclose(r[2, 0], half[0])


def test_pose_field_owns_parameters_and_starts_at_base():
    rot, trans = identity_poses(3, 2, like=torch.zeros(1))
    field = PoseField(rot, trans, torch.zeros(3, 2, 3), scale=5.0)
    assert [n for n, _ in field.named_parameters()] == ["twist"]
    r, t = field()
    assert torch.allclose(r, rot) and torch.allclose(t, trans)
    (r.sum() + t.sum()).backward()
    assert field.twist.grad is not None and field.twist.grad.shape == (3, 2, 6)


def _rot(vec):
    return axis_angle_to_rotation_matrix(torch.tensor([vec], dtype=torch.float64))[0]


def test_apply_twist_composes_on_the_left_of_a_non_identity_pose():
    # pins the left update about the pivot: new(x) = exp(omega) (old(x) - c) + c + v, old(x) = R x + t
    rot = _rot([0.4, -0.3, 0.9])[None, None]
    trans = torch.tensor([[[1.0, -2.0, 0.5]]], dtype=torch.float64)
    pivot = torch.tensor([[[0.5, 1.5, -1.0]]], dtype=torch.float64)
    twist = torch.tensor([[[0.7, 0.2, -0.5, 0.3, -0.1, 0.4]]], dtype=torch.float64)
    r, t = apply_twist(rot, trans, twist, pivot)
    x = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [-2.0, 0.5, 1.0]]], dtype=torch.float64)[None]  # (1, 1, 3, 3)
    old = transform_points(rot, trans, x)
    expected = (old - pivot[..., None, :]) @ _rot([0.7, 0.2, -0.5]).T + pivot[..., None, :] + twist[..., None, 3:]
    torch.testing.assert_close(transform_points(r, t, x), expected, atol=1e-12, rtol=0)


def test_interpolate_poses_from_a_non_identity_start():
    # pins the geodesic in world axes: rot(w) = exp(w log(r1 r0^T)) r0 (relative rotation on the left of r0)
    r0 = _rot([0.8, 0.0, 0.0])
    r1 = _rot([0.0, 0.9, 0.0]) @ r0
    rot = torch.stack([r0[None], r1[None]])
    trans = torch.zeros(2, 1, 3, dtype=torch.float64)
    r, _ = interpolate_poses(torch.tensor([0, 2]), rot, trans, 3)
    torch.testing.assert_close(r[0, 0], r0, atol=1e-12, rtol=0)
    torch.testing.assert_close(r[2, 0], r1, atol=1e-9, rtol=0)
    torch.testing.assert_close(r[1, 0], _rot([0.0, 0.45, 0.0]) @ r0, atol=1e-9, rtol=0)


def test_interpolate_poses_about_a_centre_keeps_it_on_its_line():
    # a part 10 units from the origin turns by 120 degrees about its own centroid while the centroid moves by
    # (0, 0, 2): about the centroid the interpolation keeps it on that line; about the origin the centroid strays
    c = torch.tensor([[10.0, 0.0, 0.0]], dtype=torch.float64)
    r1 = _rot([0.0, 0.0, 2 * torch.pi / 3])
    rot = torch.stack([torch.eye(3, dtype=torch.float64)[None], r1[None]])
    trans = torch.stack([torch.zeros(1, 3, dtype=torch.float64), (c[0] - r1 @ c[0] + torch.tensor([0.0, 0, 2]))[None]])
    r, t = interpolate_poses(torch.tensor([0, 4]), rot, trans, 5, centre=c)
    moved = transform_points(r[:, 0], t[:, 0], c)  # (5, 1, 3)
    line = c + torch.linspace(0, 2, 5, dtype=torch.float64)[:, None, None] * torch.tensor([0.0, 0, 1])
    torch.testing.assert_close(moved, line, atol=1e-9, rtol=0)
    r0, t0 = interpolate_poses(torch.tensor([0, 4]), rot, trans, 5)
    torch.testing.assert_close(r0, r, atol=1e-12, rtol=0)  # the same rotations
    assert float((transform_points(r0[2, 0], t0[2, 0], c) - line[2]).norm()) > 4.0  # half-way, far off its line
    torch.testing.assert_close(t[4], trans[1], atol=1e-9, rtol=0)  # the known frames are kept


def test_neighbour_poses_are_the_known_frames_on_either_side():
    known = torch.tensor([0, 3, 5])
    rot = torch.eye(3, dtype=torch.float64).expand(3, 1, 3, 3).clone()
    trans = torch.tensor([[[0.0, 0, 0]], [[3.0, 0, 0]], [[5.0, 0, 0]]], dtype=torch.float64)
    r, t = neighbour_poses(known, rot, trans, 6)
    assert r.shape == (2, 6, 1, 3, 3) and t.shape == (2, 6, 1, 3)
    assert t[0, :, 0, 0].tolist() == [0, 0, 0, 3, 3, 5]  # at or before
    assert t[1, :, 0, 0].tolist() == [0, 3, 3, 3, 5, 5]  # at or after


def test_move_labels_moves_by_frame_from_ref():
    # pins move_labels' poses as frame_from_ref: a label voxel at x_0 lands at R x_0 + t in the moved labelling
    from artiseg.core.grid import world_from_voxel
    from artiseg.core.poses import to_matrix
    from artiseg.core.warp import move_labels

    spacing = torch.tensor([1.0, 1.0, 2.0], dtype=torch.float64)
    origin = torch.tensor([3.0, -2.0, 1.0], dtype=torch.float64)
    labels = torch.zeros(12, 12, 12, dtype=torch.long)
    labels[6, 6, 5] = labels[7, 6, 5] = 1  # an L of three voxels, no symmetry the poses below could hide in
    labels[6, 7, 5] = 1
    eye = torch.eye(3, dtype=torch.float64)
    shift = to_matrix(eye, torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64))[None]  # +2 voxels along axis 0
    moved = move_labels(labels, shift, spacing, origin)
    assert sorted(map(tuple, torch.nonzero(moved).tolist())) == [(8, 6, 5), (8, 7, 5), (9, 6, 5)]
    # 90 degrees about world axis 2 through voxel (6, 6, 5): (a, b, c) -> (-b, a, c) relative to that centre
    turn = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    centre = world_from_voxel(torch.tensor([6.0, 6.0, 5.0], dtype=torch.float64), spacing, origin)
    moved = move_labels(labels, to_matrix(turn, centre - turn @ centre)[None], spacing, origin)
    assert sorted(map(tuple, torch.nonzero(moved).tolist())) == [(5, 6, 5), (6, 6, 5), (6, 7, 5)]


def test_move_labels_samples_only_each_parts_reach_and_equals_the_whole_grid_warp():
    # move_labels samples a box per part; the whole-grid warp of each part's mask gives the same labels
    from artiseg.core.poses import to_matrix
    from artiseg.core.warp import move_labels, warp_volume

    torch.manual_seed(1)
    spacing = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    origin = torch.tensor([10.0, -5.0, 3.0], dtype=torch.float64)
    labels = torch.zeros(20, 18, 16, dtype=torch.long)
    labels[3:9, 4:10, 5:8] = 1
    labels[9:15, 6:9, 4:11] = 2
    labels[12:17, 10:15, 9:12] = 3
    centre = origin + spacing * torch.tensor([10.0, 9.0, 8.0], dtype=torch.float64)
    for k in range(4):
        rot = axis_angle_to_rotation_matrix(0.8 * torch.randn(3, 3, dtype=torch.float64))
        trans = centre - (rot @ centre[:, None])[..., 0] + torch.randn(3, 3, dtype=torch.float64)
        if k == 3:
            trans[2, 0] += 4.0  # part 3 moved 8 voxels along axis 0: partly off the grid
        poses = to_matrix(rot, trans)  # (3, 4, 4)
        want = torch.zeros_like(labels)
        inv = torch.linalg.inv(poses)
        for i in range(3):
            mask = (labels == i + 1).double()[None]
            want[warp_volume(mask, inv[i : i + 1, :3, :3], inv[i : i + 1, :3, 3], spacing, origin)[0] > 0.5] = i + 1
        got = move_labels(labels, poses, spacing, origin)
        assert torch.equal(got, want) and int((got > 0).sum()) > 0


def test_sample_points_past_the_grid_read_the_border_voxel():
    # points beyond the last voxel read its value (outside the object, -band), not 0 (which is the surface)
    field = torch.arange(4 * 5 * 6, dtype=torch.float64).reshape(1, 4, 5, 6) - 200.0
    spacing, origin = torch.ones(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    points = torch.tensor([[[5.0, 2.0, 3.0], [3.0, -2.0, 3.0], [1.0, 2.0, 7.5]]], dtype=torch.float64)
    got = sample_points(field, points, spacing, origin)[0]
    want = torch.stack([field[0, 3, 2, 3], field[0, 3, 0, 3], field[0, 1, 2, 5]])
    assert torch.allclose(got, want)
