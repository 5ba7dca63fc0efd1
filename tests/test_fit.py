"""End to end: the small arm, the module form, devices, and bad input."""

import numpy as np
import pytest
import torch
from conftest import arm_scores

import artiseg
from artiseg.errors import InputError, InputTypeError, ResultFileError
from artiseg.metrics import evaluate


@pytest.fixture(scope="module")
def small_fit(small_arm):
    return artiseg.fit(small_arm.volumes, 3)


@pytest.mark.slow
def test_small_arm_reaches_stated_accuracy(small_arm, small_fit):
    # 32^3 is half the benchmark's grid: the hand is 61 voxels, 3-4 voxels thick. Stated floor: 0.85 accuracy,
    # 1 voxel EPE (the 64^3 benchmark reaches 0.998 and 0.1; see scripts/bench.py).
    s = arm_scores(small_fit, small_arm)
    assert s.accuracy >= 0.85, s
    assert s.epe <= 1.0, s


def test_result_shapes_and_conventions(small_arm, small_fit):
    r = small_fit
    t, n = small_arm.volumes.shape[:2]
    assert r.labels.shape == (n, n, n) and r.labels.dtype == torch.long
    assert r.posterior.shape == (4, n, n, n)
    assert torch.allclose(r.posterior.sum(0), torch.ones(n, n, n))
    assert r.poses.shape == (t, 3, 4, 4) and r.poses.dtype == torch.float64
    assert torch.allclose(r.poses[0], torch.eye(4, dtype=torch.float64).expand(3, 4, 4))
    assert bool((r.labels[~small_arm.volumes[0]] == 0).all())
    assert r.diagnostics.sigma.shape == (t, 3) and r.diagnostics.converged.shape == (t,)
    assert set(r.timings) >= {"distance", "start", "em", "finish", "total"}


def test_origin_is_honoured_exactly(small_arm, small_fit):
    # Internally points are relative to the origin, so a shifted origin changes nothing but the poses' frame.
    origin = torch.tensor([100.0, -50.0, 7.0], dtype=torch.float64)
    r = artiseg.fit(small_arm.volumes, 3, origin=origin)
    assert torch.equal(r.labels, small_fit.labels)
    x = torch.tensor([10.0, 12.0, 14.0], dtype=torch.float64)
    for i in range(3):
        mv = small_fit.poses[-1, i, :3, :3] @ x + small_fit.poses[-1, i, :3, 3]
        mw = r.poses[-1, i, :3, :3] @ (x + origin) + r.poses[-1, i, :3, 3]
        assert torch.allclose(mw - origin, mv, atol=1e-4)


@pytest.mark.slow
def test_spacing_scales_the_world(small_arm, small_fit):
    # Every length option is in voxels, so spacing 2 is the same problem up to float rounding: the same
    # segmentation up to the parts' names (a split-and-merge move renumbers them, artiseg.core.moves; with
    # ATEN_CPU_CAPABILITY=default the rounding keeps a move in one fit and undoes it in the other: 0.98 agree).
    r = artiseg.fit(small_arm.volumes, 3, spacing=2.0)
    assert evaluate(r.labels, small_fit.labels).accuracy > 0.95
    world = small_arm.poses.clone()
    world[..., :3, 3] *= 2.0
    s = evaluate(
        r.labels,
        small_arm.labels,
        poses=r.poses,
        true_poses=world,
        spacing=torch.full((3,), 2.0),
        origin=torch.zeros(3),
    )
    assert s.epe <= 1.0


@pytest.mark.slow
def test_module_form_and_device(small_arm, device):
    seg = artiseg.ArticulatedSegmenter(3)
    r = seg(small_arm.volumes[::4].to(device))
    assert r.labels.device.type == device.type and r.poses.shape[1] == 3
    assert r.to("cpu").labels.device.type == "cpu" and "parts=3" in repr(r)


