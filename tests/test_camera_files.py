"""Camera files of silhouette folders (artiseg/hull/camera_files.py): COLMAP text models and NeRF transforms.json.

The conversions are checked three ways: a ring rig written in each format and read back projects random points to
the same pixels; a hand-made COLMAP line and a hand-made NeRF matrix give hand-computed OpenCV extrinsics (a wrong
axis flip or quaternion order cannot pass by the symmetry of a round trip); a carve from a COLMAP or NeRF folder
equals the carve from the cameras.json folder of the same rig. Bad input is one line and exit 2 with nothing written.
"""

import json
import math
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from artiseg.cli import main
from artiseg.core.grid import voxel_centres
from artiseg.errors import InputError
from artiseg.hull import (
    CameraFormat,
    camera_ring,
    carve,
    grid_box,
    load_silhouettes,
    project,
    read_camera_file,
    render_silhouettes,
    save_silhouette_folder,
    write_camera_file,
)
from artiseg.hull.camera_files import colmap_from_opencv, nerf_from_opencv, opencv_from_colmap, opencv_from_nerf

N = 16
SPACING = torch.full((3,), 0.5, dtype=torch.float64)
ORIGIN = torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)
SIZE = (40, 56)  # H != W: a swapped width and height cannot pass
FORMATS = [m.value for m in CameraFormat]


def rig(count=4):
    centre = ORIGIN + SPACING * (N - 1) / 2
    return camera_ring(count, centre=centre, radius=25.0, image_size=SIZE, focal=120.0, up_axis=2)


def scene(frames=2):
    idx = torch.stack(torch.meshgrid(*[torch.arange(N, dtype=torch.float64)] * 3, indexing="ij"), -1)
    occ = ((idx - torch.tensor([8.0, 7.0, 8.5])) ** 2).sum(-1) <= 16
    occ[6:9, 9:14, 7:9] = True  # a nub: no symmetry for a mirrored camera to hide behind
    seq = torch.stack([occ, torch.roll(occ, 2, dims=0)])[:frames]
    return seq


def pixels(points, k, rt):
    """Continuous pixel coordinates ``(C, P, 2)`` (u right, v down) and depths ``(C, P)`` of world points."""
    cam = torch.einsum("cij,pj->cpi", rt[:, :, :3], points) + rt[:, None, :, 3]
    pix = torch.einsum("cij,cpj->cpi", k, cam)
    return pix[..., :2] / pix[..., 2:], cam[..., 2]


def tolerance(points, k, rt):
    """The pixels that float64 rounding of the written text and of the quaternion round trip can move a point:
    a few ulps (64 eps) of R and t, amplified by focal * (|X| + |t|) / depth."""
    _, depth = pixels(points, k, rt)
    lever = (points.norm(dim=-1).max() + rt[:, :, 3].norm(dim=-1).max()) / depth.abs().min()
    return float(64 * torch.finfo(torch.float64).eps * k[:, 0, 0].max() * lever + 1e-12)


@pytest.mark.parametrize("fmt", FORMATS)
def test_a_ring_rig_written_in_each_format_projects_points_to_the_same_pixels(tmp_path, fmt):
    cams = rig()
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    write_camera_file(tmp_path, cams, bounds, resolution, camera_format=fmt)
    for c in range(cams.count):
        (tmp_path / f"cam{c}").mkdir()
    got = read_camera_file(tmp_path)
    back = got.cameras(SIZE)
    assert got.format.value == fmt and got.names == ("cam0", "cam1", "cam2", "cam3")
    assert got.sizes == ((None,) * 4 if fmt == "json" else (SIZE,) * 4)
    assert torch.equal(got.bounds, bounds) and torch.equal(got.resolution, resolution.double())
    gen = torch.Generator().manual_seed(0)
    points = ORIGIN + SPACING * N * torch.rand(500, 3, generator=gen, dtype=torch.float64)
    want, _ = pixels(points, cams.K, cams.Rt)
    have, _ = pixels(points, back.K, back.Rt)
    tol = tolerance(points, cams.K, cams.Rt)
    assert 0 < tol < 1e-9
    assert float((want - have).abs().max()) <= tol
    assert (want[..., 0] > 0).all() and (want[..., 0] < SIZE[1] - 1).all()  # the points are inside the images


