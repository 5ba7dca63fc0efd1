"""Exports: CSV, animated glTF (parsed back, and through trimesh), URDF (through yourdfpy), the CLI."""

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from kornia.geometry.conversions import rotation_matrix_to_axis_angle
from PIL import Image

import artiseg
from artiseg.cli import main
from artiseg.errors import InputError
from artiseg.export import (
    ball_euler,
    ball_euler_path,
    joint_values,
    motion_table,
    write_glb,
    write_motion_csv,
    write_urdf,
)
from artiseg.export.meshes import part_meshes
from artiseg.kinematics import kinematic_tree

T = 11


@pytest.fixture(scope="module")
def arm_model():
    arm = artiseg.make_arm(frames=T, grid=32)
    posterior = torch.nn.functional.one_hot(arm.labels, 4).permute(3, 0, 1, 2).float()
    meshes = part_meshes(posterior, arm.spacing, arm.origin)
    tree = kinematic_tree(arm.poses, arm.labels, arm.spacing, arm.origin)
    return arm, meshes, tree


def test_meshes_are_watertight_in_world_units(arm_model):
    arm, meshes, _ = arm_model
    for i, mesh in enumerate(meshes, start=1):
        assert mesh.is_watertight
        assert abs(mesh.volume - float((arm.labels == i).sum())) / float((arm.labels == i).sum()) < 0.15


def test_smoothing_and_decimation(arm_model):
    arm, meshes, _ = arm_model
    posterior = torch.nn.functional.one_hot(arm.labels, 4).permute(3, 0, 1, 2).float()
    light = part_meshes(posterior, arm.spacing, arm.origin, keep=0.4)
    smooth = part_meshes(posterior, arm.spacing, arm.origin, smooth=5, keep=0.4)
    for full, small, soft in zip(meshes, light, smooth, strict=True):
        assert len(small.faces) <= 0.45 * len(full.faces) and small.is_watertight and soft.is_watertight
        assert abs(small.volume - full.volume) / full.volume < 0.02  # decimation keeps the shape
        assert np.abs(small.bounds - full.bounds).max() < 0.5
        assert abs(soft.volume - full.volume) / full.volume < 0.15  # Taubin shrinks the 32^3 hand by ~11 %
    with pytest.raises(artiseg.InputError, match=r"keep must be a fraction of the faces in \(0, 1\]"):
        part_meshes(posterior, arm.spacing, arm.origin, keep=0.0)