def test_module_state_travels_in_the_state_dict(tmp_path):
    seg = artiseg.ArticulatedSegmenter(3, config=artiseg.FitConfig().for_hulls())
    assert repr(seg) == "ArticulatedSegmenter(parts=3, model.hull_penalty=1.0)"
    torch.save(seg.state_dict(), tmp_path / "seg.pt")
    other = artiseg.ArticulatedSegmenter(5)
    other.load_state_dict(torch.load(tmp_path / "seg.pt"))  # plain data: loads with weights_only
    assert other.parts == 3 and other.config == seg.config
    before = artiseg.ArticulatedSegmenter(4)
    assert str(before.load_state_dict({})) == "<All keys matched successfully>"  # a checkpoint from before the state
    assert before.parts == 4
    with pytest.raises(InputError, match="parts must be >= 1"):
        artiseg.ArticulatedSegmenter(0)
    with pytest.raises(InputTypeError, match="config must be a FitConfig"):
        artiseg.ArticulatedSegmenter(3, config={"model": {}})
    with pytest.raises(artiseg.ConfigError, match="unknown option em.bogus"):  # checked whole, then set
        before.load_state_dict({"_extra_state": {"parts": 5, "config": {"em": {"bogus": 1}}}})
    assert before.parts == 4 and before.config == artiseg.FitConfig()


def test_save_refuses_records_that_load_would_refuse(small_fit, tmp_path):
    import dataclasses

    for change, match in ((dict(carve={"unseen": "bogus"}), "FitResult.carve must be CarveOptions fields"),
                          (dict(config={"em": {}}), "FitResult.config must be a FitConfig")):  # fmt: skip
        with pytest.raises((InputError, InputTypeError), match=match):
            dataclasses.replace(small_fit, **change).save(tmp_path / "r.npz")
    assert not (tmp_path / "r.npz").exists()


@pytest.mark.slow
def test_fit_works_inside_inference_mode(small_arm, small_fit):
    # The M-step differentiates through grid_sample; a caller's inference mode must not switch that off.
    vol = small_arm.volumes
    with torch.inference_mode():
        r = artiseg.fit(vol.clone(), 3)
    assert torch.equal(r.labels, small_fit.labels)


@pytest.mark.slow
def test_array_forms_of_the_input(small_arm, small_fit):
    vol = small_arm.volumes
    flipped = artiseg.fit(np.flip(vol.numpy(), 3), 3)  # a numpy view with negative strides
    assert evaluate(flipped.labels, small_arm.labels.flip(2)).accuracy >= 0.85  # the floor of the unflipped arm
    with pytest.warns(UserWarning, match="pass volumes.bool") as caught:  # a float 0/1 mask is read as distances
        r = artiseg.fit(vol[:5].to(torch.bfloat16), np.int64(3))  # numpy cannot hold bfloat16; R a numpy integer
    assert r.parts == 3 and isinstance(r.parts, int)
    with pytest.warns(UserWarning, match="pass volumes.bool") as through_module:
        artiseg.ArticulatedSegmenter(3)(vol[:5].float())
    for record in (*caught, *through_module):  # the warning names the caller's line, not artiseg's or torch's
        assert record.filename == __file__, record.filename


def test_one_part():
    arm = artiseg.make_arm(frames=9, grid=24)
    r = artiseg.fit(arm.volumes, 1)
    assert r.poses.shape == (9, 1, 4, 4) and int(r.labels.max()) == 1


@pytest.mark.slow
def test_frames_between_em_frames_start_from_the_cheapest_guess(monkeypatch):
    # the final refinement's starts: four guesses for every frame (two interpolations, the EM frames on either
    # side), chosen by cheapest_starts, whose choice is what the refinement starts from
    import artiseg.core.engine as engine

    real, seen = engine.cheapest_starts, []

    def spy(problem, rotations, translations, weights, **kwargs):
        seen.append((rotations.shape, kwargs))
        return real(problem, rotations, translations, weights, **kwargs)

    monkeypatch.setattr(engine, "cheapest_starts", spy)
    arm = artiseg.make_arm(frames=17, grid=24)
    artiseg.fit(arm.volumes, 3)  # EM on every 4th frame
    ((shape, kwargs),) = seen
    assert shape == (4, 16, 3, 3, 3) and kwargs["cap"] == 2.0
    seen.clear()
    from artiseg.config.fit import FitConfig, replace_option

    artiseg.fit(arm.volumes, 3, config=replace_option(FitConfig(), "em.frame_stride", 1))
    assert seen == []  # EM on every frame: nothing to guess