def test_a_hand_made_colmap_model_gives_the_hand_computed_opencv_cameras(tmp_path):
    # Image 1: 90 degrees about y, q = (cos 45, 0, sin 45, 0), so R = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]; t = (1, 0.5, 4). Camera 1: PINHOLE 64 x 48, fx 100, fy 110, principal
    # point (32.5, 24.5) in COLMAP's pixels (the top-left pixel's centre at 0.5), so (32, 24) in OpenCV's.
    s = math.sqrt(0.5)
    (tmp_path / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "1 PINHOLE 64 48 100 110 32.5 24.5\n"
        "2 SIMPLE_RADIAL 64 48 90 31.5 23.5 0\n"  # its distortion is zero: accepted
    )
    (tmp_path / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        f"1 {s!r} 0 {s!r} 0 1 0.5 4 1 left.png\n"
        "12.5 3.5 -1 40.25 30.75 17\n"  # its 2-D points: read past, not used
        "2 1 0 0 0 0 0 5 2 right.jpg\n"
        "\n"
    )
    (tmp_path / "grid.json").write_text(json.dumps({"bounds": [[-1, -1, -1], [1, 1, 1]], "resolution": [8, 8, 8]}))
    got = read_camera_file(tmp_path)
    cams = got.cameras((48, 64))
    assert got.names == ("left", "right") and got.sizes == ((48, 64), (48, 64))
    k0 = torch.tensor([[100.0, 0, 32], [0, 110.0, 24], [0, 0, 1]], dtype=torch.float64)
    r0 = torch.tensor([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=torch.float64)
    assert torch.allclose(cams.K[0], k0, rtol=0, atol=1e-12)
    assert torch.allclose(cams.Rt[0, :, :3], r0, rtol=0, atol=1e-12)
    assert torch.equal(cams.Rt[0, :, 3], torch.tensor([1.0, 0.5, 4.0], dtype=torch.float64))
    assert torch.allclose(cams.K[1], torch.tensor([[90.0, 0, 31], [0, 90, 23], [0, 0, 1]], dtype=torch.float64))
    # the world origin is (1, 0.5, 4) in camera 1: column 100 / 4 + 32 = 57, row 110 * 0.5 / 4 + 24 = 37.75;
    # world +z is camera +x (R's third column): z = -1 moves left, to column 100 * (1 - 1) / 4 + 32 = 32;
    # world +x is camera -z (R's first column): x = -1 is farther, (1, 0.5, 5): column 52, row 35
    pts = torch.tensor([[0.0, 0, 0], [0, 0, -1], [-1, 0, 0]], dtype=torch.float64)
    row, col, vis = project(pts, cams)
    assert (row[0].tolist(), col[0].tolist(), vis[0].tolist()) == ([38, 38, 35], [57, 32, 52], [True] * 3)


def test_colmap_quaternions_round_trip_and_are_w_first():
    rot_x90 = opencv_from_colmap([math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0], [0, 0, 0])[:, :3]
    assert np.allclose(rot_x90, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-15)  # y -> z: a right-handed turn
    gen = np.random.default_rng(0)
    for _ in range(50):  # every branch of Shepperd's method, including turns near 180 degrees
        q = gen.normal(size=4)
        q[gen.integers(4)] *= 30 if gen.random() < 0.5 else 1
        q /= np.linalg.norm(q)
        rt = opencv_from_colmap(q, gen.normal(size=3))
        q2, t2 = colmap_from_opencv(rt)
        assert np.allclose(q2, q * np.sign(q[0]), atol=1e-14) and np.array_equal(t2, rt[:, 3])


def test_a_hand_made_nerf_matrix_gives_the_hand_computed_opencv_camera(tmp_path):
    # A camera at (0, -4, 0) looking along world +y, world z up. OpenGL camera axes in the world: x right
    # (1, 0, 0), y up (0, 0, 1), z backward (0, -1, 0): the columns of transform_matrix. OpenCV's rows of R: x
    # (1, 0, 0), y down (0, 0, -1), z forward (0, 1, 0); t = -R c = (0, 0, 4).
    c2w = [[1, 0, 0, 0], [0, 0, -1, -4], [0, 1, 0, 0], [0, 0, 0, 1]]
    meta = {"camera_angle_x": math.pi / 2, "w": 100, "h": 80, "bounds": [[-1, -1, -1], [1, 1, 1]],
            "resolution": [8, 8, 8], "frames": [{"file_path": "./images/front", "transform_matrix": c2w},
                                                {"file_path": "images/side.png", "transform_matrix": c2w,
                                                 "fl_x": 60, "cx": 50, "cy": 30}]}  # fmt: skip
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    got = read_camera_file(tmp_path)
    cams = got.cameras((80, 100))
    assert got.names == ("images/front", "images/side")
    r = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64)
    assert torch.equal(cams.Rt[0, :, :3], r) and torch.equal(cams.Rt[0, :, 3], torch.tensor([0.0, 0, 4]).double())
    # a 90-degree field of view over 100 pixels: f = 50; the principal point the image centre (49.5, 39.5); the
    # second camera's own fl_x, fl_y = fl_x, and cx, cy half a pixel lower in OpenCV's pixels
    k0 = torch.tensor([[50.0, 0, 49.5], [0, 50.0, 39.5], [0, 0, 1]], dtype=torch.float64)
    k1 = torch.tensor([[60.0, 0, 49.5], [0, 60.0, 29.5], [0, 0, 1]], dtype=torch.float64)
    assert torch.allclose(cams.K[0], k0, atol=1e-12) and torch.equal(cams.K[1], k1)
    # world up appears up in the image (a smaller row), world +x to the right, in front of the camera:
    # (0.2, 0, 0.2) is (0.2, -0.2, 4) in the camera: column 50 * 0.05 + 49.5 = 52, row -2.5 + 39.5 = 37
    pts = torch.tensor([[0.2, 0, 0.2], [0.2, 0, 1], [1, 0, 0.2]], dtype=torch.float64)
    row, col, vis = project(pts, cams)
    assert row[0].tolist() == [37, 27, 37] and col[0].tolist() == [52, 52, 62] and bool(vis[0].all())
    assert np.allclose(nerf_from_opencv(opencv_from_nerf(np.array(c2w))), c2w, atol=1e-15)


