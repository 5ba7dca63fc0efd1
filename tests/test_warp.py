import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from artiseg.poses import (
    PoseField,
    apply_twist,
    identity_poses,
    interpolate_poses,
    reorthonormalize,
    transform_points,
)
from artiseg.warp import sample_points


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