def test_a_part_that_ends_without_voxels_is_named(monkeypatch, caplog):
    # EM can lose a part (on the carved mini cheetah one did, before the final starts were chosen by their cost):
    # the result keeps the part count the user asked for, and a warning names the part instead of the export
    # refusing it later
    import dataclasses

    import artiseg.core.fit as fit_module

    real = fit_module.run_em

    def lose_part_2(*args, **kwargs):
        state = real(*args, **kwargs)
        lam = state.posterior.clone()
        lam[1] += lam[2]
        lam[2] = 0
        return dataclasses.replace(state, posterior=lam)

    monkeypatch.setattr(fit_module, "run_em", lose_part_2)
    arm = artiseg.make_arm(frames=9, grid=24)
    with caplog.at_level("WARNING", logger="artiseg"):
        r = artiseg.fit(arm.volumes, 3)
    assert r.parts == 3 and int((r.labels == 2).sum()) == 0
    assert "part(s) [2] ended with no voxels: the fit found 2 parts that the data tell apart, not 3" in caplog.text


def test_results_hold_exact_rotations_and_old_files_load(small_fit, tmp_path):
    from artiseg.checks import not_rotations

    assert not bool(not_rotations(small_fit.poses[..., :3, :3], tol=1e-12).any())  # projected onto SO(3)
    arrays = small_fit.arrays()
    del arrays["format_version"], arrays["config_json"]  # as written by the first releases, with float32 poses
    arrays["poses"] = arrays["poses"].astype(np.float32)
    np.savez(tmp_path / "old.npz", **arrays)
    back = artiseg.FitResult.load(tmp_path / "old.npz")
    assert torch.allclose(back.poses, small_fit.poses, atol=1e-5) and back.config is None


def test_save_and_load_round_trip(small_fit, tmp_path):
    path = small_fit.save(tmp_path / "r.npz")
    back = artiseg.FitResult.load(path)
    assert torch.equal(back.labels, small_fit.labels)
    assert torch.allclose(back.poses, small_fit.poses)
    assert back.history == small_fit.history and back.timings == small_fit.timings
    assert back.config == small_fit.config == artiseg.FitConfig() and back.carve is None  # how it was made
    assert [p.name for p in tmp_path.iterdir()] == ["r.npz"]  # no temporary left behind


def test_a_result_file_with_damaged_records_of_its_options_is_refused(small_fit, tmp_path):
    for key, text in (("config_json", '{"em": {"no_such_option": 1}}'), ("config_json", "[1, 2]"),
                      ("carve_json", '{"tolerance": -1}'), ("carve_json", '"carve"')):  # fmt: skip
        arrays = small_fit.arrays()
        arrays[key] = np.asarray(text)
        np.savez(tmp_path / "bad.npz", **arrays)
        with pytest.raises(ResultFileError, match=f"{key[:6]}.*the file is damaged"):
            artiseg.FitResult.load(tmp_path / "bad.npz")


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("spacing", np.ones(2), "spacing must be 3 numbers"),
        ("origin", np.array([0.0, np.nan, 0.0]), "origin must be finite"),
        ("labels", None, "labels must lie in 0..3"),
        ("history_json", np.array("{not json"), "history_json is not valid JSON"),
        ("format_version", np.array(99), "newer than this artiseg"),
        ("format_version", np.array("one"), "format_version must be a whole number"),
        ("format_version", np.array(1.5), "format_version must be a whole number"),
        ("poses", lambda a: np.where(np.arange(4) == 0, np.nan, a["poses"]), "NaN"),
        ("poses", lambda a: a["poses"] * np.array([2.0, 2, 2, 1])[:, None], r"poses\[0, 0\] is not a rigid"),
        ("poses", lambda a: np.concatenate([a["poses"][..., :3, :], 0 * a["poses"][..., 3:, :]], -2), "rigid"),
        ("posterior", lambda a: a["posterior"] * np.nan, "probabilities"),
        ("labels", lambda a: a["labels"].astype(np.float32), "labels must hold integers"),
    ],
)
def test_a_damaged_result_file_is_refused(small_fit, tmp_path, key, value, match):
    arrays = small_fit.arrays()
    arrays[key] = arrays["labels"] + 7 if value is None else value(arrays) if callable(value) else value
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ResultFileError, match=match):
        artiseg.FitResult.load(tmp_path / "bad.npz")


