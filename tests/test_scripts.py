"""The benchmark scripts run end to end on tiny cases and write what they promise (their figures are not tested:
the benchmarks measure them at full size)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"

pytestmark = pytest.mark.slow  # each runs a benchmark script in a child process


def run(script, *args):
    p = subprocess.run([sys.executable, str(SCRIPTS / script), *args], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout


def test_bench_writes_its_figures(tmp_path):
    out = tmp_path / "bench.json"
    text = run("bench.py", "--grid", "24", "--frames", "9", "--json", str(out))
    data = json.loads(out.read_text())
    r = data["runs"]["default"]
    assert 0.5 < r["accuracy"] <= 1 and 0 <= r["epe"] < 3 and r["wall_s"] > 0 and r["peak_rss_mb"] > 0
    assert 0 < r["peak_sampled_mb"] <= r["peak_rss_mb"] + 1 and r["peak_after_log"]  # the fit's peak, and when
    assert "issue 2 targets" in text and data["machine"]


def test_bench_suite_writes_json_and_markdown(tmp_path):
    js, md = tmp_path / "suite.json", tmp_path / "suite.md"
    run("bench_suite.py", "--cases", "arm", "--grid", "24", "--frames", "9", "--cameras", "6", "--json", str(js),
        "--markdown", str(md))  # fmt: skip
    rows = json.loads(js.read_text())["rows"]
    assert [r["case"] for r in rows] == ["arm, exact volumes", "arm, carved from 6 cameras"]
    assert all("error" not in r and 0 < r["accuracy"] <= 1 and "from_truth" in r for r in rows)
    assert rows[1]["phantom_absorbed"] is not None and rows[0].get("phantom_absorbed") is None
    assert all(0 < r["decidable_fraction"] <= 1 and 0 <= r["decidable_accuracy"] <= 1 for r in rows)
    assert all(0 <= r["from_truth"]["decidable_accuracy"] <= 1 for r in rows)
    table = md.read_text().splitlines()
    assert table[0].startswith("| case |") and len([line for line in table if line.startswith("| arm")]) == 2


def _script(name):
    """The script ``scripts/<name>.py`` as a module, its ``main`` not run."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _suite():
    return _script("bench_suite")


def run_here(monkeypatch, name, *args):
    """``scripts/<name>.py ARGS`` in this process (a child would spend 5 s importing torch and trimesh again):
    for a script that fits in its own process, unlike bench.py and bench_suite.py, which start children."""
    module = _script(name)
    monkeypatch.setattr(sys, "argv", [f"{name}.py", *map(str, args)])
    assert module.main() == 0


def test_bench_suite_spread_over_motion_seeds(monkeypatch, capsys):
    # the spread's bookkeeping, without the fits (the end-to-end run of the suite is the test above): every robot
    # row again with seeds 1..N-1 and the same options, a failed seed said and left out, NaN scores skipped
    import argparse

    suite = _suite()
    calls = []

    def fake_run(args, from_truth):
        calls.append(args)
        seed = int(args[args.index("--seed") + 1])
        if seed == 2:
            return {"error": "exit 1: boom"}
        return {"accuracy": 0.5 + 0.1 * seed, "object_accuracy": 0.9, "epe": float("nan"),
                "decidable_fraction": 0.8, "decidable_accuracy": 0.7 + 0.1 * seed}  # fmt: skip

    monkeypatch.setattr(suite, "run", fake_run)
    row = {"case": "xarm6, carved from 6 cameras", "frames": 5, "accuracy": 0.6, "object_accuracy": 0.8,
           "epe": float("nan"), "decidable_fraction": 0.6, "decidable_accuracy": 0.9}  # fmt: skip
    arm = {"case": "arm, exact volumes", "frames": 5}
    args = argparse.Namespace(seeds=4, grid=24, cameras=6)
    (out,) = suite._spread([arm, row, {"case": "panda, exact volumes", "error": "x"}], args)
    assert [c[c.index("--seed") + 1] for c in calls] == ["1", "2", "3"]  # the arm and the failed row: no seeds
    assert all(c[:2] == ["--robot", "xarm6"] and "--cameras" in c and "24" in c for c in calls)
    assert out["seeds"] == 3 and out["errors"] == ["seed 2: exit 1: boom"]
    assert out["accuracy"]["all"] == [0.6, 0.6, 0.8] and out["accuracy"]["min"] == 0.6
    assert abs(out["accuracy"]["mean"] - 2.0 / 3) < 1e-12 and out["accuracy"]["max"] == 0.8
    assert np.isnan(out["epe"]["mean"])  # no case has an EPE: NaN, not an error
    text = capsys.readouterr().out
    assert "| motion seeds |" in text and "xarm6, carved from 6 cameras: seed 2: exit 1: boom" in text