def test_camera_angle_x_without_w_and_h_takes_the_masks_size(tmp_path):
    meta = {"camera_angle_x": 2 * math.atan(0.5), "frames": [{"file_path": "./r_0", "transform_matrix": np.eye(4).tolist()}]}  # fmt: skip
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    (tmp_path / "grid.json").write_text(json.dumps({"bounds": [[-1, -1, -5], [1, 1, -3]], "resolution": [4, 4, 4]}))
    got = read_camera_file(tmp_path)
    assert got.sizes == (None,)
    k = got.cameras((30, 20)).K[0]  # tan(fov / 2) = 0.5 over 10 pixels: f = 20
    assert torch.allclose(k, torch.tensor([[20.0, 0, 9.5], [0, 20, 14.5], [0, 0, 1]], dtype=torch.float64))


def _carve(folder):
    masks, cams, bounds, resolution = load_silhouettes(folder)
    return masks, cams, carve(masks, cams, bounds, resolution).volumes


def ties(seq, cams):
    """``(D, H, W)`` the voxels whose centre projects within float64 rounding (1e-9 pixel: 1e5 ulps of a
    100-pixel coordinate) of a pixel's edge in some camera: there a camera converted through a quaternion or an
    inverted camera-to-world matrix (a few ulps off) may round the centre into the neighbouring pixel, so the carves
    of two formats may differ there and only there."""
    centres, _ = voxel_centres(torch.ones(seq.shape, dtype=torch.bool), seq.spacing, seq.origin)
    uv, depth = pixels(centres, cams.K, cams.Rt)
    edge = ((uv - 0.5) - torch.round(uv - 0.5)).abs().amin(-1)  # pixel (row, col) covers [x - 0.5, x + 0.5)
    return ((edge < 1e-9) & (depth > 0)).any(0).reshape(seq.shape)


