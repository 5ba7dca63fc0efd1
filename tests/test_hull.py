"""Visual hull carving: camera conventions, carving a known shape, input files and bad input."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from artiseg.core.grid import world_from_voxel
from artiseg.errors import InputError
from artiseg.hull import (
    Cameras,
    CarveOptions,
    OutsideImage,
    Unseen,
    camera_ring,
    carve,
    grid_box,
    load_silhouettes,
    project,
    render_silhouettes,
)

N = 24
SPACING = torch.full((3,), 0.5, dtype=torch.float64)
ORIGIN = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)


def sphere_sequence(frames=2):
    idx = torch.stack(torch.meshgrid(*[torch.arange(N, dtype=torch.float64)] * 3, indexing="ij"), -1)
    occ = ((idx - torch.tensor([12.0, 11.0, 10.0])) ** 2).sum(-1) <= 25
    occ[10:14, 14:19, 9:12] = True  # a nub, so the shape is not a sphere
    return occ.expand(frames, N, N, N).clone()


def cameras(count=8):
    centre = ORIGIN + SPACING * (N - 1) / 2
    return camera_ring(count, centre=centre, radius=40.0, image_size=(96, 96), focal=300.0)


def test_opencv_convention():
    cam = Cameras(torch.tensor([[[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]]]), torch.eye(3, 4)[None], (80, 100))
    pts = torch.tensor([[0.0, 0.0, 5.0], [1.0, 0.0, 5.0], [0.0, 1.0, 5.0], [0.0, 0.0, -5.0]])
    row, col, vis = project(pts, cam)
    assert (row[0, 0], col[0, 0]) == (40, 50)  # optical axis -> principal point
    assert col[0, 1] > 50 and row[0, 1] == 40  # +x is to the right
    assert row[0, 2] > 40 and col[0, 2] == 50  # +y is down
    assert vis[0].tolist() == [True, True, True, False]  # behind the camera


def test_ring_cameras_look_at_the_centre():
    cams = cameras(6)
    centre = (ORIGIN + SPACING * (N - 1) / 2)[None]
    row, col, vis = project(centre, cams)
    assert bool(vis.all()) and set(row.flatten().tolist()) <= {47, 48} and set(col.flatten().tolist()) <= {47, 48}


def test_carved_hull_contains_the_object_and_little_else():
    occ = sphere_sequence()
    cams = cameras(8)
    masks = render_silhouettes(occ, SPACING, ORIGIN, cams)
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    seq = carve(masks, cams, bounds, resolution)
    assert torch.allclose(seq.spacing, SPACING) and torch.allclose(seq.origin, ORIGIN)
    hull = seq.volumes
    assert bool(hull[occ].all())  # a visual hull never cuts into the object
    phantom = (hull & ~occ).sum() / occ.sum()
    assert phantom < 0.35, phantom
    # with sub-voxel sampling the hull can only grow
    assert bool((carve(masks, cams, bounds, resolution, options=CarveOptions(subsamples=2)).volumes >= hull).all())


def test_carve_shows_its_progress_on_request_and_carves_the_same(capsys):
    occ = sphere_sequence()
    cams = cameras(8)
    masks = render_silhouettes(occ, SPACING, ORIGIN, cams)
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    quiet = carve(masks, cams, bounds, resolution, chunk=4096).volumes
    assert capsys.readouterr().err == ""
    shown = carve(masks, cams, bounds, resolution, chunk=4096, progress=True).volumes
    err = capsys.readouterr().err
    batches = -(-(N**3) // 4096)
    assert "artiseg carve" in err and f"/{batches} " in err  # a bar of one step a batch
    assert torch.equal(quiet, shown)


def test_tolerance_survives_a_broken_camera():
    occ = sphere_sequence()
    cams = cameras(8)
    masks = render_silhouettes(occ, SPACING, ORIGIN, cams)
    masks[:, 3] = False  # camera 3 lost the object
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    broken = carve(masks, cams, bounds, resolution).volumes
    assert broken[occ].float().mean() < 0.1  # without tolerance the object is gone
    seq = carve(masks, cams, bounds, resolution, options=CarveOptions(tolerance=1))
    assert bool(seq.volumes[occ].all())
    with pytest.raises(InputError, match="lets all 8 cameras disagree"):
        carve(masks, cams, bounds, resolution, options=CarveOptions(tolerance=8))


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda m, c, b, r: (m[:, :5], c, b, r), "5 cameras but 8"),
        (lambda m, c, b, r: (m[..., :50], c, b, r), "pixels"),
        (lambda m, c, b, r: (m, c, b.flip(0), r), "empty or inverted"),
        (lambda m, c, b, r: (torch.zeros_like(m), c, b, r), "empty: there is no object"),
        (lambda m, c, b, r: (torch.ones_like(m), c, b, r), "full"),
        (lambda m, c, b, r: (m.float() * 0.5, c, b, r), "binary"),
        (lambda m, c, b, r: (m, c, b + 1000.0, r), "no camera sees"),
    ],
)
def test_bad_carve_input(change, match):
    occ = sphere_sequence()
    cams = cameras(8)
    masks = render_silhouettes(occ, SPACING, ORIGIN, cams)
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    m, c, b, r = change(masks, cams, bounds, resolution)
    with pytest.raises(InputError, match=match):
        carve(m, c, b, r)


def test_bad_cameras():
    k, rt = torch.eye(3)[None], torch.eye(3, 4)[None]
    with pytest.raises(InputError, match="not invertible"):
        Cameras(torch.tensor([[[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]]]), rt, (8, 8))
    with pytest.raises(InputError, match="not a rotation"):
        Cameras(k, 2 * torch.eye(3, 4)[None], (8, 8))
    with pytest.raises(InputError, match=r"\(C, 3, 4\)"):
        Cameras(k, torch.eye(3)[None], (8, 8))
    with pytest.raises(InputError, match="2 intrinsics"):
        Cameras(k.expand(2, 3, 3), rt, (8, 8))


def test_a_camera_that_sees_none_of_the_box_is_named(caplog):
    # a camera-to-world pose given for camera 2 (the usual slip): it looks away from the box and carves nothing
    occ = sphere_sequence()
    cams = cameras(4)
    masks = render_silhouettes(occ, SPACING, ORIGIN, cams)
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    rt = cams.Rt.clone()
    rot, t = rt[2, :, :3], rt[2, :, 3]
    rt[2] = torch.cat([rot.T, (-rot.T @ t)[:, None]], 1)
    with caplog.at_level("WARNING", logger="artiseg"):
        seq = carve(masks, Cameras(cams.K, rt, cams.image_size), bounds, resolution)
    assert "camera(s) 2 (0-based" in caplog.text and "so they carve nothing" in caplog.text
    assert "world to camera" in caplog.text
    assert bool((seq.volumes >= occ).all())  # the other three still carve a hull around the object
    caplog.clear()
    with caplog.at_level("WARNING", logger="artiseg"):
        carve(masks, cams, bounds, resolution)
    assert "see no voxel" not in caplog.text


def write_folder(tmp_path, masks, cams, bounds, resolution):
    meta = {"bounds": bounds.tolist(), "resolution": resolution.tolist(), "cameras": []}
    for c in range(cams.count):
        name = f"cam{c}"
        meta["cameras"].append(
            {"name": name, "K": cams.K[c].tolist(), "R": cams.Rt[c, :, :3].tolist(), "t": cams.Rt[c, :, 3].tolist()}
        )
        (tmp_path / name).mkdir()
        for f in range(masks.shape[0]):
            Image.fromarray((masks[f, c].numpy() * 255).astype(np.uint8)).save(tmp_path / name / f"{f:04d}.png")
    (tmp_path / "cameras.json").write_text(json.dumps(meta))


def test_folder_round_trip_and_its_errors(tmp_path):
    occ = sphere_sequence()
    cams = cameras(4)
    masks = render_silhouettes(occ, SPACING, ORIGIN, cams)
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    write_folder(tmp_path, masks, cams, bounds, resolution)
    m, c, b, r = load_silhouettes(tmp_path)
    assert torch.equal(m, masks) and torch.allclose(c.Rt, cams.Rt) and torch.allclose(b, bounds)
    (tmp_path / "cam2" / "0001.png").unlink()
    with pytest.raises(InputError, match="differ in frames: 0001.png"):
        load_silhouettes(tmp_path)
    Image.fromarray(np.full((96, 96), 100, np.uint8)).save(tmp_path / "cam2" / "0001.png")
    with pytest.raises(InputError, match="not binary"):
        load_silhouettes(tmp_path)
    Image.fromarray(np.zeros((48, 64), np.uint8)).save(tmp_path / "cam2" / "0001.png")
    with pytest.raises(InputError, match="0001.png is 64x48 pixels but 0000.png"):
        load_silhouettes(tmp_path)
    one = (masks[1, 2].numpy() * 255).astype(np.uint8)
    one[0, 0] = 1  # 0, 1 and 255 in one mask: which is the object?
    Image.fromarray(one).save(tmp_path / "cam2" / "0001.png")
    with pytest.raises(InputError, match="a mask holds 0 and one other value"):
        load_silhouettes(tmp_path)
    Image.fromarray((masks[1, 2].numpy() * 255).astype(np.uint8)).save(tmp_path / "cam2" / "0001.png")
    meta = json.loads((tmp_path / "cameras.json").read_text())
    (tmp_path / "cameras.json").write_text(json.dumps({**meta, "cameras": meta["cameras"][:3]}))
    with pytest.raises(InputError, match="folder.s. cam3 hold the same frames as the cameras but cameras.json"):
        load_silhouettes(tmp_path)
    bad = [dict(c) for c in meta["cameras"]]
    bad[1]["K"] = [[300.0, 0.0], [0.0, 300.0]]
    (tmp_path / "cameras.json").write_text(json.dumps({**meta, "cameras": bad}))
    with pytest.raises(InputError, match="camera 'cam1' has a 'K' of shape .2, 2.; it must be 3x3"):
        load_silhouettes(tmp_path)
    (tmp_path / "cameras.json").write_text(json.dumps({**meta, "cameras": []}))
    with pytest.raises(InputError, match="lists no cameras"):
        load_silhouettes(tmp_path)
    (tmp_path / "preview").mkdir()  # a folder of other pictures is no camera
    Image.fromarray(np.zeros((8, 8), np.uint8)).save(tmp_path / "preview" / "overlay.png")
    cam = [dict(c) for c in meta["cameras"]]
    cam[0]["t"] = [[v] for v in cam[0]["t"]]  # t as a 3x1 column, R as 9 numbers
    cam[0]["R"] = [v for row in cam[0]["R"] for v in row]
    (tmp_path / "cameras.json").write_text(json.dumps({**meta, "cameras": cam}))
    m, c, *_ = load_silhouettes(tmp_path)
    assert torch.equal(m, masks) and torch.allclose(c.Rt, cams.Rt)  # all mended: it reads again
    twice = [dict(c) for c in meta["cameras"]]
    twice[3]["name"] = "cam1"
    (tmp_path / "cameras.json").write_text(json.dumps({**meta, "cameras": twice}))
    with pytest.raises(InputError, match="two cameras are named 'cam1'"):
        load_silhouettes(tmp_path)
    (tmp_path / "cameras.json").write_text(json.dumps(meta))
    for f in range(masks.shape[0]):  # a later camera saved as JPEG: its own folder is named, with the hint
        png = tmp_path / "cam2" / f"{f:04d}.png"
        Image.open(png).convert("L").save(png.with_suffix(".jpg"))
        png.unlink()
    with pytest.raises(InputError, match="cam2 holds no mask images.*JPEG is lossy"):
        load_silhouettes(tmp_path)


def test_folder_reads_alpha_masks_and_orders_frames_by_number(tmp_path):
    base = sphere_sequence(1)[0]
    occ = torch.stack([torch.roll(base, f // 2 - 3, dims=0) for f in range(12)])  # 12 frames, 6 distinct positions
    cams = cameras(2)
    masks = render_silhouettes(occ, SPACING, ORIGIN, cams)
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    write_folder(tmp_path, masks, cams, bounds, resolution)
    for c in range(2):
        for f in range(12):  # names without zero padding: 0.png .. 11.png (by name, 10.png would come before 2.png)
            (tmp_path / f"cam{c}" / f"{f:04d}.png").rename(tmp_path / f"cam{c}" / f"{f}.png")
    for f in range(12):  # camera 0: white everywhere, the mask in the alpha channel (a transparent background)
        m = masks[f, 0].numpy()
        rgba = np.dstack([np.full(m.shape + (3,), 255, np.uint8), (m * 255).astype(np.uint8)])
        Image.fromarray(rgba, "RGBA").save(tmp_path / "cam0" / f"{f}.png")
    blank = np.zeros(masks.shape[-2:] + (4,), np.uint8)
    blank[..., :3] = 255  # frame 5 of camera 0 fully transparent: an empty mask, not a full white one
    Image.fromarray(blank, "RGBA").save(tmp_path / "cam0" / "5.png")
    expected = masks.clone()
    expected[5, 0] = False
    m, *_ = load_silhouettes(tmp_path)
    assert not torch.equal(masks[2], masks[10])
    assert torch.equal(m, expected)
    for f in range(12):  # camera 0 fully transparent in every frame: empty masks (the alpha convention holds)
        Image.fromarray(blank, "RGBA").save(tmp_path / "cam0" / f"{f}.png")
    m, *_ = load_silhouettes(tmp_path)
    assert not bool(m[:, 0].any()) and torch.equal(m[:, 1], masks[:, 1])


def test_voxels_outside_an_image_or_seen_by_no_camera():
    # Camera 0 sees the whole box, camera 1 (zoomed in) only its middle: outside camera 1's image, "ignore" lets
    # camera 0 decide alone and "carve" removes the voxel. With camera 0 gone too, no camera sees those voxels.
    occ = sphere_sequence(2)
    centre = ORIGIN + SPACING * (N - 1) / 2
    wide = camera_ring(2, centre=centre, radius=40.0, image_size=(96, 96), focal=150.0)
    k = wide.K.clone()
    k[1, :2, :2] *= 4.0  # camera 1 sees a quarter of camera 0's field
    cams = Cameras(k, wide.Rt, (96, 96))
    masks = render_silhouettes(occ, SPACING, ORIGIN, cams, subsamples=8)
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    _, _, vis = project(world_from_voxel(torch.stack(torch.meshgrid(*[torch.arange(N)] * 3, indexing="ij"), -1)
                                         .reshape(-1, 3).double(), SPACING, ORIGIN), cams)  # fmt: skip
    out1 = ~vis[1].reshape(N, N, N)
    assert bool(out1.any()) and bool(vis[0].all())
    ignore = carve(masks, cams, bounds, resolution).volumes[0]
    strict = carve(masks, cams, bounds, resolution, options=CarveOptions(outside_image=OutsideImage.CARVE)).volumes[0]
    assert bool(ignore[out1].any()) and not bool(strict[out1].any())  # only "carve" removes them
    assert torch.equal(ignore[~out1], strict[~out1])  # where both cameras see, the two agree
    assert bool(ignore[occ[0]].all())
    # camera 1 alone: voxels outside its image are seen by no camera
    one = Cameras(k[1:], wide.Rt[1:], (96, 96))
    keep = carve(masks[:, 1:], one, bounds, resolution, options=CarveOptions(unseen=Unseen.KEEP)).volumes[0]
    drop = carve(masks[:, 1:], one, bounds, resolution, options=CarveOptions(unseen=Unseen.CARVE)).volumes[0]
    assert bool(keep[out1].all()) and not bool(drop[out1].any())


def _scene(count=4, frames=2):
    occ = sphere_sequence(frames)
    cams = cameras(count)
    masks = render_silhouettes(occ, SPACING, ORIGIN, cams)
    bounds, resolution = grid_box((N, N, N), SPACING, ORIGIN)
    return occ, cams, masks, bounds, resolution


def test_cameras_refuse_what_is_not_a_calibration():
    k = torch.tensor([[[300.0, 0, 48], [0, 300.0, 48], [0, 0, 1]]], dtype=torch.float64)
    rt = torch.eye(3, 4, dtype=torch.float64)[None]
    cases = [
        (dict(K=k * torch.tensor([-1.0, 1, 1])[:, None]), "focal length <= 0.*mirrors"),  # negative fx
        (dict(K=k * torch.tensor([1.0, 1, 2])[:, None]), r"must end in the row \(0, 0, 1\).*divide K by K\[2, 2\]"),
        (dict(K=np.array([[["a", "b", "c"]] * 3])), "K must be an array of numbers"),
        (dict(K=None), "K must be an array of numbers"),
        (dict(K=k.to(torch.complex128)), "K must hold real numbers"),
        (dict(K=k.to("meta")), "'meta' device"),
        (dict(K=k[:0], Rt=rt[:0]), "no cameras"),
        (dict(Rt=torch.cat([2 * torch.eye(3), torch.zeros(3, 1)], 1)[None].double()), r"\|R\^T R - I\| up to 3.*SVD"),
        (dict(image_size=(96,)), "image_size must be two whole numbers"),
        (dict(image_size="ab"), "image_size must be two whole numbers"),
        (dict(image_size=(float("nan"), 96)), "image_size must be two whole numbers"),
        (dict(K=torch.full((1, 3, 3), float("nan"))), "K of camera.s. 0 .0-based.*NaN"),
        (dict(names=("a", "b")), "2 camera names for 1 cameras"),
    ]
    for change, match in cases:
        args = {"K": k, "Rt": rt, "image_size": (96, 96), **change}
        with pytest.raises(InputError, match=match):
            Cameras(**args)
    rounded = torch.from_numpy(np.round(cameras(4).Rt.numpy(), 3))  # a calibration typed to 3 decimals
    cams = Cameras(cameras(4).K, rounded, (96, 96))
    r = cams.Rt[:, :, :3]
    assert torch.allclose(r.transpose(1, 2) @ r, torch.eye(3, dtype=torch.float64).expand(4, 3, 3), atol=1e-12)
    assert torch.allclose(cams.Rt, rounded, atol=2e-3)  # the nearest rotation, not another pose
    exact = cameras(4)
    assert torch.equal(Cameras(exact.K, exact.Rt, (96, 96)).Rt, exact.Rt)  # exact rotations are kept as given


def test_carve_refuses_bad_arguments_with_input_errors():
    from artiseg.errors import ArtisegError

    _, cams, masks, bounds, resolution = _scene()
    cases = [
        (lambda: carve(None, cams, bounds, resolution), "masks must be"),
        (lambda: carve(np.array([["x"]]), cams, bounds, resolution), "masks must be"),
        (lambda: carve(masks, None, bounds, resolution), "cameras must be an artiseg.hull.Cameras"),
        (
            lambda: carve(masks, (cams.K, cams.Rt), bounds, resolution),
            "cameras must be an artiseg.hull.Cameras",
        ),
        (lambda: carve(masks, cams, None, resolution), "bounds must be an array of numbers"),
        (lambda: carve(masks, cams, "box", resolution), "bounds must be an array of numbers"),
        (lambda: carve(masks, cams, bounds, [24, 24]), "resolution must be 3 whole numbers"),
        (lambda: carve(masks, cams, bounds, torch.tensor([float("inf"), 24, 24])), "resolution must be 3 whole"),
        (lambda: carve(masks, cams, bounds, resolution, chunk=0), "chunk must be a whole number"),
        (lambda: carve(masks, cams, bounds, resolution, chunk=1.5), "chunk must be a whole number"),
        (lambda: carve(masks, cams, bounds, resolution, options=3), "options must be a CarveOptions"),
        (lambda: carve(masks[:0], cams, bounds, resolution), "no frames"),
        (lambda: CarveOptions(tolerance="1"), "tolerance must be a whole number"),
        (lambda: CarveOptions(tolerance=1.5), "tolerance must be a whole number"),
        (lambda: CarveOptions(tolerance=float("nan")), "tolerance must be a whole number"),
        (lambda: CarveOptions(subsamples=None), "subsamples must be a whole number"),
        (lambda: CarveOptions(subsamples=17), "at most 16"),
        (lambda: load_silhouettes(None), "path must be a file or folder name"),
    ]
    for make, match in cases:
        with pytest.raises(ArtisegError, match=match):
            make()
    one = carve(masks[:1], cams, bounds, resolution, options={"subsamples": 2.0})  # a mapping; one frame is a hull
    assert one.volumes.shape == (1, N, N, N) and CarveOptions(subsamples=2.0).subsamples == 2
    grey = (masks * 255).to(torch.uint8)  # 0/255 as in image files
    assert torch.equal(carve(grey, cams, bounds, resolution).volumes, carve(masks, cams, bounds, resolution).volumes)


def test_carve_names_what_went_wrong_with_the_silhouettes(caplog):
    occ, cams, masks, bounds, resolution = _scene()
    dark = masks.clone()
    dark[1, 2] = False  # camera 2 lost the object in frame 1
    with pytest.raises(InputError, match=r"silhouette of camera\(s\) 2 .0-based.* in frame 1 is empty"):
        carve(dark, cams, bounds, resolution)
    named = Cameras(cams.K, cams.Rt, cams.image_size, names=("left", "front", "right", "back"))
    with pytest.raises(InputError, match=r"silhouette of camera\(s\) 'right' in frame 1"):
        carve(dark, named, bounds, resolution)
    inverted = masks.clone()
    inverted[:, 1] = ~masks[:, 1]  # camera 1's masks saved the other way round: white background
    with caplog.at_level("WARNING", logger="artiseg"):
        try:
            carve(inverted, named, bounds, resolution)
        except InputError:
            pass
    assert "'front' cover the whole border of every image" in caplog.text and "invert the masks" in caplog.text
    centre = ORIGIN + SPACING * torch.tensor([12.0, 11.0, 10.0], dtype=torch.float64)
    inner = torch.stack([centre - 0.5, centre + 0.5])  # a box deep inside the object
    with pytest.raises(InputError, match="fills the whole bounds box.*enlarge the bounds"):
        carve(masks, cams, inner, torch.tensor([3, 3, 3]))


def test_silhouette_files_with_bad_keys_or_images(tmp_path):
    from artiseg.errors import ArtisegError

    _, cams, masks, bounds, resolution = _scene()
    arrays = {"masks": masks.numpy(), "K": cams.K.numpy(), "Rt": cams.Rt.numpy(), "bounds": bounds.numpy(),
              "resolution": resolution.numpy()}  # fmt: skip
    for key in ("masks", "K", "resolution"):
        np.savez(tmp_path / "s.npz", **{**arrays, key: arrays[key].astype(str)})
        with pytest.raises(ArtisegError, match=f"{key} must hold numbers, got dtype <U"):
            load_silhouettes(tmp_path / "s.npz")
    folder = tmp_path / "f"
    folder.mkdir()
    write_folder(folder, masks, cams, bounds, resolution)
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(folder / "cam1" / "._0000.png")  # a macOS sidecar: skipped
    m, c, *_ = load_silhouettes(folder)
    assert torch.equal(m, masks) and c.names == ("cam0", "cam1", "cam2", "cam3")
    soft = masks[0, 1].numpy().astype(np.float32) * 0.6  # a float image of 0 and 0.6: not a mask
    Image.fromarray(soft, "F").save(folder / "cam1" / "0000.tif")
    (folder / "cam1" / "0000.png").unlink()
    (folder / "cam1" / "0001.png").rename(folder / "cam1" / "0001.tif")
    for cam in (0, 2, 3):
        for f in range(2):
            (folder / f"cam{cam}" / f"{f:04d}.png").rename(folder / f"cam{cam}" / f"{f:04d}.tif")
    with pytest.raises(InputError, match="0000.tif is not binary"):
        load_silhouettes(folder)
    Image.fromarray(masks[0, 1].numpy().astype(np.float32), "F").save(folder / "cam1" / "0000.tif")  # 0 and 1
    m, *_ = load_silhouettes(folder)
    assert torch.equal(m, masks)
    meta = json.loads((folder / "cameras.json").read_text())
    for change, match in (
        ({"bounds": "0 0 0 24 24 24"}, "'bounds' must be numbers"),
        ({"resolution": ["24", "x", "24"]}, "'resolution' must be numbers"),
        ({"cameras": [{**meta["cameras"][0], "name": ".."}, *meta["cameras"][1:]]}, "camera name '..' is not"),
        ({"cameras": [{**meta["cameras"][0], "K": [[None] * 3] * 3}, *meta["cameras"][1:]]}, "K of camera.s. 'cam0'"),
    ):
        (folder / "cameras.json").write_text(json.dumps({**meta, **change}))
        with pytest.raises(InputError, match=match):
            load_silhouettes(folder)
    (folder / "cameras.json").write_text(json.dumps(meta))
    for f in range(2):  # camera 3's images at another size
        Image.fromarray(np.zeros((48, 48), np.uint8)).save(folder / "cam3" / f"{f:04d}.tif")
    with pytest.raises(InputError, match="'cam0' has 96x96 pixels but 'cam3' 48x48"):
        load_silhouettes(folder)


def test_a_16_bit_colour_png_that_reads_as_zeros_is_refused(tmp_path):
    # Pillow keeps the high byte of 16-bit colour samples: a 0/1 mask would read as empty, silently
    import struct
    import zlib

    from artiseg.hull.silhouettes import _mask_channels

    def png16(path, rgb):
        h, w, _ = rgb.shape
        raw = b"".join(b"\x00" + rgb[r].astype(">u2").tobytes() for r in range(h))

        def chunk(kind, data):
            return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

        header = struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0)  # 16 bits, colour type 2 (RGB)
        path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw))
                         + chunk(b"IEND", b""))  # fmt: skip

    mask = np.zeros((8, 8, 3), np.uint16)
    mask[2:5, 2:5] = 1
    png16(tmp_path / "a.png", mask)
    with pytest.raises(InputError, match="16-bit colour PNG that reads as all 0"):
        _mask_channels(tmp_path / "a.png")
    mask[2:5, 2:5] = 65535  # its high byte survives: read as it is
    png16(tmp_path / "b.png", mask)
    colour, alpha = _mask_channels(tmp_path / "b.png")
    assert alpha is None and int((colour > 0).sum()) == 9


def test_sub_points_fill_each_voxel_evenly_about_its_centre():
    from artiseg.hull.carving import subpoints as _subpoints

    centres = torch.tensor([[1.0, 2.0, 3.0], [-4.0, 0.0, 5.5]], dtype=torch.float64)
    spacing = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    for s in (1, 2, 4):
        sub = _subpoints(centres, spacing, s)
        assert sub.shape == (2, s**3, 3)
        assert torch.allclose(sub.mean(1), centres, atol=1e-12)  # centred on the voxel centre
        half = (s - 1) / (2 * s) * spacing  # the outermost sub-points, 1/(2s) of a voxel inside its faces
        assert torch.allclose(sub.amax(1) - centres, half.expand(2, 3)) and torch.allclose(centres - sub.amin(1), half)


def test_unsigned_16_to_64_bit_masks_are_read():
    # torch has no max of uint16-64 on the CPU: read as 0/1 and 0/65535 like the other integer masks
    _, cams, masks, bounds, resolution = _scene()
    want = carve(masks, cams, bounds, resolution).volumes
    for dtype, on in ((np.uint16, 65535), (np.uint32, 1), (np.uint64, 255)):
        m = masks.numpy().astype(dtype) * dtype(on)
        assert torch.equal(carve(m, cams, bounds, resolution).volumes, want), dtype
