"""The command line: a synth -> fit -> eval round trip, and every bad input exits 2 with one line."""

import functools
import json
import subprocess
import sys

import numpy as np
import pytest

from artiseg.cli import main


def run(*args):
    return subprocess.run([sys.executable, "-m", "artiseg.cli", *args], capture_output=True, text=True, timeout=300)


class _Ran:
    def __init__(self, returncode: int, stdout: str, stderr: str) -> None:
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def run_here(capsys, *args):
    """``run``'s result from ``main`` in this process: the same exit code and output without a new interpreter's
    seconds of torch import (the subprocess tests keep the real entry point covered)."""
    capsys.readouterr()
    try:
        code = main(list(args))
    except SystemExit as exit_:  # argparse's refusals
        code = exit_.code if isinstance(exit_.code, int) else 1
    out = capsys.readouterr()
    return _Ran(code, out.out, out.err)


@pytest.fixture(scope="module")
def arm_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "arm.npz"
    assert main(["synth", "arm", "--out", str(path), "--frames", "21", "--grid", "32"]) == 0
    return path


@pytest.mark.slow
def test_round_trip(arm_file, tmp_path, capsys):
    out = tmp_path / "result.npz"
    assert main(["fit", str(arm_file), "--parts", "3", "--out", str(out), "--quiet"]) == 0
    with np.load(out) as r:
        assert r["labels"].shape == (32, 32, 32) and r["labels"].dtype == np.int64
        assert r["posterior"].shape == (4, 32, 32, 32) and r["posterior"].dtype == np.float32
        assert r["poses"].shape == (21, 3, 4, 4) and r["poses"].dtype == np.float64
        assert np.allclose(r["poses"][0], np.eye(4))
        assert r["spacing"].shape == (3,) and r["origin"].shape == (3,)
    capsys.readouterr()
    assert main(["eval", str(out), str(arm_file), "--json"]) == 0
    scores = json.loads(capsys.readouterr().out)
    assert scores["accuracy"] > 0.8 and scores["epe"] < 1.5
    assert 0.5 < scores["decidable_fraction"] <= 1 and scores["decidable_accuracy"] >= scores["accuracy"] - 0.05
    assert main(["eval", str(out), str(arm_file)]) == 0
    assert "decided voxels" in capsys.readouterr().out