@pytest.mark.parametrize(
    "make, error, match",
    [
        (lambda: torch.zeros(8, 8, 8, dtype=torch.bool), InputError, "4 dimensions"),
        (lambda: torch.ones(1, 8, 8, 8, dtype=torch.bool), InputError, "at least 2 frames"),
        (lambda: torch.zeros(2, 8, 8, 8, dtype=torch.bool), InputError, "no object voxel"),
        (lambda: torch.ones(2, 8, 8, 8, dtype=torch.bool), InputError, "completely full"),
        (lambda: torch.full((2, 8, 8, 8), float("nan")), InputError, "NaN"),
        (lambda: -torch.ones(2, 8, 8, 8), InputError, ">= 0"),
        (lambda: torch.full((2, 8, 8, 8), 3, dtype=torch.uint8), InputError, "only 0 and 1"),
        (lambda: [torch.zeros(8, 8, 8), torch.zeros(8, 8, 9)], InputError, "different shapes"),
        (lambda: "volumes", InputTypeError, "tensor or array"),
        (lambda: torch.ones(2, 8, 8, 8, device="meta"), InputError, "'meta' device"),
    ],
)
def test_bad_volumes(make, error, match):
    with pytest.raises(error, match=match):
        artiseg.fit(make(), 2)


def test_bad_parts_and_spacing(small_arm):
    vol = small_arm.volumes[:3]
    with pytest.raises(InputError, match="parts must be >= 1"):
        artiseg.fit(vol, 0)
    with pytest.raises(InputError, match="use fewer parts"):
        artiseg.fit(vol, 400)
    with pytest.raises(InputTypeError, match="integer"):
        artiseg.fit(vol, 2.5)
    with pytest.raises(InputTypeError, match="integer"):
        artiseg.fit(vol, True)
    with pytest.raises(InputError, match="positive"):
        artiseg.fit(vol, 3, spacing=(1.0, 0.0, 1.0))
    with pytest.raises(InputError, match="3 numbers"):
        artiseg.fit(vol, 3, spacing=(1.0, 1.0))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_gpu_fit_matches_cpu(small_arm, small_fit):
    r = artiseg.fit(small_arm.volumes.cuda(), 3)
    assert r.labels.is_cuda and r.poses.is_cuda
    agree = (r.labels.cpu() == small_fit.labels)[small_arm.volumes[0]].float().mean()
    assert agree > 0.95
    s = arm_scores(r, small_arm)
    assert s.accuracy >= 0.85 and s.epe <= 1.0


def test_saved_files_get_normal_permissions(small_fit, tmp_path):
    import os

    umask = os.umask(0o022)
    try:
        path = small_fit.save(tmp_path / "perm.npz")
    finally:
        os.umask(umask)
    assert (path.stat().st_mode & 0o777) == 0o644


@pytest.mark.slow
def test_float_distance_input_fits_like_occupancy(small_arm, small_fit):
    # The paper's input: distance to the hull surface inside, 0 outside.
    import numpy as np
    from scipy import ndimage

    v = torch.from_numpy(np.stack([ndimage.distance_transform_edt(f) for f in small_arm.volumes.numpy()])).float()
    r = artiseg.fit(v, 3)
    s = arm_scores(r, small_arm)
    assert s.accuracy >= 0.85 and s.epe <= 1.0


@pytest.mark.slow
def test_start_from_given_labels_and_poses(small_arm, small_fit):
    # Started from the truth in a shifted, scaled world, EM stays at the truth (the poses' origin is honoured).
    origin = torch.tensor([10.0, -4.0, 2.5], dtype=torch.float64)
    spacing = 0.5
    poses = small_arm.poses.clone()
    rot = poses[..., :3, :3]
    # the arm's poses are in voxel units with origin 0; the same motions in the new world: x' = spacing * x + origin
    poses[..., :3, 3] = spacing * poses[..., :3, 3] + origin - rot @ origin
    r = artiseg.fit(small_arm.volumes, 3, spacing=spacing, origin=origin, init_labels=small_arm.labels,
                    init_poses=poses)  # fmt: skip
    s = evaluate(r.labels, small_arm.labels, poses=r.poses, true_poses=poses, spacing=torch.full((3,), spacing),
                 origin=origin)  # fmt: skip
    staged = arm_scores(small_fit, small_arm)
    assert s.accuracy >= staged.accuracy - 0.01 and s.accuracy >= 0.9, s
    assert s.epe <= 0.5, s
    assert r.timings["start"] < small_fit.timings["start"]  # no staged start
    # labels alone: each part's motion is tracked from its voxels
    r2 = artiseg.fit(small_arm.volumes, 3, init_labels=small_arm.labels)
    assert evaluate(r2.labels, small_arm.labels).accuracy >= 0.85


