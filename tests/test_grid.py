"""The coordinate conventions of artiseg.grid, checked against grid_sample itself."""

import pytest
import torch

from artiseg.core.grid import grid_from_world, scatter_to_grid, voxel_centres, voxel_from_world, world_from_voxel
from artiseg.core.warp import sample_points, warp_volume

SPACING = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
ORIGIN = torch.tensor([10.0, -3.0, 4.0], dtype=torch.float64)


def test_world_voxel_round_trip():
    idx = torch.rand(100, 3, dtype=torch.float64) * 20
    world = world_from_voxel(idx, SPACING, ORIGIN)
    assert torch.allclose(world[0], ORIGIN + SPACING * idx[0])
    assert torch.allclose(voxel_from_world(world, SPACING, ORIGIN), idx)


def test_grid_corners_are_plus_minus_one_in_xyz_order():
    shape = (5, 7, 9)
    first = world_from_voxel(torch.zeros(3, dtype=torch.float64), SPACING, ORIGIN)
    last = world_from_voxel(torch.tensor([4.0, 6.0, 8.0], dtype=torch.float64), SPACING, ORIGIN)
    assert torch.allclose(grid_from_world(first, shape, SPACING, ORIGIN), -torch.ones(3, dtype=torch.float64))
    assert torch.allclose(grid_from_world(last, shape, SPACING, ORIGIN), torch.ones(3, dtype=torch.float64))
    # Voxel (0, 0, 8): only axis 2 (W) is at its end, and grid_sample's x (component 0) reads W.
    p = world_from_voxel(torch.tensor([0.0, 0.0, 8.0], dtype=torch.float64), SPACING, ORIGIN)
    assert torch.allclose(
        grid_from_world(p, shape, SPACING, ORIGIN), torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)
    )


def test_sampling_at_voxel_centres_reads_the_array():
    vol = torch.rand(1, 5, 7, 9, dtype=torch.float64)
    idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in (5, 7, 9)], indexing="ij"), -1).reshape(-1, 3)
    pts = world_from_voxel(idx.double(), SPACING, ORIGIN)
    vals = sample_points(vol, pts[None], SPACING, ORIGIN)[0]
    assert torch.allclose(vals, vol[0][idx[:, 0], idx[:, 1], idx[:, 2]])


def test_identity_warp_is_exact():
    vol = torch.rand(2, 6, 7, 8, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
    zero = torch.zeros(2, 3, dtype=torch.float64)
    out = warp_volume(vol, eye, zero, SPACING, ORIGIN)
    # trilinear: exact up to the rounding of normalising and un-normalising the coordinates
    torch.testing.assert_close(out, vol, atol=1e-12, rtol=0)
    assert torch.equal(warp_volume(vol, eye, zero, SPACING, ORIGIN, mode="nearest"), vol)
    out32 = warp_volume(vol.float(), eye.float(), zero.float(), SPACING.float(), ORIGIN.float())
    torch.testing.assert_close(out32, vol.float(), atol=1e-5, rtol=0)


def test_shift_by_one_voxel_along_axis0_moves_data_along_axis0_only():
    vol = torch.zeros(1, 8, 8, 8, dtype=torch.float64)
    vol[0, 3, 4, 5] = 1.0
    eye = torch.eye(3, dtype=torch.float64)[None]
    # out(x) = vol(x + t): to move data by +1 voxel along axis 0, look up one voxel back.
    t = torch.tensor([[-SPACING[0], 0.0, 0.0]], dtype=torch.float64)
    out = warp_volume(vol, eye, t, SPACING, ORIGIN)
    assert out[0, 4, 4, 5] == pytest.approx(1.0, abs=1e-12)
    assert out.sum() == pytest.approx(1.0, abs=1e-12)
    assert torch.nonzero(out[0] > 1e-9).tolist() == [[4, 4, 5]]


def test_voxel_centres_order_and_values():
    mask = torch.zeros(3, 4, 5, dtype=torch.bool)
    mask[1, 2, 3] = True
    mask[2, 0, 1] = True
    pts, flat = voxel_centres(mask, SPACING, ORIGIN)
    assert flat.tolist() == [1 * 20 + 2 * 5 + 3, 2 * 20 + 0 + 1]
    assert torch.allclose(pts[0], ORIGIN + SPACING * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))


def test_rotation_warp_reads_the_input_at_rotation_times_x():
    # out(x) = vol(R x + t) with R itself, not R^T: a 90-degree turn about world axis 2 through the grid's centre.
    # Axes 0 and 1 share a spacing so the turn maps voxel centres onto voxel centres; axis 2's spacing differs.
    spacing = torch.tensor([1.0, 1.0, 2.0], dtype=torch.float64)
    vol = torch.zeros(1, 9, 9, 9, dtype=torch.float64)
    vol[0, 6, 5, 3] = 1.0  # (+2, +1) from the centre (4, 4) in the axis-0/1 plane
    turn = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    centre = world_from_voxel(torch.full((3,), 4.0, dtype=torch.float64), spacing, ORIGIN)
    t = (centre - turn @ centre)[None]
    # R (q - c) = p - c  =>  q - c = R^T (2, 1) = (1, -2): the voxel is read at output (5, 2, 3)
    for mode in ("bilinear", "nearest"):
        out = warp_volume(vol, turn[None], t, spacing, ORIGIN, mode=mode)
        assert torch.nonzero(out[0] > 1e-9).tolist() == [[5, 2, 3]], mode
        assert out[0, 5, 2, 3] == pytest.approx(1.0, abs=1e-12)


def test_scatter_to_grid_puts_each_value_at_its_flat_index():
    mask = torch.zeros(3, 4, 5, dtype=torch.bool)
    mask[0, 1, 2] = mask[2, 3, 4] = mask[1, 0, 0] = True
    _, flat = voxel_centres(mask, torch.ones(3), torch.zeros(3))
    labels = torch.tensor([7, 8, 9])
    grid = scatter_to_grid(labels, flat, mask.shape)
    assert grid.shape == (3, 4, 5) and grid.dtype == labels.dtype
    assert grid[0, 1, 2] == 7 and grid[1, 0, 0] == 8 and grid[2, 3, 4] == 9  # voxel_centres' C order
    assert int((grid != 0).sum()) == 3
