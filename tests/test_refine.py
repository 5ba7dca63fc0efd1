"""Visual-hull refinement across time (artiseg.hull.refine): tiny scenes of a box seen by a ring of 4 cameras."""

import math

import pytest
import torch

from artiseg.config.refine import RefineOptions
from artiseg.core.result import FitResult, FrameDiagnostics, ShapeRefinement
from artiseg.errors import ArtisegError, InputError
from artiseg.hull import camera_ring, refine_shape, render_silhouettes, silhouette_distance

SIZE = 16
SPACING = torch.ones(3, dtype=torch.float64)
ORIGIN = torch.zeros(3, dtype=torch.float64)


def _cameras(count=4):
    centre = torch.full((3,), (SIZE - 1) / 2, dtype=torch.float64)
    return camera_ring(count, centre=centre, radius=60.0, image_size=(64, 64), focal=120.0, up_axis=2)


def _box():
    occ = torch.zeros(SIZE, SIZE, SIZE, dtype=torch.bool)
    occ[5:11, 5:11, 5:11] = True
    return occ


def _identity(frames, parts=1, dtype=torch.float64):
    return torch.eye(4, dtype=dtype).expand(frames, parts, 4, 4).clone()


def _masks(volumes, cams):
    return render_silhouettes(volumes, SPACING, ORIGIN, cams)


def test_phantom_blob_seen_outside_in_one_frame_is_removed():
    cams = _cameras()
    box = _box()
    blob = torch.zeros_like(box)
    blob[11:13, 7:9, 7:9] = True  # sticks out of the box along axis 0
    labels = (box | blob).long()
    # frame 0's silhouettes hold the blob (it is in frame 0's hull); frame 1's cameras see it outside
    masks = _masks(torch.stack([box | blob, box]), cams)
    out = refine_shape(labels, _identity(2), masks, cams, spacing=SPACING, origin=ORIGIN)
    outer = blob.clone()
    outer[11] = False  # the blob's layer on the box lies on the boundary of the box's silhouettes
    assert not bool(out.shape[outer].any()), "the blob that frame 1 sees outside stays"
    assert bool(out.shape[box].all()), f"{int((~out.shape[box]).sum())} box voxels carved"
    assert torch.equal(out.labels[box], labels[box])
    assert bool((out.score[outer] > 0).all()) and bool((out.score[box] <= 0).all())
    assert bool(torch.isnan(out.score[labels == 0]).all())


def test_true_voxel_with_sub_voxel_pose_error_is_kept():
    cams = _cameras()
    box = _box()
    frames = 5
    masks = _masks(box.expand(frames, -1, -1, -1), cams)  # the box does not move
    for error, removed in ((0.3, False), (1.5, True)):
        poses = _identity(frames)
        poses[1:, 0, :3, 3] = torch.tensor([error, -error, 0.0], dtype=torch.float64) / math.sqrt(2)
        out = refine_shape(box.long(), poses, masks, cams, spacing=SPACING, origin=ORIGIN)
        lost = int((~out.shape[box]).sum())
        assert (lost > 0) == removed, f"pose error {error} voxel: {lost} box voxels carved"


def test_one_bad_frame_does_not_carve_a_true_voxel():
    cams = _cameras()
    box = _box()
    frames = 9
    volumes = box.expand(frames, -1, -1, -1).clone()
    volumes[4, 8:] = False  # one frame's masks lose a third of the box (a segmentation error)
    out = refine_shape(box.long(), _identity(frames), _masks(volumes, cams), cams, spacing=SPACING, origin=ORIGIN)
    assert bool(out.shape[box].all())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_follows_device_and_dtype(device, dtype):
    cams = _cameras()
    box = _box()
    masks = _masks(box.expand(2, -1, -1, -1), cams).to(device)
    out = refine_shape(box.long().to(device), _identity(2, dtype=dtype).to(device), masks, cams, spacing=SPACING,
                       origin=ORIGIN)  # fmt: skip
    assert out.labels.device.type == device.type and out.score.device.type == device.type
    assert out.score.dtype == dtype and out.labels.dtype == torch.int64
    assert bool(out.shape[box].all())