def _shifted():
    m = torch.eye(4, dtype=torch.float64)
    m[0, 3] = 5.0
    return m


@pytest.mark.parametrize(
    "labels, poses, match",
    [
        (lambda a: a.labels[:-1], None, "one label per voxel"),
        (lambda a: a.labels.float(), None, "integers"),
        (lambda a: a.labels + 5, None, "must lie in 0..3"),
        (None, lambda a: a.poses, "needs init_labels"),
        (lambda a: a.labels, lambda a: a.poses[:, :2], r"\(T, R, 4, 4\)"),
        (lambda a: a.labels, lambda a: a.poses * float("nan"), "NaN"),
        (lambda a: a.labels, lambda a: a.poses * torch.tensor([2.0, 2, 2, 1]), r"init_poses\[0, 0\] is not a rigid"),
        (lambda a: a.labels, lambda a: a.poses @ _shifted(), r"init_poses\[0\] must be the identity"),
        (lambda a: torch.where(a.labels == 3, 2, a.labels), None, r"part\(s\) \[3\] no voxel"),
    ],
)
def test_bad_start(small_arm, labels, poses, match):
    with pytest.raises(InputError, match=match):
        artiseg.fit(
            small_arm.volumes, 3, init_labels=labels and labels(small_arm), init_poses=poses and poses(small_arm)
        )


@pytest.mark.slow
def test_a_strict_final_hull_term_gives_label_0_more_phantom(small_arm, small_fit, caplog):
    import dataclasses

    from artiseg.hull import carve_synthetic

    arm = artiseg.make_arm(frames=41, grid=32)
    hulls = carve_synthetic(arm, 8)
    phantom = hulls[0] & (arm.labels == 0)
    same = artiseg.FitConfig().for_hulls()
    strict = dataclasses.replace(same, model=dataclasses.replace(same.model, hull_final="strict"))
    absorbed = [float((artiseg.fit(hulls, 3, config=c).labels[phantom] == 0).float().mean()) for c in (same, strict)]
    assert absorbed[1] > absorbed[0] + 0.3, absorbed  # measured 0.04 and 0.74
    # with the hull term off (exact volumes) it does nothing, and says so
    off = dataclasses.replace(strict, model=dataclasses.replace(strict.model, hull_penalty=0.0))
    with caplog.at_level("WARNING", logger="artiseg"):
        assert torch.equal(artiseg.fit(small_arm.volumes, 3, config=off).labels, small_fit.labels)
    assert any("hull_final=strict does nothing" in r.getMessage() for r in caplog.records)


def test_result_to_takes_a_device_and_save_an_npz_name(tmp_path, small_fit):
    from artiseg.errors import InputError, InputTypeError

    moved = small_fit.to("cpu")
    assert moved.labels.dtype == torch.int64 and moved.spacing.dtype == torch.float64
    with pytest.raises(InputTypeError, match="not a dtype"):
        small_fit.to(torch.float32)
    with pytest.raises(InputError, match="meta"):
        small_fit.to("meta")
    with pytest.raises(InputError, match="CUDA device.s. for torch"):  # one more than there are, on any machine
        small_fit.to(f"cuda:{torch.cuda.device_count()}")
    with pytest.raises(InputError, match="must end in .npz"):
        small_fit.save(tmp_path / "result")
    assert not (tmp_path / "result").exists()


