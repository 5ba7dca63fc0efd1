import torch

from artiseg.core.grid import voxel_centres
from artiseg.core.poses import transform_points
from artiseg.core.warp import sample_points
from artiseg.scenes.arm import make_arm


def test_arm_shapes_and_ground_truth(small_arm):
    arm = small_arm
    t = arm.volumes.shape[0]
    assert arm.volumes.dtype == torch.bool and arm.poses.shape == (t, 3, 4, 4)
    assert torch.allclose(arm.poses[0], torch.eye(4, dtype=torch.float64).expand(3, 4, 4))
    assert torch.equal(arm.labels > 0, arm.volumes[0])
    assert sorted(torch.unique(arm.labels).tolist()) == [0, 1, 2, 3]


def test_ground_truth_poses_carry_parts_into_their_frames(small_arm):
    arm = small_arm
    last = arm.volumes[-1].double()[None]
    for i in range(3):
        pts, _ = voxel_centres(arm.labels == i + 1, arm.spacing, arm.origin)
        moved = transform_points(arm.poses[-1, i, :3, :3], arm.poses[-1, i, :3, 3], pts)
        inside = sample_points(last, moved[None], arm.spacing, arm.origin)[0] > 0.5
        assert inside.float().mean() > 0.9
        # and the motion is large: without it, the forearm and the hand would mostly miss
        if i > 0:
            unmoved = sample_points(last, pts[None], arm.spacing, arm.origin)[0] > 0.5
            assert unmoved.float().mean() < 0.5


def test_spacing_scales_world_poses():
    a = make_arm(frames=3, grid=24, spacing=2.0)
    b = make_arm(frames=3, grid=24, spacing=1.0)
    assert torch.equal(a.volumes, b.volumes)
    assert torch.allclose(a.poses[..., :3, 3], 2 * b.poses[..., :3, 3])


def test_arm_true_joints_are_fixed_by_the_relative_motions():
    arm = make_arm(frames=5, grid=32)
    for j in arm.joints:
        rel = torch.linalg.inv(arm.poses[-1, j.parent - 1]) @ arm.poses[-1, j.child - 1]
        assert torch.allclose(rel[:3, :3] @ j.point + rel[:3, 3], j.point, atol=1e-6)
        assert torch.allclose(rel[:3, :3] @ j.axis, j.axis, atol=1e-6)