def test_silhouette_distance_is_signed_pixels_to_the_boundary():
    mask = torch.zeros(1, 9, 9, dtype=torch.bool)
    mask[0, 2:7, 2:7] = True
    sd = silhouette_distance(mask, band=3)
    assert float(sd[0, 4, 4]) == pytest.approx(2.5)  # centre of a 5-pixel square: 2.5 pixels to its edge
    assert float(sd[0, 2, 4]) == pytest.approx(0.5) and float(sd[0, 1, 4]) == pytest.approx(-0.5)
    assert float(sd[0, 0, 0]) >= -3.0 and float(sd.max()) <= 3.0


def _result(refinement=None):
    labels = _box().long()
    posterior = torch.stack([1.0 - labels.float(), labels.float()])
    t = 2
    diag = FrameDiagnostics(torch.zeros(t), torch.full((t, 1), 0.3), torch.zeros(t, dtype=torch.long),
                            torch.ones(t, dtype=torch.bool))  # fmt: skip
    return FitResult(labels=labels, posterior=posterior, poses=_identity(t), spacing=SPACING, origin=ORIGIN,
                     diagnostics=diag, alpha=torch.zeros(2), beta=0.5, history=[], converged=True, timings={},
                     refinement=refinement)  # fmt: skip


def test_result_file_round_trip_of_the_refinement(tmp_path):
    result = _result()
    refined = result.labels.clone()
    refined[5, 5, 5] = 0
    score = torch.where(result.labels > 0, torch.linspace(-0.25, 1.0, result.labels.numel()).reshape(refined.shape),
                        torch.tensor(math.nan))  # fmt: skip
    result.refinement = ShapeRefinement(refined, score, RefineOptions(threshold=0.1).as_dict())
    back = FitResult.load(result.save(tmp_path / "r.npz"))
    assert torch.equal(back.refinement.labels, refined)
    assert torch.equal(back.refinement.score.isnan(), score.isnan())
    assert torch.equal(back.refinement.score.nan_to_num(), score.nan_to_num())
    assert RefineOptions(**back.refinement.options) == RefineOptions(threshold=0.1)
    post = back.refinement.posterior(back.posterior)
    assert float(post[1, 5, 5, 5]) == 0.0 and float(post[0, 5, 5, 5]) == 1.0 and float(post[1, 6, 6, 6]) == 1.0
    assert FitResult.load(_result().save(tmp_path / "plain.npz")).refinement is None


def test_result_file_refuses_a_refinement_that_relabels(tmp_path):
    import numpy as np

    result = _result()
    result.refinement = ShapeRefinement(result.labels.clone(), torch.zeros(result.labels.shape), {})
    arrays = result.arrays()
    arrays["refined_labels"][0, 0, 0] = 1  # a label where the fit has none
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ArtisegError, match="refined_labels must be the labels"):
        FitResult.load(tmp_path / "bad.npz")


def _refused(**changes):
    cams = _cameras()
    box = _box()
    args = {"labels": box.long(), "poses": _identity(3), "masks": _masks(box.expand(3, -1, -1, -1), cams),
            "cameras": cams, "spacing": SPACING, "origin": ORIGIN} | changes  # fmt: skip
    with pytest.raises(InputError) as err:
        refine_shape(args.pop("labels"), args.pop("poses"), args.pop("masks"), args.pop("cameras"), **args)
    text = str(err.value)
    assert "\n" not in text
    return text


def test_bad_input_refused_in_one_line():
    box = _box()
    masks = _masks(box.expand(2, -1, -1, -1), _cameras())
    assert "masks hold 2 frames but poses 3" in _refused(masks=masks)
    assert "masks hold 4 cameras but 3 cameras" in _refused(cameras=_cameras(3))
    assert "pixels" in _refused(masks=torch.zeros(3, 4, 32, 32, dtype=torch.bool))
    assert "0..1" in _refused(labels=box.long() * 2)
    assert "sigma" in _refused(options={"sigma_margin": 1.0})
    with pytest.raises(ArtisegError, match="unknown refine option"):
        RefineOptions.__init__  # noqa: B018 - the mapping form names the valid options
        from artiseg.config.refine import refine_options

        refine_options({"treshold": 0.1})
    with pytest.raises(InputError, match="threshold must lie"):
        RefineOptions(threshold=2.0)
