import numpy as np
import pytest
import torch
from conftest import box_sequence

from artiseg.core.distance import signed_distance
from artiseg.errors import InputError


def test_box_signed_distance_values():
    sdf = signed_distance(box_sequence(size=16, lo=4, hi=12))
    assert sdf.shape == (3, 16, 16, 16) and sdf.dtype == torch.float32
    assert sdf[0, 4, 8, 8] == pytest.approx(0.5)  # surface voxel: half a voxel inside
    assert sdf[0, 3, 8, 8] == pytest.approx(-0.5)
    assert sdf[0, 7, 7, 7] == pytest.approx(3.5)
    assert sdf[0, 0, 8, 8] == pytest.approx(-3.5)


def test_band_clamps_outside_and_spacing_scales():
    sdf = signed_distance(box_sequence(size=24, lo=10, hi=14), band=2.0)
    assert float(sdf.min()) == pytest.approx(-2.0)
    sdf2 = signed_distance(box_sequence(), spacing=2.0)
    assert sdf2[0, 4, 8, 8] == pytest.approx(1.0)


def test_float_distances_are_read_as_the_papers_field():
    occ = box_sequence()
    sdf_occ = signed_distance(occ)
    v = sdf_occ.clamp(min=0) + 0.5 * occ  # the paper's V: distance inside, 0 outside
    sdf_v = signed_distance(v)
    assert torch.allclose(sdf_v[occ], sdf_occ[occ], atol=1e-5)
    assert bool((sdf_v[~occ] < 0).all())


def test_rejects_negative_distances():
    with pytest.raises(InputError, match=">= 0"):
        signed_distance(-torch.ones(2, 8, 8, 8))


def test_gaussian_smooth_matches_scipy():
    import numpy as np
    from scipy import ndimage

    from artiseg.core.distance import gaussian_smooth

    x = torch.rand(3, 9, 10, 11, dtype=torch.float64)
    ours = gaussian_smooth(x, 0.8)  # radius ceil(3 sigma) = 3 voxels, replicated borders
    ref = np.stack([ndimage.gaussian_filter(f.numpy(), 0.8, mode="nearest", truncate=3.75) for f in x])
    assert np.allclose(ours.numpy(), ref, atol=1e-12)
    assert torch.equal(gaussian_smooth(x, 0.0), x)
    # anisotropic grids: sigma is in voxels of the smallest spacing, so 0.4 samples along an axis twice as coarse
    aniso = gaussian_smooth(x, 0.8, (1.0, 1.0, 2.0))
    ref = np.stack([ndimage.gaussian_filter(f.numpy(), (0.8, 0.8, 0.4), mode="nearest", truncate=3.75) for f in x])
    assert np.allclose(aniso.numpy(), ref, atol=1e-12)


def test_half_voxel_offset_is_half_the_smallest_spacing():
    # S = edt - h inside and -(edt - h) outside with h = min(spacing) / 2: along an axis of spacing 1 the surface
    # voxel reads +0.5 and its outside neighbour -0.5, also when another axis is twice as coarse
    sdf = signed_distance(box_sequence(frames=2), spacing=(1.0, 1.0, 2.0))
    assert sdf[0, 4, 8, 8] == pytest.approx(0.5)
    assert sdf[0, 3, 8, 8] == pytest.approx(-0.5)
    assert sdf[0, 8, 11, 8] == pytest.approx(0.5)
    assert sdf[0, 8, 12, 8] == pytest.approx(-0.5)


def test_smoothing_of_the_signed_distance_is_isotropic_in_world_units():
    # smooth is in voxels of the smallest spacing: sigma (0.8, 0.8, 0.4) samples on a (1, 1, 2) grid, replicated borders
    import numpy as np
    from scipy import ndimage

    spacing = (1.0, 1.0, 2.0)
    occ = box_sequence(frames=2)
    occ[0, 4:6, 4:7, 4:5] = False  # a notch, so the field is not smooth already
    raw = signed_distance(occ, spacing=spacing)[0].double().numpy()
    ours = signed_distance(occ, spacing=spacing, smooth=0.8)[0].numpy()
    ref = ndimage.gaussian_filter(raw, (0.8, 0.8, 0.4), mode="nearest")
    assert np.abs(ours - ref).max() < 1e-5
    iso = ndimage.gaussian_filter(raw, 0.8, mode="nearest")
    assert np.abs(iso - ref).max() > 1e-2  # the test tells the two apart