def test_bench_suite_says_why_a_case_failed():
    suite = _suite()
    r = suite.run(["--robot", "no_such_robot"], from_truth=False)
    assert r["error"].startswith("exit 1: ") and "unknown robot 'no_such_robot'" in r["error"]


@pytest.mark.parametrize("cameras", [[], ["--cameras", "6"]])
def test_bench_kinematics_writes_every_true_joint(tmp_path, monkeypatch, cameras):
    out = tmp_path / "kin.json"
    refine = [] if cameras else ["--refine"]
    run_here(monkeypatch, "bench_kinematics", "--grid", "24", "--frames", "9", *cameras, *refine, "--json", out)
    (case,) = json.loads(out.read_text())
    assert case["case"] == "arm" and len(case["joints"]) == 2 and 0 <= case["types_right"] <= 2
    assert case["cameras"] == (6 if cameras else 0)
    if refine:  # the same joints, refitted to the volumes: scored alike, and the data term no worse
        f = case["refined"]
        assert [(j["parent"], j["child"], j["type"]) for j in f["joints"]] == [
            (j["parent"], j["child"], j["type"]) for j in case["joints"]
        ]
        assert f["loss"] < 0.97 * f["loss_start"] and f["loss_free"] > 0 and f["epe"] >= 0 and f["epe_free"] >= 0
    else:
        assert "refined" not in case


def test_bench_kinematics_from_the_truth_scores_the_joint_fits_alone(tmp_path, monkeypatch, capsys):
    out = tmp_path / "kin.json"
    run_here(monkeypatch, "bench_kinematics", "--grid", "24", "--frames", "9", "--from-truth", "--json", out)
    (case,) = json.loads(out.read_text())
    assert case["from_truth"] and case["types_right"] == 2 and case["tree_edit_distance"] == 0
    assert all(j["position_voxel"] < 0.01 and j["axis_deg"] < 0.1 for j in case["joints"])
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        run_here(monkeypatch, "bench_kinematics", "--from-truth", "--cameras", "6")
    assert stop.value.code == 2 and "leave out --cameras" in capsys.readouterr().err


def test_bench_starts_scores_both_starts_and_every_rule(tmp_path):
    js, md = tmp_path / "starts.json", tmp_path / "starts.md"
    run("bench_starts.py", "--cases", "arm24", "chain3@1", "--jobs", "1", "--json", str(js), "--markdown", str(md))
    rows = json.loads(js.read_text())
    assert [r["scene"] for r in rows] == ["arm24", "chain3@1"]
    for r in rows:
        staged, clusters = r["staged"], r["clusters"]
        assert all(0 < s["accuracy"] <= 1 and 0 <= s["decided_accuracy"] <= 1 for s in (staged, clusters))
        kept = "clusters" if clusters["decided_share"] > staged["decided_share"] else "staged"
        assert r["winner"] == kept  # the start init.method=best kept is the one whose fit decides more voxels
    table = md.read_text()
    assert "| arm24 |" in table and "| decided share (default) |" in table and "| staged alone |" in table
    bad = subprocess.run([sys.executable, str(SCRIPTS / "bench_starts.py"), "--cases", "nothing"],
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode == 2 and "unknown scene 'nothing'" in bad.stderr


def test_bench_fast_fits_every_case_at_every_track_step(tmp_path):
    js = tmp_path / "fast.json"
    run("bench_fast.py", "--cases", "armx9", "--grid", "24", "--steps", "0", "4", "--jobs", "1", "--json", str(js))
    rows = json.loads(js.read_text())
    assert [(r["case"], r["step"]) for r in rows] == [("armx9", 0.0), ("armx9", 4.0)]
    assert all(0 < r["accuracy"] <= 1 and 0 <= r["decided_accuracy"] <= 1 and r["epe"] >= 0 for r in rows)
    bad = subprocess.run([sys.executable, str(SCRIPTS / "bench_fast.py"), "--cases", "armxx"],
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode == 2 and "case 'armxx'" in bad.stderr