def test_em_iteration_records_round_trip_and_refuse_what_is_not_one():
    from artiseg.core.state import IterationRecord

    record = IterationRecord(parts=3, label_change=0.125, beta=0.5, expected_loglik=-10.0)
    assert IterationRecord.from_dict(record.as_dict()) == record
    assert IterationRecord.from_dict({**record.as_dict(), "stage": "em"}) == record  # another writer's extra key
    for bad, why in (({"parts": 3}, "must have the keys"), ({**record.as_dict(), "beta": True}, "must be a number"),
                     ({**record.as_dict(), "parts": 2.5}, "whole number")):  # fmt: skip
        with pytest.raises(ValueError, match=why):
            IterationRecord.from_dict(bad)


def test_a_fit_is_bit_identical_from_run_to_run():
    # the README's determinism promise: same input, options, torch build, thread count and kernel set
    arm = artiseg.make_arm(frames=9, grid=24)
    a, b = (artiseg.fit(arm.volumes, 3) for _ in range(2))
    assert torch.equal(a.labels, b.labels) and torch.equal(a.posterior, b.posterior) and torch.equal(a.poses, b.poses)
    assert torch.equal(a.confidence.margin.nan_to_num(-1), b.confidence.margin.nan_to_num(-1))


def test_the_final_refinement_a_frame_at_a_time_gives_the_fit_of_all_frames_at_once(monkeypatch):
    # engine.finish streams the frames (no (frames, parts, voxels) tensor of the whole sequence): a frame a chunk
    # gives the same poses (each (frame, part) is its own problem), and the evidence summed in another order
    import artiseg.core.engine as engine

    arm = artiseg.make_arm(frames=9, grid=24)
    whole = artiseg.fit(arm.volumes, 3)
    monkeypatch.setattr(engine, "_FINISH_SAMPLES", 1)
    chunked = artiseg.fit(arm.volumes, 3)
    assert torch.equal(whole.poses, chunked.poses)
    # posteriors: float32 sums of some 10 nats over 8 frames in another order, through a softmax
    assert torch.allclose(whole.posterior, chunked.posterior, atol=1e-4)


def test_an_em_iteration_a_frame_at_a_time_gives_the_iteration_of_all_frames_at_once(monkeypatch):
    # EMEngine.iterate streams the EM frames' data term: each frame's noise levels and inlier responsibilities are
    # its own, but grid_sample's vectorised loops split a chunk of frames otherwise than one frame, so a residual
    # may differ by a float32 rounding (one voxel of 5,000 here moved its responsibility by 6e-8); the evidence is
    # summed in another order (float32), so the posterior and the M-step's poses agree to that rounding
    import artiseg.core.engine as engine
    from artiseg.config.fit import config_from_dict
    from artiseg.core.distance import signed_distance
    from artiseg.core.grid import voxel_centres
    from artiseg.core.mstep import PoseProblem
    from artiseg.core.state import EMState

    arm = artiseg.make_arm(frames=9, grid=24)
    fields = signed_distance(arm.volumes, smooth=1.0)
    one, zero = torch.ones(3), torch.zeros(3)
    points, flat = voxel_centres(arm.volumes[0], one, zero)
    problem = PoseProblem(fields, points, fields[0].flatten()[flat], one, zero)
    config = config_from_dict({"em": {"frame_stride": 1}})
    eng = engine.EMEngine(problem, flat, tuple(arm.volumes.shape[1:]), 3, config, 1.0, None)
    post = torch.nn.functional.one_hot(arm.labels.flatten()[flat], 4).T.float() * 0.9 + 0.025  # near the truth
    poses = arm.poses.float()
    state = EMState(rotation=poses[..., :3, :3].contiguous(), translation=poses[..., :3, 3].contiguous(),
                    sigma=torch.ones(9, 3), alpha=torch.zeros(4), beta=torch.zeros(()), posterior=post)  # fmt: skip
    whole = eng.iterate(state)
    monkeypatch.setattr(engine, "_EM_SAMPLES", 1)  # one frame a chunk
    chunked = eng.iterate(state)
    assert torch.allclose(whole.sigma, chunked.sigma, rtol=1e-5, atol=0)  # a mean of some 1,000 squares a part
    assert whole.inlier is not None and chunked.inlier is not None and chunked.inlier.shape == (8, 3, len(flat))
    assert torch.allclose(whole.inlier, chunked.inlier, rtol=0, atol=1e-5)  # responsibilities in [0, 1]
    # evidence: float32 sums of some 10 nats over 8 frames in another order, through a softmax
    assert torch.allclose(whole.posterior, chunked.posterior, atol=1e-4)
    # poses: Gauss-Newton on weights that differ by that much (translations in voxels)
    assert torch.allclose(whole.rotation, chunked.rotation, atol=1e-4)
    assert torch.allclose(whole.translation, chunked.translation, atol=1e-3)