def test_float_distances_are_taken_as_given_not_recomputed_from_the_mask():
    # a field twice the box's own distances: read as the paper's V (inside: V - half a voxel), not as its mask
    occ = box_sequence()
    v = 2.0 * (signed_distance(occ).clamp(min=0) + 0.5 * occ)
    sdf = signed_distance(v)
    assert torch.allclose(sdf[occ], (v - 0.5)[occ], atol=1e-5)


def _moving_ball(frames: int = 7, size: int = 20) -> torch.Tensor:
    idx = torch.stack(torch.meshgrid(*[torch.arange(size, dtype=torch.float32)] * 3, indexing="ij"), -1)
    centres = torch.stack([torch.tensor([8.0 + 0.5 * t, 9.0, 10.0 - 0.3 * t]) for t in range(frames)])
    return (idx[None] - centres[:, None, None, None]).norm(dim=-1) <= 5.2


@pytest.mark.parametrize("smooth, final_smooth", [(1.0, 0.6), (2.0, 1.4)])  # the default; wider kernels, a wider box
def test_fit_fields_em_frames_are_the_final_fields_smoothed_further_as_before(smooth, final_smooth):
    from artiseg.core.distance import fit_fields, gaussian_smooth

    vol = _moving_ball(size=36)  # the fields made in a box within the grid, its reach the smoothing's
    spacing = torch.tensor([1.0, 1.0, 1.5], dtype=torch.float64)
    keep = [0, 3, 6]
    em, final = fit_fields(vol, spacing, band=4.0, smooth=smooth, final_smooth=final_smooth, keep=keep)
    reference = signed_distance(vol, spacing, band=4.0, smooth=final_smooth)
    expected = gaussian_smooth(reference, (smooth**2 - final_smooth**2) ** 0.5, spacing)
    # the same float32 operations on the same values, on the piece's box: the same to float32 rounding (beyond the
    # box the band value itself, where smoothing the whole grid sums its weights times it)
    top = reference.abs().max()
    assert torch.allclose(
        em.frames(keep).dense(), expected[keep], rtol=0, atol=4 * torch.finfo(torch.float32).eps * top
    )
    assert em.shape == vol.shape and em.rows == (0, -1, -1, 1, -1, -1, 2)
    # int16 fixed point in 8^3 blocks, the rest the band value: within half a step (max |S_t| / 32767) of the
    # float32 field, plus float32 rounding
    dense = final.dense()
    top = reference.abs().flatten(1).amax(1)
    bound = top / 32767 / 2 + 4 * torch.finfo(torch.float32).eps * top
    assert final.shape == vol.shape and dense.shape == vol.shape
    assert bool(((dense - reference).abs().flatten(1).amax(1) <= bound).all())
    assert float((top / 32767).max()) < 2e-4  # this ball: 5 voxels deep, a 4-voxel band
    assert torch.equal(final.frames(torch.tensor([5, 2])).dense(), dense[[5, 2]])
    _, plain = fit_fields(vol, spacing, band=4.0, smooth=smooth, final_smooth=final_smooth, keep=keep, compact=False)
    assert torch.allclose(plain.dense(), reference, rtol=0, atol=4 * torch.finfo(torch.float32).eps * float(top.max()))


def test_block_fields_hold_any_grid_and_read_the_band_value_outside_their_blocks():
    from artiseg.core.distance import fit_fields

    vol = torch.zeros(3, 13, 9, 21, dtype=torch.bool)  # no axis a multiple of the 8-voxel block
    vol[:, 5:9, 3:6, 2:19] = True
    vol[1, 5:9, 3:6, 2:10] = False
    em, final = fit_fields(vol, 1.0, band=2.0, smooth=0.0, final_smooth=0.0, keep=[0])
    reference = signed_distance(vol, band=2.0)
    assert torch.allclose(final.dense(), reference, atol=float(reference.abs().max()) / 32767)
    assert float(final.dense()[:, 0, 0, 0].max()) == -2.0  # outside every kept block: the clamped band value
    assert torch.equal(em.frames(0).dense(), reference[:1])
    # a small ball in a large grid: the blocks that hold only the band value are left out
    ball = _moving_ball(frames=2, size=40)
    _, sparse = fit_fields(ball, 1.0, band=2.0, smooth=0.0, final_smooth=0.0, keep=[0])
    assert sparse.data.shape[0] <= 2 * 27 and sparse.nbytes < 0.15 * ball.numel() * 4  # a 3^3 box of the 5^3 blocks
    assert torch.allclose(sparse.dense(), signed_distance(ball, band=2.0), atol=6.0 / 32767)