def test_a_carve_from_a_colmap_or_nerf_folder_equals_the_carve_from_cameras_json(tmp_path):
    occ = scene()
    cams = rig()
    masks = render_silhouettes(occ, SPACING, ORIGIN, cams)
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    hulls = {}
    for fmt in FORMATS:
        save_silhouette_folder(tmp_path / fmt, masks, cams, bounds, resolution, camera_format=fmt)
        got_masks, got_cams, hulls[fmt] = _carve(tmp_path / fmt)
        assert torch.equal(got_masks, masks) and got_cams.names == ("cam0", "cam1", "cam2", "cam3")
    seq = carve(masks, cams, bounds, resolution)
    direct, tie = seq.volumes, ties(seq, cams)
    assert bool((direct >= occ).all()) and int(direct.sum()) < 2 * int(occ.sum())  # a real hull, not the box
    for fmt in FORMATS:
        differ = (hulls[fmt] != direct).any(0)
        assert not bool((differ & ~tie).any()), (fmt, int(differ.sum()), int((differ & ~tie).sum()))
    assert torch.equal(hulls["json"], direct)  # cameras.json holds the float64 numbers themselves
    assert int(tie.sum()) < 0.01 * tie.numel()  # the comparison above is not vacuous
    # the same COLMAP folder laid out one folder per frame (frame/cam0.png) carves the same
    per_frame = tmp_path / "per_frame"
    shutil.copytree(tmp_path / "colmap", per_frame)
    for c in range(cams.count):
        for f in range(masks.shape[0]):
            (per_frame / f"{f:04d}").mkdir(exist_ok=True)
            (per_frame / f"cam{c}" / f"{f:04d}.png").rename(per_frame / f"{f:04d}" / f"cam{c}.png")
        (per_frame / f"cam{c}").rmdir()
    assert torch.equal(_carve(per_frame)[2], hulls["colmap"])
    (per_frame / "0001" / "cam3.png").unlink()
    with pytest.raises(InputError, match="frame folder .*0001 lacks the mask of camera 'cam3' .cam3.png."):
        load_silhouettes(per_frame)


@pytest.fixture
def colmap_folder(tmp_path):
    masks = render_silhouettes(scene(), SPACING, ORIGIN, rig(3))
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    folder = tmp_path / "sil"
    save_silhouette_folder(folder, masks, rig(3), bounds, resolution, camera_format="colmap")
    return folder