def _fast_three_links(frames: int = 30):
    """A body (a box), an arm (a capsule) and a claw (an ellipsoid) on a 36 x 28 x 44 grid of spacing (1, 1.4, 0.8)
    and origin (-3, 2, 10), built here rather than by artiseg.scenes: the body turns and slides, the arm swings on a
    hinge, the claw on another. The claw moves up to 0.9 voxel a frame, 3.7 between the staged start's tracked frames.
    Returns the volumes ``(T, D, H, W)``, frame 0's labels, the true poses ``(T, 3, 4, 4)``, spacing and origin."""
    import numpy as np

    shape, sp, org = (36, 28, 44), np.array([1.0, 1.4, 0.8]), np.array([-3.0, 2.0, 10.0])
    world = org + np.stack(np.meshgrid(*map(np.arange, shape), indexing="ij"), -1).reshape(-1, 3) * sp
    centre = org + np.array(shape) * sp / 2
    j1, j2 = centre + [0.0, 0.0, -1.0], centre + [0.0, 0.0, 11.0]

    def rot(axis, a):
        k = np.asarray(axis, float) / np.linalg.norm(axis)
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx

    def about(r, c):  # the pose x -> r (x - c) + c, as a 4 x 4
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = r, c - r @ c
        return m

    def capsule(p):
        u = np.clip((p - j1) @ (j2 - j1) / ((j2 - j1) @ (j2 - j1)), 0, 1)
        return np.linalg.norm(p - (j1 + u[:, None] * (j2 - j1)), axis=-1) <= 2.6

    shapes = [lambda p: (np.abs(p - centre - [0, 0, -8]) <= [6, 5, 7]).all(-1), capsule,
              lambda p: (((p - j2 - [3.0, 0, 4.0]) / [5.0, 3.0, 4.0]) ** 2).sum(-1) <= 1]  # fmt: skip
    vols, poses = [], np.zeros((frames, 3, 4, 4))
    for t in range(frames):
        s = t / (frames - 1)
        body = about(rot([0, 0, 1], 0.3 * s), centre)
        body[:3, 3] += [1.5 * s, -1.0 * s, 0.5 * s]
        arm = body @ about(rot([1, 0.2, 0], 0.9 * np.sin(2.2 * s)), j1)
        claw = arm @ about(rot([0, 1, 0], -0.8 * s), j2)
        poses[t] = [body, arm, claw]
        inside = [f((world - m[:3, 3]) @ m[:3, :3]) for f, m in zip(shapes, poses[t], strict=True)]  # rest shapes
        vols.append((inside[0] | inside[1] | inside[2]).reshape(shape))
    rest = [f(world) for f in shapes]
    labels = np.where(rest[2], 3, np.where(rest[1], 2, np.where(rest[0], 1, 0))).reshape(shape)
    return (torch.from_numpy(np.stack(vols)), torch.from_numpy(labels), torch.from_numpy(poses), torch.from_numpy(sp),
            torch.from_numpy(org))  # fmt: skip


@pytest.mark.slow
def test_a_fast_object_on_an_anisotropic_grid_keeps_every_parts_motion():
    # A case unlike the built-in scenes: a non-cubic grid, unequal spacing, an origin off zero, 30 frames of a motion
    # fast enough that one solve per tracked frame lost the claw after frame 10 (EPE 2.70 voxels, 8.1 at worst).
    vol, labels, poses, sp, org = _fast_three_links()
    result = artiseg.fit(vol, 3, spacing=sp, origin=org)
    s = artiseg.evaluate(result.labels, labels, poses=result.poses, true_poses=poses, spacing=sp, origin=org)
    assert s.object_accuracy > 0.85
    body, arm, claw = s.epe_per_part
    assert body < 0.5 and claw < 1.0  # the arm, a capsule, may turn about its own axis unseen (1-1.6 voxels)