def test_frame_fields_select_without_copying_and_refuse_frames_not_kept():
    from artiseg.core.distance import FrameFields

    data = torch.arange(5.0).reshape(5, 1, 1, 1).expand(5, 2, 2, 2).contiguous()
    fields = FrameFields(data[[0, 2, 3]], (0, -1, 1, 2, -1))
    run = fields.frames(slice(2, 4))
    assert run.dense().data_ptr() == fields.data[1].data_ptr()  # a run of stored rows: a view
    assert fields.frames(torch.tensor([3, 0])).dense()[:, 0, 0, 0].tolist() == [3.0, 0.0]
    assert fields.frames(2).shape == (1, 2, 2, 2) and len(fields) == 5
    with pytest.raises(ValueError, match=r"frames \[1\]"):
        fields.frames([0, 1]).dense()


def test_a_fit_keeps_the_em_fields_of_the_frames_its_start_and_em_read():
    from artiseg.config.fit import FitConfig
    from artiseg.core.starts import frames_read
    from artiseg.core.state import select_frames

    config = FitConfig()
    long = frames_read(201, config)
    assert long == [0, *select_frames(201, config.em.frame_stride).tolist()]  # strides 4: every 4th and the last
    assert frames_read(41, config) == list(range(41))  # the cluster start tracks every frame of a short one


def test_kept_voxels_counts_the_blocks_within_reach_of_the_object():
    # The blocks within band + 2 voxels (a box about each object voxel) of a few voxels on an odd grid, near its
    # edges too, against scipy's maximum filter of that box
    from scipy import ndimage

    from artiseg.core.distance import BLOCK, kept_voxels

    occ = torch.zeros(29, 18, 41, dtype=torch.bool)
    occ[0, 0, 0] = occ[14, 9, 20] = occ[28, 17, 40] = occ[3, 15, 33] = True
    reach = 3 + 2  # band 2.5, rounded up, and 2
    grown = ndimage.maximum_filter(occ.numpy(), size=2 * reach + 1, mode="constant", cval=False)
    nb = [-(-n // BLOCK) for n in occ.shape]
    padded = np.zeros([n * BLOCK for n in nb], dtype=bool)
    padded[: occ.shape[0], : occ.shape[1], : occ.shape[2]] = grown
    blocks = padded.reshape(nb[0], BLOCK, nb[1], BLOCK, nb[2], BLOCK).any(axis=(1, 3, 5))
    assert kept_voxels(occ, 2.5) == int(blocks.sum()) * BLOCK**3


def _scipy_sdf(occ: np.ndarray, spacing: tuple[float, float, float], band: float) -> np.ndarray:
    from scipy import ndimage

    h, limit = 0.5 * min(spacing), band * min(spacing)
    inside = ndimage.distance_transform_edt(occ, sampling=spacing)
    outside = ndimage.distance_transform_edt(~occ, sampling=spacing)
    return np.clip(np.where(occ, inside - h, -(outside - h)), -limit, None)


@pytest.mark.parametrize("seed", range(4))
def test_signed_distance_is_the_exact_euclidean_transform(seed):
    # The torch transform (shifts within the band outside, within the object's depth inside) against scipy's exact
    # EDT: random blobs touching the grid's edges, anisotropic spacing, a ball deeper than the band (a second pass
    # inside) and one a voxel thin, in one sequence. Distances are float32 square roots of sums of squares.
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    shape = tuple(int(n) for n in rng.integers(14, 34, 3))
    spacing = (1.0, 1.0, 1.0) if seed == 0 else tuple(float(s) for s in rng.choice([0.6, 1.0, 1.7], 3))
    band = float(rng.choice([2.0, 3.5, 6.0]))
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1) * np.array(spacing)
    centre = np.array(shape) * np.array(spacing) / 2
    frames = [
        ndimage.binary_opening(rng.random(shape) < 0.6),  # blobs, many touching the edges
        np.linalg.norm(idx - centre, axis=-1) <= 0.45 * min(np.array(shape) * np.array(spacing)),  # deep ball
        np.zeros(shape, dtype=bool),
    ]
    frames[2][shape[0] // 2, 2:-2, 3] = True  # a line one voxel thin
    occ = np.stack(frames)
    ours = signed_distance(torch.from_numpy(occ), spacing, band=band).double().numpy()
    ref = np.stack([_scipy_sdf(f, spacing, band) for f in occ])
    top = float(np.abs(ref).max())
    assert np.abs(ours - ref).max() <= 4 * float(np.finfo(np.float32).eps) * top