def test_taubin_smoothing_moves_the_staircase():
    labels = torch.zeros(12, 12, 12, dtype=torch.long)
    labels[3:9, 3:9, 3:9] = 1
    posterior = torch.nn.functional.one_hot(labels, 2).permute(3, 0, 1, 2).float()
    unit, zero = torch.ones(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    (plain,) = part_meshes(posterior, unit, zero)
    (soft,) = part_meshes(posterior, unit, zero, smooth=10)
    assert soft.is_watertight and len(soft.vertices) == len(plain.vertices)
    assert np.abs(soft.vertices - plain.vertices).max() > 0.05 and soft.area < plain.area  # the corners round off


def test_decimation_keeps_a_closed_mesh_closed():
    # four overlapping boxes: fast-simplification's default leaves edges shared by four faces at half the faces
    from artiseg.export.meshes import decimate

    g = torch.Generator().manual_seed(0)
    labels = torch.zeros(18, 18, 18, dtype=torch.long)
    for _ in range(4):
        lo, size = torch.randint(2, 10, (3,), generator=g), torch.randint(2, 6, (3,), generator=g)
        labels[lo[0] : lo[0] + size[0], lo[1] : lo[1] + size[1], lo[2] : lo[2] + size[2]] = 1
    posterior = torch.nn.functional.one_hot(labels, 2).permute(3, 0, 1, 2).float()
    unit, zero = torch.ones(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    (full,) = part_meshes(posterior, unit, zero)
    assert full.is_watertight and not full.simplify_quadric_decimation(percent=0.5).is_watertight
    simple = decimate(full, 0.5)
    assert simple.is_watertight and 0.4 * len(full.faces) <= len(simple.faces) <= 0.6 * len(full.faces)
    assert abs(simple.volume - full.volume) / full.volume < 0.05
    (half,) = part_meshes(posterior, unit, zero, keep=0.5)
    assert half.is_watertight and len(half.faces) == len(simple.faces)


def test_motion_csv(arm_model, tmp_path):
    arm, _, _ = arm_model
    rows = motion_table(arm.poses)
    assert rows.shape == (T * 3, 9)
    assert np.allclose(np.linalg.norm(rows[:, 2:6], axis=1), 1.0)
    assert np.allclose(rows[rows[:, 0] == 0, 2], 1.0)  # identity at frame 0
    text = write_motion_csv(tmp_path / "m.csv", arm.poses).read_text().splitlines()
    assert text[0] == "frame,part,qw,qx,qy,qz,tx,ty,tz" and len(text) == T * 3 + 1


def read_glb(path):
    data = path.read_bytes()
    magic, version, length = struct.unpack("<4sII", data[:12])
    assert magic == b"glTF" and version == 2 and length == len(data)
    n, kind = struct.unpack("<I4s", data[12:20])
    assert kind == b"JSON"
    doc = json.loads(data[20 : 20 + n])
    m, kind2 = struct.unpack("<I4s", data[20 + n : 28 + n])
    assert kind2 == b"BIN\x00"
    return doc, data[28 + n : 28 + n + m]


def test_glb_animation_round_trip(arm_model, tmp_path):
    arm, meshes, _ = arm_model
    path = write_glb(tmp_path / "m.glb", meshes, arm.poses, fps=10)
    doc, blob = read_glb(path)
    assert len(doc["nodes"]) == 3 and len(doc["animations"][0]["channels"]) == 6
    # decode the translation track of part 3 and compare with the poses
    ch = next(c for c in doc["animations"][0]["channels"] if c["target"] == {"node": 2, "path": "translation"})
    acc = doc["accessors"][doc["animations"][0]["samplers"][ch["sampler"]]["output"]]
    view = doc["bufferViews"][acc["bufferView"]]
    track = np.frombuffer(blob[view["byteOffset"] : view["byteOffset"] + view["byteLength"]], dtype=np.float32).reshape(
        -1, 3
    )
    assert np.allclose(track, arm.poses[:, 2, :3, 3].numpy(), atol=1e-4)
    times = doc["accessors"][doc["animations"][0]["samplers"][0]["input"]]
    assert times["count"] == T and times["max"] == [pytest.approx((T - 1) / 10)]
    scene = trimesh.load(path)
    assert len(scene.geometry) == 3
    assert sorted(len(g.vertices) for g in scene.geometry.values()) == sorted(len(m.vertices) for m in meshes)


@pytest.fixture
def urdf_robot(arm_model, tmp_path):
    """The arm's URDF as written and loaded by yourdfpy: ``(robot, joint values)``."""
    yourdfpy = pytest.importorskip("yourdfpy")
    _, meshes, tree = arm_model
    path = write_urdf(tmp_path, tree, meshes)
    return yourdfpy.URDF.load(str(path), mesh_dir=str(tmp_path)), joint_values(tree)


def test_urdf_loads_and_reproduces_the_poses(arm_model, urdf_robot, tmp_path):
    arm, meshes, tree = arm_model
    robot, values = urdf_robot
    assert sorted(robot.actuated_joint_names) == sorted(values)

    def link_poses(t):
        robot.update_cfg({k: float(v[t]) for k, v in values.items()})
        return [torch.from_numpy(np.array(robot.get_transform(f"part_{k}", "part_1"))) for k in (1, 2, 3)]

    rest = link_poses(0)
    for t in (0, T // 2, T - 1):
        for k, pose in enumerate(link_poses(t)):
            predicted = tree.root_poses[t] @ pose @ torch.linalg.inv(rest[k])
            assert torch.allclose(predicted, arm.poses[t, k], atol=1e-6)
    assert (tmp_path / "joint_values.csv").read_text().startswith("frame,joint_1_2,joint_2_3")


def test_ball_euler_round_trip():
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    vec = torch.tensor([[0.3, -0.2, 0.5]], dtype=torch.float64)
    a, b, c = ball_euler(vec)[0]

    def rot(axis, angle):
        v = torch.zeros(1, 3, dtype=torch.float64)
        v[0, axis] = angle
        return axis_angle_to_rotation_matrix(v)[0]

    assert torch.allclose(rot(0, a) @ rot(1, b) @ rot(2, c), axis_angle_to_rotation_matrix(vec)[0], atol=1e-12)


@pytest.fixture(scope="module")
def result_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    arm = d / "arm.npz"
    assert main(["synth", "arm", "--out", str(arm), "--frames", "21", "--grid", "32"]) == 0
    assert main(["fit", str(arm), "-R", "3", "--out", str(d / "r.npz"), "--quiet"]) == 0
    return d / "r.npz"


@pytest.mark.slow
def test_cli_export_writes_everything(result_file, tmp_path):
    out = tmp_path / "exp"
    assert main(["export", str(result_file), "--out", str(out), "--mesh-format", "ply,obj,glb", "--smooth", "3",
                 "--decimate", "0.5"]) == 0  # fmt: skip
    names = {p.name for p in out.iterdir()}
    assert {"artiseg_model.urdf", "motion.glb", "motion.csv", "kinematics.json", "joints.png", "motion.gif",
            "segmentation.png", "joint_values.csv", "root_poses.csv", "part_1.ply", "part_2.obj", "part_3.glb",
            "motion.npz"} <= names  # fmt: skip
    arrays = np.load(out / "motion.npz")
    poses = artiseg.FitResult.load(result_file).poses.numpy()
    assert np.allclose(arrays["poses"], poses) and np.allclose(arrays["translation"], poses[..., :3, 3])
    table = np.loadtxt(out / "motion.csv", delimiter=",", skiprows=1)
    assert np.allclose(arrays["quaternion"].reshape(-1, 4), table[:, 2:6], atol=1e-8)
    values = np.genfromtxt(out / "joint_values.csv", delimiter=",", names=True)
    for name in values.dtype.names[1:]:
        assert np.allclose(arrays[name], values[name], atol=1e-8)
    summary = json.loads((out / "kinematics.json").read_text())
    assert len(summary["joints"]) == 2 and all(
        j["type"] in ("hinge", "ball", "slider", "rigid") for j in summary["joints"]
    )
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging folder left


@pytest.mark.slow
def test_cli_export_forced_joint_type(result_file, tmp_path, capsys, caplog):
    summary = json.loads((_export(result_file, tmp_path / "free", []) / "kinematics.json").read_text())
    child = summary["joints"][0]["child"]
    capsys.readouterr()
    out = _export(result_file, tmp_path / "forced", ["--joint", f"{child}=slider"])
    joints = {j["child"]: j for j in json.loads((out / "kinematics.json").read_text())["joints"]}
    assert joints[child]["type"] == "slider"
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any("a slider joint between parts" in m and "does not fit" in m for m in warned), warned  # arm: hinges
    root = summary["root"]
    for args, message in (
        (["--joint", "9=hinge"], "parts are 1..3"),
        (["--joint", "two=hinge"], "--joint expects PART=TYPE"),
        (["--joint", f"{child}=screw"], "unknown joint type 'screw'"),
        (["--joint", f"{root}=hinge"], f"part {root} is the root"),
        (["--root", "7"], "root part 7 does not exist"),
        (["--joint", f"{child}=hinge", "--joint", f"{child}=ball"], f"--joint names part {child} twice"),
    ):
        assert main(["export", str(result_file), "--out", str(tmp_path / "bad"), *args]) == 2
        assert message in capsys.readouterr().err
        assert not (tmp_path / "bad").exists()


def test_cli_export_checks_the_tree_options_before_building_meshes(result_file, tmp_path, monkeypatch, capsys):
    import artiseg.export.model

    def no_meshes(*args, **kwargs):
        raise AssertionError("meshes built before the options were checked")

    monkeypatch.setattr(artiseg.export.model, "part_meshes", no_meshes)
    assert main(["export", str(result_file), "--out", str(tmp_path / "x"), "--root", "7"]) == 2
    assert "root part 7 does not exist: the parts are 1..3 (the tree's root and joints)" in capsys.readouterr().err


def test_cli_export_killed_midway_leaves_nothing(result_file, tmp_path, monkeypatch, capsys):
    import os
    import signal

    import artiseg.export.model

    def killed(*args, **kwargs):  # `kill PID` while the export is under way
        os.kill(os.getpid(), signal.SIGTERM)

    if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        pytest.skip("SIGTERM has a handler in this test process: artiseg leaves it alone")
    monkeypatch.setattr(artiseg.export.model, "write_glb", killed)
    assert main(["export", str(result_file), "--out", str(tmp_path / "x")]) == 143
    assert "terminated; no file is left half written" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # neither the folder nor its hidden staging folder
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the default action is back


def test_cli_leaves_a_host_programs_sigterm_handler_alone(result_file, tmp_path, monkeypatch):
    import signal

    import artiseg.export.model

    def host(signum, frame):  # pragma: no cover - never called
        pass

    seen, real = [], artiseg.export.model.write_glb

    def write_glb(*args, **kwargs):
        seen.append(signal.getsignal(signal.SIGTERM))
        return real(*args, **kwargs)

    monkeypatch.setattr(artiseg.export.model, "write_glb", write_glb)
    before = signal.signal(signal.SIGTERM, host)
    try:
        assert main(["export", str(result_file), "--out", str(tmp_path / "x")]) == 0
        assert seen == [host] and signal.getsignal(signal.SIGTERM) is host  # during the export and after
    finally:
        signal.signal(signal.SIGTERM, before)


def _export(result_file, out, extra):
    assert main(["export", str(result_file), "--out", str(out), *extra]) == 0
    return out


def test_cli_export_bad_input(result_file, tmp_path, capsys):
    arrays = dict(np.load(result_file))
    del arrays["poses"]
    np.savez(tmp_path / "old.npz", **arrays)
    assert main(["export", str(tmp_path / "old.npz"), "--out", str(tmp_path / "a")]) == 2
    assert "missing key(s) poses" in capsys.readouterr().err
    arrays = dict(np.load(result_file))
    arrays["labels"] = np.where(arrays["labels"] == 3, 2, arrays["labels"])
    np.savez(tmp_path / "gap.npz", **arrays)
    assert main(["export", str(tmp_path / "gap.npz"), "--out", str(tmp_path / "b")]) == 2
    assert "part(s) [3] have no voxels" in capsys.readouterr().err
    arrays = dict(np.load(result_file))
    arrays["poses"] = arrays["poses"][:, :2]
    np.savez(tmp_path / "few.npz", **arrays)
    assert main(["export", str(tmp_path / "few.npz"), "--out", str(tmp_path / "e")]) == 2
    assert "2, 4, 4) hold 2 parts but posterior (4, " in capsys.readouterr().err
    assert main(["export", str(result_file), "--out", str(tmp_path / "c"), "--mesh-format", "fbx"]) == 2
    assert main(["export", str(result_file), "--out", str(tmp_path / "d"), "--decimate", "1.5"]) == 2
    assert "--decimate must be the fraction of faces to keep" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in "abcde")
    (tmp_path / "afile").write_text("kept")
    assert main(["export", str(result_file), "--out", str(tmp_path / "afile" / "sub")]) == 2
    assert "afile is a file, not a folder" in capsys.readouterr().err


def test_cli_export_and_demo_refuse_an_empty_out(result_file, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # "" is the working directory, which --overwrite would have emptied
    (tmp_path / "notes.txt").write_text("precious")
    for argv in (["export", str(result_file), "--out", "", "--overwrite"], ["demo", "--out", " "]):
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        assert exit_.value.code == 2 and "the output folder is empty text" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


@pytest.mark.slow
def test_cli_export_refines_the_joints_to_the_input(result_file, tmp_path, capsys):
    out = tmp_path / "refined"
    arm = result_file.parent / "arm.npz"
    assert main(["export", str(result_file), "--out", str(out), "--refine", str(arm)]) == 0
    assert f"joints refitted to {arm}" in capsys.readouterr().out
    summary = json.loads((out / "kinematics.json").read_text())
    d = summary["refit"]["data_term_voxel2"]
    assert d["refitted"] < 0.97 * d["tree_as_fitted"] and d["free_poses"] > 0  # the refit moved
    poses = np.load(out / "motion.npz")["poses"]
    table = np.loadtxt(out / "motion.csv", delimiter=",", skiprows=1)  # every motion file holds the refitted motion
    assert np.allclose(np.load(out / "motion.npz")["translation"].reshape(-1, 3), table[:, 6:9], atol=1e-6)
    free = artiseg.FitResult.load(result_file).poses.numpy()
    assert np.allclose(poses[0], np.eye(4)) and not np.allclose(poses, free)
    for j in summary["joints"]:  # the motion written is the tree's: a hinge's child turns about its one axis
        if j["type"] != "hinge":
            continue
        rel = np.linalg.inv(poses[:, j["parent"] - 1]) @ poses[:, j["child"] - 1]
        w = rotation_matrix_to_axis_angle(torch.from_numpy(rel[1:, :3, :3].copy())).numpy()
        big = np.linalg.norm(w, axis=1) > 0.05
        cos = np.abs(w[big] @ np.array(j["axis"])) / np.linalg.norm(w[big], axis=1)
        assert big.any() and cos.min() > 1 - 1e-6
    plain = json.loads((_export(result_file, tmp_path / "plain", []) / "kinematics.json").read_text())
    assert plain["refit"] is None
    yourdfpy = pytest.importorskip("yourdfpy")  # the URDF reproduces the written motion exactly, not up to residuals
    robot = yourdfpy.URDF.load(str(out / "artiseg_model.urdf"), mesh_dir=str(out))
    arrays = np.load(out / "motion.npz")
    root = int(arrays["root"])

    def link_poses(t):
        robot.update_cfg({k: float(arrays[k][t]) for k in robot.actuated_joint_names})
        return [np.array(robot.get_transform(f"part_{k}", f"part_{root}")) for k in (1, 2, 3)]

    rest = link_poses(0)
    for t in (5, 20):
        for k, pose in enumerate(link_poses(t)):
            assert np.allclose(arrays["root_poses"][t] @ pose @ np.linalg.inv(rest[k]), poses[t, k], atol=1e-6)


@pytest.mark.slow
def test_cli_export_refines_to_a_silhouette_file_carved_first(tmp_path, capsys):
    scene = tmp_path / "sil.npz"
    assert main(["synth", "arm", "--out", str(scene), "--frames", "9", "--grid", "24", "--cameras", "6"]) == 0
    assert main(["fit", str(scene), "-R", "3", "--out", str(tmp_path / "r.npz"), "--quiet", "--subsamples", "2",
                 "--set", "distance.final_smooth=0.4"]) == 0  # carves first  # fmt: skip
    result = artiseg.FitResult.load(tmp_path / "r.npz")  # the options it was made with, recorded
    assert result.carve == {"unseen": "carve", "outside_image": "ignore", "tolerance": 0, "subsamples": 2}
    assert result.config.distance.final_smooth == 0.4 and result.config.model.hull_penalty > 0
    out = tmp_path / "m"
    assert main(["export", str(tmp_path / "r.npz"), "--out", str(out), "--refine", str(scene)]) == 0
    refit = json.loads((out / "kinematics.json").read_text())["refit"]
    d = refit["data_term_voxel2"]
    assert d["refitted"] < 0.97 * d["tree_as_fitted"]
    assert refit["distance"] == {"smooth": 0.4, "band": 6.0, "from": "the result"}  # refitted as it was fitted
    assert refit["carve"] == {"options": result.carve, "from": "the result"}
    arrays = dict(np.load(tmp_path / "r.npz"))
    del arrays["config_json"]  # a result from before artiseg recorded its options: the defaults
    np.savez(tmp_path / "old.npz", **arrays)
    assert main(["export", str(tmp_path / "old.npz"), "--out", str(tmp_path / "o"), "--refine", str(scene)]) == 0
    refit = json.loads((tmp_path / "o" / "kinematics.json").read_text())["refit"]
    assert refit["distance"] == {"smooth": 0.6, "band": 6.0, "from": "the defaults"}
    del arrays["carve_json"]  # carved with the default options, the hulls are thinner than those it was fitted on
    np.savez(tmp_path / "old.npz", **arrays)
    capsys.readouterr()
    assert main(["export", str(tmp_path / "old.npz"), "--out", str(tmp_path / "p"), "--refine", str(scene)]) == 2
    assert "lie outside frame 0 of the volumes" in capsys.readouterr().err and not (tmp_path / "p").exists()


def test_cli_export_refuses_to_refine_to_another_input(result_file, tmp_path, capsys):
    other = tmp_path / "other.npz"
    assert main(["synth", "arm", "--out", str(other), "--frames", "21", "--grid", "24"]) == 0
    assert main(["export", str(result_file), "--out", str(tmp_path / "a"), "--refine", str(other)]) == 2
    assert "is not the result's" in capsys.readouterr().err
    short = tmp_path / "short.npz"
    assert main(["synth", "arm", "--out", str(short), "--frames", "9", "--grid", "32"]) == 0
    assert main(["export", str(result_file), "--out", str(tmp_path / "b"), "--refine", str(short)]) == 2
    assert "holds 9 frames but the result 21" in capsys.readouterr().err
    assert main(["export", str(result_file), "--out", str(tmp_path / "c"), "--refine", str(tmp_path / "none.npz")]) == 2
    arrays = dict(np.load(result_file.parent / "arm.npz"))
    arrays["volumes"] = arrays["volumes"][::-1].copy()  # the same grid and frames, in reverse order
    np.savez(tmp_path / "reversed.npz", **arrays)
    capsys.readouterr()
    assert (
        main(["export", str(result_file), "--out", str(tmp_path / "d"), "--refine", str(tmp_path / "reversed.npz")])
        == 2
    )
    assert "are not the volumes the fit was made on" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in "abcd")


def test_cli_export_replaces_a_folder_whole_or_not_at_all(result_file, tmp_path, capsys):
    out = tmp_path / "exp"
    out.mkdir()
    (out / "mine.txt").write_text("a file of the user's")
    assert main(["export", str(result_file), "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err and (out / "mine.txt").exists()
    assert main(["export", str(result_file), "--out", str(out), "--overwrite", "--mesh-format", "obj"]) == 0
    names = {p.name for p in out.iterdir()}
    assert "part_1.obj" in names and "mine.txt" not in names and "part_1.ply" not in names  # the new export only
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging or old folder left
    (tmp_path / "file").write_text("x")
    for args, message in ((["--out", str(tmp_path / "file")], "is a file"),
                          (["--out", str(tmp_path / "e"), "--fps", "0"], "--fps must be"),
                          (["--out", str(tmp_path / "e"), "--fps", "nan"], "--fps must be")):  # fmt: skip
        assert main(["export", str(result_file), *args]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "e").exists()


def test_cli_export_that_fails_midway_leaves_the_old_folder_as_it_was(result_file, tmp_path, monkeypatch, capsys):
    import os

    out = tmp_path / "exp"
    assert main(["export", str(result_file), "--out", str(out)]) == 0
    (out / "mine.txt").write_text("kept")
    before = sorted(p.name for p in out.iterdir())
    real, calls = os.replace, []

    def flaky(src, dst):  # fail when the third new file moves in from the staging folder (old entries moved aside)
        if Path(src).parent.name.startswith(".artiseg-export."):
            calls.append(dst)
            if len(calls) == 3:
                raise OSError(28, "No space left on device", str(dst))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", flaky)
    assert main(["export", str(result_file), "--out", str(out), "--overwrite", "--mesh-format", "obj"]) == 2
    monkeypatch.setattr(os, "replace", real)
    assert "No space left on device" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == before and (out / "mine.txt").read_text() == "kept"
    result_inside = out / "r.npz"
    result_inside.write_bytes(result_file.read_bytes())
    assert main(["export", str(result_inside), "--out", str(out), "--overwrite"]) == 2
    assert "lies inside --out" in capsys.readouterr().err and result_inside.exists()


def test_cli_export_into_the_working_directory(result_file, tmp_path, monkeypatch):
    work = tmp_path / "here"
    work.mkdir()
    monkeypatch.chdir(work)
    assert main(["export", str(result_file), "--out", "."]) == 0
    assert (work / "kinematics.json").exists() and not [p for p in work.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("frames", [5, 21, 120])
def test_motion_gif_spans_the_whole_sequence_at_the_given_rate(tmp_path, frames):
    from PIL import Image

    from artiseg.export.figures import motion_gif

    labels = torch.zeros(24, 24, 24, dtype=torch.long)  # wide enough for the frame number drawn on each frame
    labels[8:16, 8:16, 8:16] = 1
    poses = torch.eye(4, dtype=torch.float64).expand(frames, 1, 4, 4).clone()
    path = motion_gif(labels, poses, torch.ones(3), torch.zeros(3), tmp_path / "m.gif", frames=50, fps=30.0)
    with Image.open(path) as gif:
        shown = gif.n_frames
        total = 0
        for k in range(shown):
            gif.seek(k)
            total += gif.info["duration"]
    assert shown == min(frames, 50)  # the first and the last frame included, evenly spread
    assert total == pytest.approx(1000 * frames / 30.0, abs=10)  # every frame's time, at 30 frames a second
    with pytest.raises(InputError, match="fps"):
        motion_gif(labels, poses, torch.ones(3), torch.zeros(3), tmp_path / "n.gif", fps=0.0)


@pytest.mark.slow
def test_cli_export_of_a_one_part_result(result_file, tmp_path):
    arm = result_file.parent / "arm.npz"
    assert main(["fit", str(arm), "-R", "1", "--out", str(tmp_path / "one.npz"), "--quiet"]) == 0
    assert main(["export", str(tmp_path / "one.npz"), "--out", str(tmp_path / "m")]) == 0
    lines = (tmp_path / "m" / "joint_values.csv").read_text().splitlines()
    assert lines[0] == "frame" and len(lines) == 22  # no joint, but every frame listed
    assert (tmp_path / "m" / "artiseg_model.urdf").exists() and (tmp_path / "m" / "motion.glb").exists()


def test_a_part_too_uncertain_for_a_mesh_is_named(arm_model, caplog):
    arm, _, _ = arm_model
    posterior = torch.nn.functional.one_hot(arm.labels, 4).permute(3, 0, 1, 2).float()
    posterior[3] *= 0.4  # part 3 nowhere above the 0.5 level
    with caplog.at_level("WARNING", logger="artiseg"):
        meshes = part_meshes(posterior, arm.spacing, arm.origin)
    assert meshes[2] is None and meshes[0] is not None
    assert any("part 3 has no voxel of probability above 0.5" in r.getMessage() for r in caplog.records)


def test_pictures_show_every_part_and_every_joint(arm_model):
    from PIL import ImageDraw

    from artiseg.export.figures import PALETTE, joint_plot, segmentation_figure

    arm, _, tree = arm_model
    small = artiseg.make_arm(frames=5, grid=24)  # small tiles: the titles must still fit
    fig = np.asarray(segmentation_figure(small.labels, small.poses, small.spacing, small.origin))
    half = fig.shape[0] // 2
    for part in (1, 2, 3):
        colour = PALETTE[part].astype(np.uint8)
        for rows in (fig[:half], fig[half:]):  # frame 0 and the last frame: every part drawn in its colour
            assert (np.abs(rows.astype(int) - colour).max(-1) < 60).any(), part
    title = ImageDraw.Draw(Image.new("RGB", (1, 1))).textlength("frame 4, view along axis 2")
    assert fig.shape[1] >= 3 * title  # three titles side by side without overlap
    values = {"a": torch.linspace(0.0, 1.0, 9), "b": torch.linspace(1.0, 0.0, 9)}
    plot = np.asarray(joint_plot(values)).astype(int)
    for n, rises in enumerate((True, False)):  # 'a' rises left to right, 'b' falls
        mask = np.abs(plot - 0.8 * PALETTE[n + 1]).max(-1) < 10
        ys, xs = np.nonzero(mask[:, :540])  # the plot area, left of the legend
        left, right = ys[xs < xs.min() + 5].mean(), ys[xs > xs.max() - 5].mean()
        assert (left > right) == rises, (n, left, right)  # image rows grow downwards


def test_thirteen_parts_get_thirteen_distinct_colours_and_a_key():
    from artiseg.export.figures import part_colours, segmentation_figure

    colours = part_colours(13)
    assert colours.shape == (14, 3) and (colours[0] == 0).all()
    parts = colours[1:]
    assert len({tuple(c) for c in parts.round().astype(int)}) == 13  # none repeats
    assert (parts.max(1) > 60).all() and (parts.min(1) < 230).all()  # none black, none white
    gap = np.linalg.norm(parts[:, None] - parts[None], axis=-1) + 1000 * np.eye(13)
    assert gap.min() >= 60  # told apart by eye (two yellows were 50 apart in one channel only)
    labels = torch.zeros(8, 8, 26, dtype=torch.long)
    for k in range(13):
        labels[2:6, 2:6, 2 * k : 2 * k + 2] = k + 1
    poses = torch.eye(4, dtype=torch.float64).expand(2, 13, 4, 4)
    fig = np.asarray(segmentation_figure(labels, poses, torch.ones(3), torch.zeros(3))).astype(int)
    key = fig[-40:]  # the colour key under the tiles
    for k in range(1, 14):
        assert (np.abs(key - colours[k]).max(-1) < 2).any(), k


def test_a_view_shows_the_nearest_voxel_darker_with_its_depth():
    from artiseg.export.figures import part_colours, projection

    labels = np.zeros((5, 2, 3), dtype=np.int64)
    labels[0, 0, 0] = 1  # the nearest voxel, in full colour
    labels[4, 0, 0] = 2  # behind it: hidden
    labels[4, 1, 1] = 2  # the farthest: 30 % darker
    labels[2, 1, 2] = 1  # half way: 15 % darker
    rgb = projection(labels, 0).astype(int)
    colours = part_colours(2)
    assert rgb.shape == (2, 3, 3)
    assert np.abs(rgb[0, 0] - colours[1]).max() <= 1
    assert np.abs(rgb[1, 1] - 0.7 * colours[2]).max() <= 1
    assert np.abs(rgb[1, 2] - 0.85 * colours[1]).max() <= 1
    assert (rgb[0, 1] == 255).all() and (rgb[0, 2] == 255).all()  # nothing there: white
    assert projection(labels, 2).shape == (5, 2, 3)


def test_joint_plot_gives_angles_and_displacements_their_own_axes():
    from artiseg.export.figures import PALETTE, joint_plot

    values = {"hinge": torch.linspace(0.0, 1.0, 9), "slider": torch.linspace(0.0, 0.01, 9)}
    one = joint_plot({"hinge": values["hinge"]})
    two = joint_plot(values, units={"slider": "world units"})
    assert two.height > 1.8 * one.height - 60  # a second panel
    plot = np.asarray(two).astype(int)
    rows = [np.nonzero((np.abs(plot - 0.8 * c).max(-1) < 10)[:, 70:540].any(1))[0] for c in PALETTE[1:3]]
    assert rows[0].max() < rows[1].min()  # the hinge's line in the upper panel, the slider's in the lower
    assert np.ptp(rows[1]) > 100  # the slider's 0.01 spans its own panel instead of a flat line on the angles' axis


def test_joint_plot_legend_of_many_joints_fits_in_its_panel():
    from artiseg.export.figures import joint_plot

    values = {f"joint_{k}_x": torch.linspace(0.0, 0.1 * k, 9) for k in range(36)}  # twelve ball joints
    plot = joint_plot(values)
    assert plot.height >= 26 + 14 * 36 + 40  # every legend row inside the image


def test_joint_ranges_and_units_follow_the_urdf_joints():
    from artiseg.export.motion import joint_range, joint_units
    from artiseg.kinematics import Joint, JointType, KinematicTree

    def joint(kind, values, child):
        return Joint(parent=1, child=child, type=kind, residuals={}, point=torch.zeros(3, dtype=torch.float64),
                     axis=torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), values=values, contact=1)  # fmt: skip

    turn = torch.tensor([0.0, 3.0, 3.3 - 2 * math.pi, 3.6 - 2 * math.pi], dtype=torch.float64)  # past +pi
    ball = torch.zeros(4, 3, dtype=torch.float64)
    ball[:, 0] = turn  # a turn about x past half a circle: its Euler x angle is unwrapped too
    hinge, slider = (
        joint(JointType.HINGE, torch.tensor([0.0, 0.2, 0.5]), 2),
        joint(JointType.SLIDER, torch.tensor([0.0, -0.1]), 3),
    )
    rigid, ball_joint = joint(JointType.RIGID, torch.zeros(3), 4), joint(JointType.BALL, ball, 5)
    assert joint_range(hinge) == pytest.approx([0.0, 0.5]) and joint_range(slider) == pytest.approx([-0.1, 0.0])
    assert joint_range(rigid) == [0.0, 0.0]
    x, y, z = joint_range(ball_joint)
    assert x == pytest.approx([0.0, 3.6]) and y == pytest.approx([0.0, 0.0], abs=1e-9)
    tree = KinematicTree(root=1, joints=[hinge, slider, rigid, ball_joint], root_poses=torch.eye(4)[None])
    assert joint_units(tree) == {"joint_1_2": "rad", "joint_1_3": "world units", "joint_1_5_x": "rad",
                                 "joint_1_5_y": "rad", "joint_1_5_z": "rad"}  # fmt: skip


def test_urdf_of_slider_ball_and_fixed_joints_reproduces_the_poses(tmp_path):
    # A chain of four blocks: 1 -> 2 slides, 2 -> 3 turns about a point in all directions, 3 -> 4 moves with 3.
    yourdfpy = pytest.importorskip("yourdfpy")
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    from artiseg.core.poses import to_matrix

    labels = torch.zeros(10, 10, 34, dtype=torch.long)
    for k in range(4):
        labels[2:8, 2:8, 2 + 8 * k : 10 + 8 * k] = k + 1
    spacing, origin = torch.full((3,), 0.5, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    eye = torch.eye(4, dtype=torch.float64)
    centre = torch.tensor([2.5, 2.5, 9.0], dtype=torch.float64)  # between blocks 2 and 3
    poses = eye.expand(T, 4, 4, 4).clone()
    for t in range(T):
        slide = to_matrix(torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.1, 0.2], dtype=torch.float64) * t)
        vec = [0.3 * math.sin(0.6 * t), 0.3 * (math.sin(0.6 * t + 2) - math.sin(2)), 0.04 * t]  # no one axis: a ball
        rot = axis_angle_to_rotation_matrix(torch.tensor([vec], dtype=torch.float64))[0]
        ball = to_matrix(rot, centre - rot @ centre)
        poses[t, 1] = slide
        poses[t, 2] = poses[t, 3] = slide @ ball
    tree = kinematic_tree(poses, labels, spacing, origin)
    assert sorted((j.parent, j.child, j.type.value) for j in tree.joints) == [
        (1, 2, "slider"), (2, 3, "ball"), (3, 4, "rigid")]  # fmt: skip
    posterior = torch.nn.functional.one_hot(labels, 5).permute(3, 0, 1, 2).float()
    meshes = part_meshes(posterior, spacing, origin)
    path = write_urdf(tmp_path, tree, meshes)
    robot = yourdfpy.URDF.load(str(path), mesh_dir=str(tmp_path))
    values = joint_values(tree)
    assert sorted(robot.actuated_joint_names) == sorted(values)  # the fixed joint has no value
    assert all(link.inertial is not None for link in robot.robot.links)  # the ball's two links too (pybullet: mass 1)
    assert "-0 " not in path.read_text() and '"-0"' not in path.read_text()

    def link_poses(t):
        robot.update_cfg({k: float(v[t]) for k, v in values.items()})
        root = f"part_{tree.root}"
        return [torch.from_numpy(np.array(robot.get_transform(f"part_{k}", root))) for k in (1, 2, 3, 4)]

    rest = link_poses(0)
    for t in (0, T // 2, T - 1):
        for k, pose in enumerate(link_poses(t)):
            predicted = tree.root_poses[t] @ pose @ torch.linalg.inv(rest[k])
            assert torch.allclose(predicted, poses[t, k], atol=1e-6), (t, k)
    from artiseg.kinematics import pose_parts

    for t in (1, T // 2, T - 1):  # artiseg's own forward kinematics of the slider and the ball, not only the URDF's
        posed = pose_parts(tree, {j.child: j.values[t] for j in tree.joints}, tree.root_poses[t])
        assert torch.allclose(posed, poses[t], atol=1e-6), t
    import re

    text = path.read_text()
    for name, v in values.items():  # every limit holds the observed range, and barely more
        lower, upper = (float(x) for x in re.search(rf'name="{name}".*?<limit lower="([^"]+)" upper="([^"]+)"', text,
                                                      re.S).groups())  # fmt: skip
        assert lower <= float(v.min()) and upper >= float(v.max()), name
        assert float(v.min()) - lower < 1e-5 and upper - float(v.max()) < 1e-5, name


def _track(doc, blob, node, path_name, width):
    ch = next(c for c in doc["animations"][0]["channels"] if c["target"] == {"node": node, "path": path_name})
    acc = doc["accessors"][doc["animations"][0]["samplers"][ch["sampler"]]["output"]]
    view = doc["bufferViews"][acc["bufferView"]]
    data = blob[view["byteOffset"] : view["byteOffset"] + view["byteLength"]]
    return np.frombuffer(data, dtype=np.float32).reshape(-1, width)


def test_glb_rotation_track_is_xyzw_of_frame_from_ref(arm_model, tmp_path):
    # glTF's rotation is (x, y, z, w) (scalar last); the node's animated rotation is the pose's own R, not R^T
    from scipy.spatial.transform import Rotation

    arm, meshes, _ = arm_model
    doc, blob = read_glb(write_glb(tmp_path / "m.glb", meshes, arm.poses, fps=10))
    for node in range(3):
        quat = _track(doc, blob, node, "rotation", 4)
        assert quat.shape == (T, 4)
        assert np.allclose(quat[0], [0, 0, 0, 1], atol=1e-6)  # identity at frame 0
        bent = Rotation.from_quat(quat[-1].astype(np.float64)).as_matrix()  # scipy's from_quat is x, y, z, w
        assert np.allclose(bent, arm.poses[-1, node, :3, :3].numpy(), atol=1e-5), node


def _rot(axis, angle):
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    v = torch.zeros(len(angle), 3, dtype=torch.float64)
    v[:, axis] = angle
    return axis_angle_to_rotation_matrix(v)


def test_ball_euler_path_follows_a_rotation_past_the_fold():
    # b passes pi/2 at s = 0.79: ball_euler jumps there by about pi, the path follows the angles that made it
    from kornia.geometry.conversions import rotation_matrix_to_axis_angle

    s = torch.linspace(0, 1, 21, dtype=torch.float64)
    angles = torch.stack([0.2 * s, 2.0 * s, 0.1 * s], 1)
    rot = _rot(0, angles[:, 0]) @ _rot(1, angles[:, 1]) @ _rot(2, angles[:, 2])
    vec = rotation_matrix_to_axis_angle(rot)
    assert (ball_euler(vec).diff(dim=0).abs() > 2).any()  # the fold
    path = ball_euler_path(vec)
    torch.testing.assert_close(path, angles, atol=1e-6, rtol=0)
    back = _rot(0, path[:, 0]) @ _rot(1, path[:, 1]) @ _rot(2, path[:, 2])
    torch.testing.assert_close(back, rot, atol=1e-9, rtol=0)


def test_quaternions_keep_their_sign_from_frame_to_frame(tmp_path):
    # a part turning 3 pi about z: q and -q are one rotation, the files keep the one nearer the frame before
    from scipy.spatial.transform import Rotation

    from artiseg.core.poses import to_matrix

    turn = torch.linspace(0, 3 * torch.pi, 61, dtype=torch.float64)
    poses = to_matrix(_rot(2, turn), torch.zeros(61, 3, dtype=torch.float64))[:, None]  # (T, 1, 4, 4)
    table = np.loadtxt(write_motion_csv(tmp_path / "m.csv", poses), delimiter=",", skiprows=1)
    quat = table[:, 2:6]
    assert quat[0, 0] > 0 and np.all((quat[1:] * quat[:-1]).sum(1) > 0)
    rebuilt = Rotation.from_quat(quat[:, [1, 2, 3, 0]]).as_matrix()
    assert np.allclose(rebuilt, poses[:, 0, :3, :3].numpy(), atol=1e-7)
    assert "-0," not in (tmp_path / "m.csv").read_text()


def test_motion_csv_quaternions_rebuild_the_rotations(arm_model, tmp_path):
    # CSV columns qw, qx, qy, qz (scalar first) are the quaternion of frame_from_ref's R itself (not its conjugate)
    from scipy.spatial.transform import Rotation

    arm, _, _ = arm_model
    table = np.loadtxt(write_motion_csv(tmp_path / "m.csv", arm.poses), delimiter=",", skiprows=1)
    for row in table[table[:, 0] == T - 1]:
        qw, qx, qy, qz = row[2:6]
        rot = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
        assert np.allclose(rot, arm.poses[T - 1, int(row[1]) - 1, :3, :3].numpy(), atol=1e-7), row[1]
        assert np.allclose(row[6:], arm.poses[T - 1, int(row[1]) - 1, :3, 3].numpy(), atol=1e-7)


def test_part_meshes_sit_on_the_voxels_in_world_units():
    # marching cubes at 0.5 of a one-hot box: the surface lies half a voxel outside the outermost voxel centres,
    # world = origin + spacing * index (the one-voxel padding undone), also with an anisotropic grid
    labels = torch.zeros(10, 12, 8, dtype=torch.long)
    labels[2:7, 3:9, 1:5] = 1
    spacing = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    origin = torch.tensor([10.0, -3.0, 4.0], dtype=torch.float64)
    posterior = torch.nn.functional.one_hot(labels, 2).permute(3, 0, 1, 2).float()
    (mesh,) = part_meshes(posterior, spacing, origin)
    lo = (origin + spacing * torch.tensor([2.0, 3.0, 1.0], dtype=torch.float64) - spacing / 2).numpy()
    hi = (origin + spacing * torch.tensor([6.0, 8.0, 4.0], dtype=torch.float64) + spacing / 2).numpy()
    sp = spacing.numpy()
    assert np.all(np.abs(mesh.bounds[0] - lo) < 0.2 * sp) and np.all(np.abs(mesh.bounds[1] - hi) < 0.2 * sp)


def test_urdf_visual_origin_puts_each_stl_on_its_frame0_world_mesh(arm_model, urdf_robot, tmp_path):
    # each link frame sits at its joint point at rest (frame 0) and the visual/collision origin is -point, so the
    # link's rest transform times the visual origin maps the STL's vertices onto the part's frame-0 world mesh
    arm, meshes, tree = arm_model
    robot, values = urdf_robot
    robot.update_cfg({k: float(v[0]) for k, v in values.items()})
    assert torch.allclose(tree.root_poses[0], torch.eye(4, dtype=tree.root_poses.dtype))  # root link = world at rest
    for part in (1, 2, 3):
        link = robot.link_map[f"part_{part}"]
        assert len(link.visuals) == 1 and len(link.collisions) == 1
        rest = np.array(robot.get_transform(f"part_{part}", f"part_{tree.root}"))
        for geo in (link.visuals[0], link.collisions[0]):
            stl = trimesh.load(tmp_path / geo.geometry.mesh.filename, force="mesh")
            placed = trimesh.transform_points(np.asarray(stl.vertices), rest @ geo.origin)
            world = meshes[part - 1]
            assert np.allclose(np.sort(placed, axis=0), np.sort(np.asarray(world.vertices), axis=0), atol=1e-4), part
        if part != tree.root:
            assert np.abs(rest[:3, 3]).max() > 1.0  # a real offset: the link frame is away from the world origin


def test_pictures_keep_the_worlds_proportions_and_the_gif_has_a_key(tmp_path):
    # a cube of 4 voxels a side on a grid twice as coarse along axis 2: twice as wide as tall, seen along axis 0
    from artiseg.export.figures import PALETTE, motion_gif, segmentation_figure

    labels = torch.zeros(10, 10, 10, dtype=torch.long)
    labels[3:7, 3:7, 3:7] = 1
    spacing = torch.tensor([1.0, 1.0, 2.0], dtype=torch.float64)
    poses = torch.eye(4, dtype=torch.float64).expand(3, 1, 4, 4)
    colour = PALETTE[1]
    figure = segmentation_figure(labels, poses, spacing, torch.zeros(3))
    gif = Image.open(motion_gif(labels, poses, spacing, torch.zeros(3), tmp_path / "m.gif")).convert("RGB")
    for image, rows in ((figure, 8 + 30 + 40), (gif, 40)):  # the first view (tiles 40 pixels tall), above the key
        drawn = np.abs(np.asarray(image).astype(int) - colour).max(-1) < 80
        ys, xs = np.nonzero(drawn[:rows])
        first = xs < image.width // 3  # the first view: along axis 0, down axis 1, across axis 2
        assert first.any()
        height, width = np.ptp(ys[first]) + 1, np.ptp(xs[first]) + 1
        assert width == pytest.approx(2 * height, rel=0.1), (height, width)
    key = np.asarray(gif)[-20:]  # the GIF's colour key under its view
    assert (np.abs(key.astype(int) - colour).max(-1) < 2).any()


def test_pictures_move_the_parts_by_their_poses(tmp_path):
    # part 1 stays, part 2 moves 5 voxels along axis 2: in the view along axis 0 (across: axis 2) of the later
    # frame, and in the GIF's last frame, part 2's colour sits 5 x scale pixels further right than in frame 0
    from artiseg.export.figures import PALETTE, motion_gif, segmentation_figure

    labels = torch.zeros(12, 12, 20, dtype=torch.long)
    labels[4:8, 4:8, 2:5] = 1
    labels[4:8, 4:8, 6:9] = 2
    poses = torch.eye(4, dtype=torch.float64).repeat(3, 2, 1, 1)
    poses[1:, 1, 2, 3] = 5.0
    unit, zero = torch.ones(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)

    def columns(image, part, rows):
        drawn = np.abs(np.asarray(image.convert("RGB")).astype(int)[rows] - PALETTE[part]).max(-1) < 80
        xs = np.nonzero(drawn)[1]
        return xs[xs < 20 * 4 + 8]  # the first view only

    fig = segmentation_figure(labels, poses, unit, zero)  # tiles 48 pixels tall, rows at 8 + 30 and 86 + 30
    before, after = slice(38, 38 + 48), slice(124, 124 + 48)
    assert columns(fig, 2, after).min() - columns(fig, 2, before).min() == 5 * 4
    assert columns(fig, 1, after).min() == columns(fig, 1, before).min()
    with Image.open(motion_gif(labels, poses, unit, zero, tmp_path / "m.gif")) as gif:
        first = gif.convert("RGB")
        gif.seek(gif.n_frames - 1)
        last = gif.convert("RGB")
    view = slice(0, 48)
    assert columns(last, 2, view).min() - columns(first, 2, view).min() == 5 * 4