def _refused(folder, capsys, match):
    out = folder.parent / "hulls.npz"
    before = sorted(p.relative_to(folder.parent) for p in folder.parent.rglob("*"))
    assert main(["carve", str(folder), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("artiseg: error: "), err
    assert match in err, err
    assert sorted(p.relative_to(folder.parent) for p in folder.parent.rglob("*")) == before  # nothing written
    return err


def _edit(path, old, new):
    text = path.read_text()
    assert old in text, (old, text)
    path.write_text(text.replace(old, new, 1))


def test_the_colmap_folder_carves_from_the_command_line(colmap_folder, capsys):
    assert main(["carve", str(colmap_folder), "--out", str(colmap_folder.parent / "h.npz"), "--quiet"]) == 0
    assert (colmap_folder.parent / "h.npz").is_file()


def test_bad_colmap_input_is_one_line_and_exit_2(colmap_folder, capsys):
    model = colmap_folder / "sparse" / "0"
    cams_txt = (model / "cameras.txt").read_text()
    imgs_txt = (model / "images.txt").read_text()

    (colmap_folder / "cam2").rename(colmap_folder / "spare")
    _refused(colmap_folder, capsys, "camera(s) 'cam2' of images.txt match no masks")
    (colmap_folder / "spare").rename(colmap_folder / "cam2")

    (model / "cameras.txt").unlink()
    _refused(colmap_folder, capsys, "images.txt has no cameras.txt beside it")
    (model / "cameras.txt").write_text(cams_txt)

    _edit(model / "cameras.txt", "2 PINHOLE", "2 PINHOLE_PLUS")
    _refused(colmap_folder, capsys, "camera model 'PINHOLE_PLUS' is not one artiseg reads; valid: SIMPLE_PINHOLE")
    (model / "cameras.txt").write_text(cams_txt.replace("2 PINHOLE", "2 OPENCV_FISHEYE"))
    _refused(colmap_folder, capsys, "a lens model a pinhole cannot hold")

    line = next(t for t in cams_txt.splitlines() if t.startswith("3 "))
    fields = line.split()
    (model / "cameras.txt").write_text(cams_txt.replace(line, " ".join(fields[:4] + ["0"] + fields[5:])))
    _refused(colmap_folder, capsys, "camera 3 has a focal length <= 0")

    opencv = " ".join(["3", "OPENCV", *fields[2:8], "-0.05", "0", "0", "0"])
    (model / "cameras.txt").write_text(cams_txt.replace(line, opencv))
    _refused(colmap_folder, capsys, "has lens distortion (k1, k2, p1, p2 = -0.05, 0, 0, 0)")
    (model / "cameras.txt").write_text(cams_txt.replace(line, opencv.replace("-0.05", "0.0")))
    assert main(["carve", str(colmap_folder), "--out", str(colmap_folder.parent / "h.npz"), "--quiet"]) == 0
    (colmap_folder.parent / "h.npz").unlink()

    (model / "cameras.txt").write_text(cams_txt.replace(f" {SIZE[1]} {SIZE[0]} ", f" {SIZE[1] * 2} {SIZE[0] * 2} "))
    _refused(colmap_folder, capsys, f"is {SIZE[1] * 2}x{SIZE[0] * 2} pixels (w x h) but its masks")
    (model / "cameras.txt").write_text(cams_txt)

    (model / "images.txt").write_text("\n".join(t for t in imgs_txt.splitlines() if t.strip()) + "\n")
    _refused(colmap_folder, capsys, "each image line needs a points line after it")
    first = next(t for t in imgs_txt.splitlines() if t.startswith("1 "))
    q = first.split()
    (model / "images.txt").write_text(imgs_txt.replace(first, " ".join([q[0], "5", *q[2:]])))
    _refused(colmap_folder, capsys, "COLMAP writes unit quaternions")
    (model / "images.txt").write_text(imgs_txt)

    (colmap_folder / "grid.json").unlink()
    _refused(colmap_folder, capsys, "has no grid.json")
    (colmap_folder / "grid.json").write_text('{"bounds": [[0, 0, 0], [1, 1, 1]], "resolution": [4, 4, 4]}')

    (colmap_folder / "cameras.json").write_text("{}")
    _refused(colmap_folder, capsys, "holds 2 camera files (cameras.json, sparse/0/cameras.txt + sparse/0/images.txt)")
    (colmap_folder / "cameras.json").unlink()

    for name in ("cameras", "images"):
        (model / f"{name}.txt").rename(model / f"{name}.bin")
    _refused(colmap_folder, capsys, "binary COLMAP model (.bin)")


def test_bad_nerf_input_is_one_line_and_exit_2(tmp_path, capsys):
    masks = render_silhouettes(scene(), SPACING, ORIGIN, rig(3))
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    folder = tmp_path / "sil"
    save_silhouette_folder(folder, masks, rig(3), bounds, resolution, camera_format="nerf")
    path = folder / "transforms.json"
    meta = json.loads(path.read_text())

    def put(**changes):
        frames = [dict(f) for f in meta["frames"]]
        frames[1].update(changes.pop("frame", {}))
        path.write_text(json.dumps({**meta, **changes, "frames": frames}))

    scaled = (2 * np.array(meta["frames"][1]["transform_matrix"])).tolist()
    scaled[3] = [0, 0, 0, 1]
    put(frame={"transform_matrix": scaled})
    _refused(folder, capsys, "frame 1 ('cam1.png')'s transform_matrix is not a rigid camera-to-world pose")
    put(frame={"fl_x": -80.0})
    _refused(folder, capsys, "'fl_x' is -80; a focal length")
    put(frame={"file_path": "images/cam1.png"})
    _refused(folder, capsys, "camera(s) 'images/cam1' of transforms.json match no masks")
    put(w=SIZE[1] + 1)
    _refused(folder, capsys, f"is {SIZE[1] + 1}x{SIZE[0]} pixels (w x h) but its masks (cam0/0000.png, ...) are")
    put(camera_model="OPENCV_FISHEYE")
    _refused(folder, capsys, "camera model 'OPENCV_FISHEYE' is not a pinhole")
    put(k1=0.01)
    _refused(folder, capsys, "has lens distortion (k1 = 0.01)")
    put(frame={"file_path": "../cam1.png"})
    _refused(folder, capsys, "is not a path inside the silhouette folder")
    put()
    (folder / "grid.json").write_text('{"bounds": [[0, 0, 0], [1, 1, 1]], "resolution": [4, 4, 4]}')
    _refused(folder, capsys, "gives the carve box twice, in transforms.json and in grid.json")
    (folder / "grid.json").unlink()
    put(k1=0.0, p2=0.0)  # zero distortion is no distortion
    assert torch.equal(load_silhouettes(folder)[0], masks)


def test_the_camera_format_is_one_of_three():
    from artiseg.cli.synth import CAMERA_FORMATS  # the command line's copy, kept there so that --help needs no torch

    assert CAMERA_FORMATS == tuple(m.value for m in CameraFormat)
    assert CameraFormat.parse("colmap") is CameraFormat.COLMAP
    with pytest.raises(InputError, match="unknown camera format 'blender'; choose one of json, colmap, nerf"):
        CameraFormat.parse("blender")


def test_a_one_frame_folder_of_masks_beside_the_camera_file(tmp_path):
    # NeRF's Blender scenes: file_path "./train/r_0" and the image train/r_0.png, one frame
    cams = rig(2)
    masks = render_silhouettes(scene(1), SPACING, ORIGIN, cams)
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    write_camera_file(tmp_path, cams, bounds, resolution, camera_format="nerf", names=["train/r_0", "train/r_1"])
    (tmp_path / "train").mkdir()
    for c in range(2):
        Image.fromarray(masks[0, c].numpy().astype(np.uint8) * 255).save(tmp_path / "train" / f"r_{c}.png")
    got, back, *_ = load_silhouettes(tmp_path)
    assert torch.equal(got, masks) and back.names == ("train/r_0", "train/r_1")


@pytest.mark.slow
def test_synth_writes_each_camera_format_and_refuses_before_the_work(tmp_path, capsys):
    for fmt in FORMATS:
        out, sil = tmp_path / f"{fmt}.npz", tmp_path / f"sil_{fmt}"
        args = ["synth", "arm", "--out", str(out), "--frames", "2", "--grid", "16", "--cameras", "3",
                "--image-size", "24", "--silhouettes", str(sil), "--camera-format", fmt]  # fmt: skip
        assert main(args) == 0
        masks, *_ = load_silhouettes(sil)
        with np.load(out) as z:
            assert np.array_equal(masks.numpy(), z["masks"])
    capsys.readouterr()
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    for extra, match in (
        (["--cameras", "2", "--silhouettes", str(tmp_path / "full")], "is not empty"),
        (["--silhouettes", str(tmp_path / "s")], "no --cameras were asked for"),
        (["--cameras", "2", "--camera-format", "nerf"], "no --silhouettes folder was given"),
    ):
        assert main(["synth", "arm", "--out", str(tmp_path / "n.npz"), "--grid", "16", *extra]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and match in err, err
        assert not (tmp_path / "n.npz").exists() and not (tmp_path / "s").exists()