@pytest.mark.slow
def test_fit_can_start_from_a_previous_result(arm_file, tmp_path, capsys):
    first = tmp_path / "first.npz"
    assert main(["fit", str(arm_file), "--parts", "3", "--out", str(first), "--quiet"]) == 0
    again = tmp_path / "again.npz"
    assert main(["fit", str(arm_file), "--parts", "3", "--out", str(again), "--quiet", "--start", str(first)]) == 0
    capsys.readouterr()
    assert main(["eval", str(again), str(arm_file), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["accuracy"] > 0.8
    with np.load(again) as r:
        assert json.loads(str(r["timings_json"]))["start"] < 0.1  # no automatic start ran
    assert main(["fit", str(arm_file), "--parts", "2", "--out", str(tmp_path / "x.npz"), "--start", str(first)]) == 2
    assert "has 3 parts but --parts is 2" in capsys.readouterr().err
    shifted = tmp_path / "shifted.npz"
    arrays = dict(np.load(arm_file))
    arrays["origin"] = arrays["origin"] + 1.0
    np.savez(shifted, **arrays)
    assert main(["fit", str(shifted), "--parts", "3", "--out", str(tmp_path / "x.npz"), "--start", str(first)]) == 2
    assert "is on another grid" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.slow
def test_progress_bar_goes_to_stderr(arm_file, tmp_path):
    p = run("fit", str(arm_file), "-R", "3", "--out", str(tmp_path / "r.npz"), "--set", "em.iterations=1")
    assert p.returncode == 0, p.stderr
    assert "artiseg fit" in p.stderr and "wrote" in p.stdout


def _write(path, **arrays):
    np.savez(path, **arrays)
    return str(path)


def _bad_cases(tmp, arm):
    vol = np.load(arm)["volumes"][:5]
    return {
        "missing key": (_write(tmp / "a.npz", volume=vol), "has no key 'volumes'.*did you mean 'volume'"),
        "wrong ndim": (_write(tmp / "b.npz", volumes=vol[0]), "4 dimensions"),
        "NaN": (_write(tmp / "c.npz", volumes=np.where(vol, np.nan, 0.0)), "NaN"),
        "negative": (_write(tmp / "d.npz", volumes=-vol.astype(float)), ">= 0"),
        "empty": (_write(tmp / "e.npz", volumes=np.zeros_like(vol)), "no object voxel"),
        "full": (_write(tmp / "f.npz", volumes=np.ones_like(vol)), "completely full"),
        "spacing": (_write(tmp / "g.npz", volumes=vol, spacing=np.array([1.0, -1.0, 1.0])), "positive"),
        "unreadable": (str((tmp / "h.npz").write_bytes(b"not a zip") and tmp / "h.npz"), "is not an .npz archive"),
        "absent": (str(tmp / "none.npz"), "does not exist"),
    }


@pytest.mark.parametrize(
    "case", ["missing key", "wrong ndim", "NaN", "negative", "empty", "full", "spacing", "unreadable", "absent"]
)
@pytest.mark.slow
def test_bad_input_exits_2_with_one_line_and_writes_nothing(case, arm_file, tmp_path, capsys):
    path, pattern = _bad_cases(tmp_path, arm_file)[case]
    out = tmp_path / "out" / "result.npz"
    p = (run if case == "NaN" else functools.partial(run_here, capsys))("fit", path, "--parts", "3", "--out", str(out),
                                                                       "--quiet")  # fmt: skip
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("artiseg: error:"), p.stderr
    import re

    assert re.search(pattern, lines[0]), lines[0]
    assert not out.exists()


@pytest.mark.parametrize(
    "extra, pattern",
    [
        (["--parts", "0"], "parts must be >= 1"),
        (["--parts", "5000"], "use fewer parts"),
        (["--parts", "3", "--set", "em.iteratons=3"], "unknown option em.iteratons"),
        (["--parts", "3", "--set", "pose.optimizer=sgd"], "choose one of"),
        (["--parts", "3", "--config", "missing.toml"], "does not exist"),
        (["--parts", "3", "--device", "cuda:99"], "cuda|CUDA"),
        (["--parts", "x"], "give a whole number of parts, or auto"),
    ],
)
@pytest.mark.slow
def test_bad_options_exit_2(extra, pattern, arm_file, tmp_path, capsys):
    out = tmp_path / "r.npz"
    p = run_here(capsys, "fit", str(arm_file), "--out", str(out), "--quiet", *extra)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    import re

    assert re.search(pattern, lines[0]), lines[0]
    assert not out.exists()


@pytest.mark.slow
def test_eval_rejects_a_file_without_ground_truth(arm_file, tmp_path, capsys):
    p = run_here(capsys, "eval", str(arm_file), str(arm_file))
    assert p.returncode == 2 and "not an artiseg result" in p.stderr


@pytest.mark.slow
def test_demo_writes_result_picture_and_meshes(tmp_path):
    p = run("demo", "--out", str(tmp_path / "demo"), "--frames", "9", "--grid", "24", "--quiet")
    assert p.returncode == 0, p.stderr
    names = sorted(x.name for x in (tmp_path / "demo").iterdir())
    assert names == ["input.npz", "part_1.ply", "part_2.ply", "part_3.ply", "result.npz", "segmentation.png"]
    assert "voxel accuracy" in p.stdout


def test_fit_reads_a_npy_stack(arm_file, tmp_path):
    np.save(tmp_path / "v.npy", np.load(arm_file)["volumes"][::4])
    out = tmp_path / "r.npz"
    assert main(["fit", str(tmp_path / "v.npy"), "-R", "2", "--out", str(out), "--quiet"]) == 0
    with np.load(out) as r:
        assert r["poses"].shape == (6, 2, 4, 4)


@pytest.mark.slow
def test_carve_and_fit_from_silhouettes(tmp_path, monkeypatch):
    sil = tmp_path / "sil.npz"
    assert (
        main(
            ["synth", "arm", "--out", str(sil), "--frames", "9", "--grid", "24", "--cameras", "6", "--image-size", "64"]
        )
        == 0
    )
    vol = tmp_path / "hull.npz"
    assert main(["carve", str(sil), "--out", str(vol), "--quiet"]) == 0
    with np.load(vol) as v, np.load(sil) as s:
        assert v["volumes"].shape == (9, 24, 24, 24)
        assert bool((v["volumes"] >= s["volumes"]).all())  # the hull contains the object
    out = tmp_path / "r.npz"
    assert main(["fit", str(sil), "-R", "3", "--out", str(out), "--quiet"]) == 0
    with np.load(out) as r:
        assert r["poses"].shape == (9, 3, 4, 4)
    # which inputs get the hull-consistency term: silhouettes and --hulls, unless --set says otherwise
    seen = []
    import artiseg.core.fit as fit_module

    real = fit_module.fit

    def spy(*args, **kwargs):
        seen.append(kwargs["config"].model.hull_penalty)
        return real(*args, **kwargs)

    monkeypatch.setattr(fit_module, "fit", spy)  # the library function the command calls (imported as it runs)
    for extra, src in (([], sil), ([], vol), (["--hulls"], vol), (["--set", "model.hull_penalty=2.5"], sil)):
        assert main(["fit", str(src), "-R", "3", "--out", str(out), "--quiet", *extra]) == 0
    assert seen == [1.0, 0.0, 1.0, 2.5]


@pytest.mark.parametrize("extra, pattern", [(["--image-size", "0"], "--image-size must be 8 to 8192 pixels"),
                                            (["--image-size", "20000"], "--image-size must be 8 to 8192 pixels"),
                                            (["--cameras", "-2"], "--cameras must be 1 to 256 cameras"),
                                            (["--cameras", "0"], "--cameras must be 1 to 256 cameras")])  # fmt: skip
def test_bad_synthetic_cameras(extra, pattern, tmp_path, capsys):
    out = tmp_path / "s.npz"
    assert main(["synth", "arm", "--out", str(out), "--frames", "3", "--grid", "16", "--cameras", "4", *extra]) == 2
    assert pattern in capsys.readouterr().err and not out.exists()
    assert main(["synth", "arm", "--out", str(out), "--frames", "3", "--grid", "16", "--image-size", "64"]) == 2
    assert "no --cameras were asked for" in capsys.readouterr().err and not out.exists()


def test_staggered_is_for_robots(tmp_path, capsys):
    out = tmp_path / "s.npz"
    assert main(["synth", "arm", "--out", str(out), "--frames", "3", "--grid", "16", "--staggered"]) == 2
    assert "--staggered: synth robot only" in capsys.readouterr().err and not out.exists()


def test_a_grid_too_large_for_memory_is_one_line(tmp_path, capsys):
    sil = tmp_path / "sil.npz"
    assert main(["synth", "arm", "--out", str(sil), "--frames", "3", "--grid", "16", "--cameras", "4",
                 "--image-size", "32"]) == 0  # fmt: skip
    with np.load(sil) as s:
        arrays = dict(s)
    arrays["resolution"] = np.array([100000, 100000, 100000])  # 1e15 voxels
    np.savez(sil, **arrays)
    capsys.readouterr()
    out = tmp_path / "hull.npz"
    for cmd in (["carve", str(sil), "--out", str(out)], ["fit", str(sil), "-R", "3", "--out", str(out), "--quiet"]):
        assert main(cmd) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "voxels a frame: the hulls of 3 frames alone take" in err[0], err
        assert "use a coarser resolution" in err[0]
    arrays["resolution"] = np.array([2**40] * 3)  # more voxels than an int64 counts
    np.savez(sil, **arrays)
    assert main(["carve", str(sil), "--out", str(out)]) == 2
    assert "use a coarser resolution" in capsys.readouterr().err
    assert not out.exists()


def test_other_runtime_errors_are_not_taken_for_memory(monkeypatch):
    import artiseg.cli.carve

    def boom(args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(artiseg.cli.carve, "run", boom)  # the parser binds the command when main builds it
    with pytest.raises(RuntimeError, match="a bug"):
        main(["carve", "x.npz", "--out", "y.npz"])


@pytest.mark.slow
def test_an_unwritable_output_is_one_line(tmp_path, capsys):
    (tmp_path / "dir.npz").mkdir()
    (tmp_path / "file").write_text("x")
    for out in (tmp_path / "dir.npz", tmp_path / "file" / "x.npz"):  # a folder in the way; a file as the folder
        p = run_here(capsys, "synth", "arm", "--out", str(out), "--frames", "3", "--grid", "16")
        assert p.returncode == 2
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("artiseg: error:"), p.stderr
    assert list((tmp_path / "dir.npz").iterdir()) == []


@pytest.mark.slow
def test_eval_scores_the_labels_of_a_fit_with_another_part_count(arm_file, tmp_path, capsys):
    out = tmp_path / "r2.npz"
    assert main(["fit", str(arm_file), "--parts", "2", "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["eval", str(out), str(arm_file), "--json"]) == 0
    scores = json.loads(capsys.readouterr().out)
    assert 0.3 < scores["accuracy"] < 1.0 and scores["epe"] is None
    assert "2 parts" in scores["epe_not_computed"] and "3 parts" in scores["epe_not_computed"]
    # what the scene's volumes decide is the truth's alone: scored whatever the result's part count
    assert 0.3 < scores["decidable_accuracy"] <= 1.0 and "decidable_not_computed" not in scores
    assert main(["eval", str(out), str(arm_file)]) == 0
    text = capsys.readouterr().out
    assert "mean EPE        not computed" in text and "decided voxels  0." in text


@pytest.mark.slow
def test_eval_refuses_ground_truth_poses_that_are_not_rigid(arm_file, tmp_path, capsys):
    out = tmp_path / "r.npz"
    assert main(["fit", str(arm_file), "--parts", "3", "--out", str(out), "--quiet"]) == 0
    arrays = dict(np.load(arm_file))
    arrays["gt_poses"] = arrays["gt_poses"].copy()
    arrays["gt_poses"][3, 1, :3, :3] *= 2.0  # scaled: the EPE against it would be a number of nothing
    np.savez(tmp_path / "gt.npz", **arrays)
    capsys.readouterr()
    assert main(["eval", str(out), str(tmp_path / "gt.npz")]) == 2
    assert "gt.npz: gt_poses[3, 1] is not a rigid motion" in capsys.readouterr().err


@pytest.mark.slow
def test_files_that_are_not_npz_archives_are_named_as_such(arm_file, tmp_path, capsys):
    (tmp_path / "junk.npz").write_text("not an archive")
    np.save(tmp_path / "one.npy", np.zeros(3))
    cases = [
        (["eval", str(tmp_path / "junk.npz"), str(arm_file)], "is not an .npz archive"),
        (["eval", str(tmp_path / "one.npy"), str(arm_file)], "holds a single array (.npy)"),
        (["fit", str(arm_file), "--parts", "3", "--out", str(tmp_path / "r.npy")], "must end in .npz"),
    ]
    for args, message in cases:
        p = run_here(capsys, *args)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and message in p.stderr, p.stderr
    assert not (tmp_path / "r.npy").exists()
    # an .npy whose last bytes look like a zip's end record still reads as a single array, not a traceback
    np.save(tmp_path / "tail.npy", np.frombuffer(b"x" * 10 + b"PK\x05\x06" + b"\0" * 18, np.uint8))
    p = run_here(capsys, "eval", str(tmp_path / "tail.npy"), str(arm_file))
    assert p.returncode == 2 and "single array" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_outputs_are_checked_before_the_work_and_never_replace_an_input(arm_file, tmp_path, capsys, monkeypatch):

    def boom(*args, **kwargs):
        raise AssertionError("the fit ran before the output was checked")

    import artiseg.core.fit

    monkeypatch.setattr(artiseg.core.fit, "fit", boom)  # the commands import it when they run
    before = arm_file.read_bytes()
    (tmp_path / "afile").write_text("x")
    (tmp_path / "demo").mkdir()
    (tmp_path / "demo" / "part_2.ply").mkdir()  # a folder where the demo would write a mesh
    cases = [
        (["fit", str(arm_file), "--parts", "3", "--out", str(arm_file)], "would replace the input"),
        (["fit", str(arm_file), "--parts", "3", "--out", str(tmp_path / "afile" / "r.npz")], "is a file, not a folder"),
        (
            ["fit", str(arm_file), "--parts", "3", "--out", str(tmp_path / "r.npz"), "--subsamples", "2"],
            "carving options, but",
        ),
        (["carve", str(arm_file), "--out", str(arm_file)], "would replace the input"),
        (["demo", "--out", str(tmp_path / "demo"), "--frames", "5", "--grid", "16"], "a folder is in the way"),
        (["demo", "--out", str(tmp_path / "afile")], "is a file; the demo writes a folder"),
    ]
    for args, message in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("artiseg: error:") and message in err[0], (args, err)
    assert arm_file.read_bytes() == before
    assert sorted(p.name for p in (tmp_path / "demo").iterdir()) == ["part_2.ply"]
    assert not (tmp_path / "r.npz").exists()


def test_a_demo_that_fails_on_the_way_leaves_its_folder_as_it_was(tmp_path, capsys, monkeypatch):
    import artiseg.export.figures

    out = tmp_path / "demo"
    out.mkdir()
    (out / "notes.txt").write_text("mine")

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(artiseg.export.figures, "save_png", broken)  # after result.npz and input.npz are written
    assert main(["demo", "--out", str(out), "--frames", "5", "--grid", "16", "--quiet"]) == 2
    assert "No space left" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["notes.txt"]  # no result.npz, no hidden stage left behind


@pytest.mark.slow
def test_misnamed_and_mismatched_files_are_one_line(arm_file, tmp_path, capsys):
    import shutil

    shutil.copy(arm_file, tmp_path / "arm.npy")  # an .npz archive under an .npy name
    (tmp_path / "cut.npy").write_bytes(arm_file.read_bytes()[:100])  # a truncated zip
    shutil.copy(arm_file, tmp_path / "ARM.NPZ")
    other = dict(np.load(arm_file))
    other["spacing"] = other["spacing"] * 2.0
    np.savez(tmp_path / "other.npz", **other)
    result = tmp_path / "r.npz"
    assert main(["fit", str(tmp_path / "ARM.NPZ"), "--parts", "3", "--out", str(result), "--quiet",
                 "--set", "em.iterations=1"]) == 0  # an upper-case suffix is still an .npz  # fmt: skip
    capsys.readouterr()
    cases = [
        (["fit", str(tmp_path / "arm.npy"), "--parts", "3", "--out", str(tmp_path / "x.npz")], "name it .npz"),
        (["fit", str(tmp_path / "cut.npy"), "--parts", "3", "--out", str(tmp_path / "x.npz")], "is a zip archive"),
        (["eval", str(result), str(tmp_path / "other.npz")], "not on the same grid"),
        (["export", str(result), "--out", str(tmp_path / "e1"), "--mesh-format", ","], "names no format"),
        (["export", str(result), "--out", str(tmp_path / "e2"), "--decimate", "0"], "--decimate must be"),
        (["export", str(result), "--out", str(tmp_path / "e3"), "--smooth", "-1"], "--smooth must be"),
    ]
    for args, message in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("artiseg: error:") and message in err[0], (args, err)
    assert not any((tmp_path / n).exists() for n in ("x.npz", "e1", "e2", "e3"))


@pytest.mark.slow
def test_library_warnings_are_one_line_on_the_command_line(arm_file, tmp_path):
    vol = np.load(arm_file)["volumes"][:5]
    np.savez(tmp_path / "f01.npz", volumes=(vol > 0).astype(np.float32))  # occupancy stored as float 0/1
    p = run("fit", str(tmp_path / "f01.npz"), "--parts", "2", "--out", str(tmp_path / "r.npz"), "--quiet",
            "--set", "em.iterations=1")  # fmt: skip
    assert p.returncode == 0, p.stderr
    lines = p.stderr.strip().splitlines()  # one line a warning (5 frames may also leave parts not told apart)
    assert lines[0].startswith("artiseg: warning: float volumes"), p.stderr
    assert all(line.startswith("artiseg: warning: ") for line in lines), p.stderr
    assert len(lines) == 1 or "does not tell apart" in lines[1] and len(lines) == 2, p.stderr


def test_verbose_goes_before_or_after_the_command():
    from artiseg.cli import build_parser

    parse = build_parser().parse_args
    assert parse(["fit", "x.npz", "--parts", "2", "--out", "y.npz", "-v"]).verbose == 1
    assert parse(["-vv", "fit", "x.npz", "--parts", "2", "--out", "y.npz"]).verbose == 2
    assert parse(["fit", "x.npz", "--parts", "2", "--out", "y.npz"]).verbose == 0


def test_logged_warnings_are_one_line_and_a_scalar_spacing_is_the_same_grid(tmp_path, capsys):
    vol = np.zeros((3, 12, 12, 12), bool)
    vol[:, 3:9, 3:9, 3:9] = True
    labels = np.zeros((12, 12, 12), np.int64)
    labels[3:9, 3:9, 3:9] = 1
    np.savez(tmp_path / "v.npz", volumes=vol, spacing=np.float64(2.0), origin=0.0, gt_labels=labels)
    result = tmp_path / "r.npz"
    args = ["fit", str(tmp_path / "v.npz"), "--parts", "1", "--out", str(result), "--quiet"]
    assert main([*args, "--set", "model.hull_final=strict"]) == 0  # strict without the hull term: a logged warning
    err = capsys.readouterr().err.strip().splitlines()
    assert err and all(line.startswith("artiseg: warning: ") for line in err), err
    assert main(["eval", str(result), str(tmp_path / "v.npz")]) == 0  # spacing 2 stored as one number
    assert "voxel accuracy  1.0000" in capsys.readouterr().out


@pytest.mark.parametrize("error", [MemoryError(), RuntimeError("DefaultCPUAllocator: can't allocate memory")])
def test_running_out_of_memory_is_one_line(tmp_path, capsys, monkeypatch, error):
    # a grid that passes the size check but not the fit: the allocation failure becomes one line, exit 2

    arm = tmp_path / "arm.npz"
    assert main(["synth", "arm", "--out", str(arm), "--frames", "3", "--grid", "16"]) == 0

    def fail(*args, **kwargs):
        raise error

    import artiseg.core.fit

    monkeypatch.setattr(artiseg.core.fit, "fit", fail)  # the library function the command calls
    capsys.readouterr()
    assert main(["fit", str(arm), "-R", "3", "--out", str(tmp_path / "r.npz"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("artiseg: error: out of memory"), err
    assert not (tmp_path / "r.npz").exists()
