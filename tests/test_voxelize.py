"""Mesh and point-cloud sequences voxelised onto one grid (artiseg.hull.voxelize, artiseg.io.surfaces)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

import artiseg
from artiseg.cli.app import main
from artiseg.config.voxelize import VoxelizeOptions
from artiseg.errors import InputError
from artiseg.hull import load_sequence, voxelize, voxelize_files
from artiseg.hull.silhouettes import is_silhouettes
from artiseg.io import VolumeSequence, load_volumes
from artiseg.scenes.surfaces import labels_on_grid, save_surfaces, scene_meshes, scene_points

ONE, ZERO = torch.ones(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)


def _centres(seq: VolumeSequence) -> torch.Tensor:
    index = torch.stack(torch.meshgrid(*[torch.arange(n) for n in seq.shape], indexing="ij"), -1).double()
    return seq.origin + index * seq.spacing  # (D, H, W, 3) world


def _box_volumes(frames: int = 2) -> torch.Tensor:
    box = torch.zeros(frames, 24, 24, 24, dtype=torch.bool)
    box[:, 5:17, 6:16, 7:15] = True  # 12 x 10 x 8 = 960 voxels
    return box


def _grid(n: int) -> VolumeSequence:
    """A grid of n^3 voxels of spacing 1 at the origin (its one volume holds one voxel)."""
    volumes = torch.zeros(1, n, n, n, dtype=torch.bool)
    volumes[0, 0, 0, 0] = True
    return VolumeSequence(volumes, ONE, ZERO)


def _iou(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a & b).sum()) / float((a | b).sum())


def test_sphere_mesh_is_filled_within_one_voxel_of_its_surface():
    radius = 6.0
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=radius)  # vertices on the sphere, facets inside
    seq = voxelize([sphere, sphere], options=VoxelizeOptions(grid=24))
    r = _centres(seq).norm(dim=-1)
    h = float(seq.spacing[0])
    occ = seq.volumes[0]
    assert bool(occ[r < radius - h].all()) and not bool(occ[r > radius].any())
    # the analytic volume, to within the shell of one voxel
    assert abs(float(occ.sum()) * h**3 - 4 / 3 * np.pi * radius**3) < 4 * np.pi * radius**2 * h
    assert torch.equal(seq.volumes[0], seq.volumes[1])


def test_box_mesh_holds_exactly_the_centres_inside_it_and_records_the_grid():
    box = trimesh.creation.box(extents=(10.0, 8.0, 6.0))
    box.apply_translation((100.0, -50.0, 3.0))  # far from the world's origin
    seq = voxelize([box, box], options=VoxelizeOptions(grid=24, padding=2))
    h = 10.0 / (24 - 4)  # the longest axis: 24 voxels with 2 of padding each side
    assert torch.allclose(seq.spacing, torch.full((3,), h, dtype=torch.float64))
    assert seq.shape[0] == 24
    inside = ((_centres(seq) - torch.tensor([100.0, -50.0, 3.0])).abs() < torch.tensor([5.0, 4.0, 3.0])).all(-1)
    assert torch.equal(seq.volumes[0], inside)
    # the box sits centred, padding voxels from the border along its longest axis
    assert torch.allclose(seq.origin[0] + 1.5 * h, torch.tensor(95.0, dtype=torch.float64))  # between centres


def test_a_moved_mesh_moves_the_occupancy_along_that_axis_only():
    box = trimesh.creation.box(extents=(6.0, 5.0, 4.0))
    box.apply_translation((8.0, 10.0, 11.0))
    moved = box.copy()
    moved.apply_translation((3.0, 0.0, 0.0))  # +3 voxels along axis 0 of a grid of spacing 1
    like = _grid(24)
    seq = voxelize([box, moved], grid_like=like)
    assert int(seq.volumes[0].sum()) == 6 * 5 * 4
    assert torch.equal(seq.volumes[1], torch.roll(seq.volumes[0], 3, dims=0))


def test_marching_cubes_surfaces_voxelise_back_to_the_scene():
    arm = artiseg.make_arm(frames=3, grid=20)
    meshes = scene_meshes(arm.volumes, arm.spacing, arm.origin)
    assert all(m.is_watertight for m in meshes)
    seq = voxelize(meshes, grid_like=VolumeSequence(arm.volumes, arm.spacing, arm.origin))
    assert torch.equal(seq.volumes, arm.volumes)
    assert torch.equal(seq.spacing, arm.spacing) and torch.equal(seq.origin, arm.origin)


@pytest.mark.parametrize("with_normals", [False, True])
def test_noisy_holed_clouds_of_a_box_give_nearly_the_mesh_solid(with_normals):
    volumes = _box_volumes(3)
    meshes = scene_meshes(volumes, ONE, ZERO)
    like = VolumeSequence(volumes, ONE, ZERO)
    exact = voxelize(meshes, grid_like=like).volumes
    clouds = scene_points(meshes, count=12000, count_spread=0.3, noise=0.2, holes=4, hole_radius=1.5, seed=3)
    assert len({len(p) for p in clouds.points}) == 3  # another count in every frame
    frames = [
        np.concatenate([p, n], 1) if with_normals else p for p, n in zip(clouds.points, clouds.normals, strict=True)
    ]
    seq = voxelize(frames, grid_like=like)
    # measured: IoU >= 0.99 (at most 3 of 960 voxels differ); 0.95 allows 45 voxels, under a tenth of the box's
    # 592 surface voxels, while one layer of them lost or added would give 0.55-0.62 and fail
    for t in range(3):
        assert _iou(seq.volumes[t], exact[t]) > 0.95


def test_inward_normals_are_flipped_with_a_warning():
    volumes = _box_volumes()
    meshes = scene_meshes(volumes, ONE, ZERO)
    clouds = scene_points(meshes, count=8000, seed=1)
    frames = [np.concatenate([p, -n], 1) for p, n in zip(clouds.points, clouds.normals, strict=True)]
    with pytest.warns(UserWarning, match="inwards"):
        seq = voxelize(frames, grid_like=VolumeSequence(volumes, ONE, ZERO))
    assert _iou(seq.volumes[0], volumes[0]) > 0.95


def test_files_of_every_point_format_read_alike(tmp_path):
    volumes = _box_volumes()
    clouds = scene_points(scene_meshes(volumes, ONE, ZERO), count=6000, noise=0.1, seed=2)
    like = VolumeSequence(volumes, ONE, ZERO)
    results = []
    for suffix in (".ply", ".xyz", ".npy"):
        save_surfaces(tmp_path / suffix[1:], clouds, suffix=suffix)
        results.append(voxelize_files(tmp_path / suffix[1:], grid_like=like).volumes)
    assert torch.equal(results[0], results[1]) and torch.equal(results[0], results[2])


def test_frames_are_taken_in_the_order_of_the_numbers_in_their_names(tmp_path):
    box = trimesh.creation.box(extents=(4.0, 4.0, 4.0))
    like = _grid(20)
    for name in ["f2.stl", "f10.stl", "f1.stl"]:
        m = box.copy()
        m.apply_translation(({"f1.stl": 5, "f2.stl": 8, "f10.stl": 11}[name], 10.0, 10.0))
        (tmp_path / name).write_bytes(m.export(file_type="stl"))
    seq = voxelize_files(tmp_path, grid_like=like)
    first = [int(torch.nonzero(v)[:, 0].min()) for v in seq.volumes]
    assert first == sorted(first) and first[0] < first[-1]


def _write_boxes(folder, suffix=".ply", frames=2):
    meshes = scene_meshes(_box_volumes(frames), ONE, ZERO)
    return save_surfaces(folder, meshes, suffix=suffix)


def test_refusals_name_the_problem(tmp_path):
    # mixed suffixes
    mixed = tmp_path / "mixed"
    paths = _write_boxes(mixed, ".ply", 3)
    paths[1].rename(paths[1].with_suffix(".obj"))  # a PLY's bytes under .obj do not matter: the suffixes mix
    with pytest.raises(InputError, match="mix formats"):
        voxelize_files(mixed)
    # meshes with clouds, all .ply
    kinds = tmp_path / "kinds"
    _write_boxes(kinds, ".ply", 2)
    clouds = scene_points(scene_meshes(_box_volumes(1), ONE, ZERO), count=500, seed=0)
    np.save(kinds / "x.npy", clouds.points[0])  # another suffix: refused as a mix first
    (kinds / "x.npy").unlink()
    save_surfaces(kinds / "c", clouds)
    (kinds / "c" / "frame_000.ply").rename(kinds / "frame_009.ply")
    with pytest.raises(InputError, match="mix meshes"):
        voxelize_files(kinds)
    # an empty folder
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="holds no mesh or point-cloud files"):
        voxelize_files(tmp_path / "empty")
    # an empty mesh, an unreadable one
    (tmp_path / "e.obj").write_text("")
    with pytest.raises(InputError, match="empty"):
        voxelize_files([tmp_path / "e.obj", tmp_path / "e.obj"])
    (tmp_path / "bad.ply").write_bytes(b"ply\ngarbage")
    with pytest.raises(artiseg.errors.ArtisegError, match="bad.ply"):
        voxelize_files([tmp_path / "bad.ply", tmp_path / "bad.ply"])
    # NaN points, wrong columns
    good = clouds.points[0]
    nan = good.copy()
    nan[7, 1] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    with pytest.raises(InputError, match="NaN"):
        voxelize_files([tmp_path / "nan.npy", tmp_path / "nan.npy"])
    np.save(tmp_path / "four.npy", np.concatenate([good, good[:, :1]], 1))
    with pytest.raises(InputError, match=r"\(P, 3\)"):
        voxelize_files([tmp_path / "four.npy", tmp_path / "four.npy"])
    (tmp_path / "cols.xyz").write_text("1 2\n3 4\n")
    with pytest.raises(InputError, match="cols.xyz"):
        voxelize_files([tmp_path / "cols.xyz", tmp_path / "cols.xyz"])
    # a single frame
    with pytest.raises(InputError, match="at least 2 frames"):
        voxelize([good])
    # one frame 100 times larger (other units): named
    frames = [good, good + 1.0, good * 100.0, good]
    with pytest.raises(InputError, match=r"frame 2 .*100 times larger"):
        voxelize(frames)
    # a stray point far away
    stray = np.concatenate([good, [[1e4, 0.0, 0.0]]])
    with pytest.raises(InputError, match="frame 1 .*stray point"):
        voxelize([good, stray, good])
    # a grid too large for memory
    with pytest.raises(InputError, match="GiB|memory"):
        voxelize([good, good], options=VoxelizeOptions(voxel_size=1e-4))


def test_what_encloses_no_volume_is_refused():
    sheet = trimesh.Trimesh([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]], [[0, 1, 2], [1, 3, 2]])
    with pytest.raises(InputError, match="not closed .*encloses no volume"):
        voxelize([sheet, sheet], options=VoxelizeOptions(grid=24))
    volumes = _box_volumes()
    clouds = scene_points(scene_meshes(volumes, ONE, ZERO), count=8000, holes=1, hole_radius=5.0, seed=0)
    with pytest.raises(InputError, match="enclose no volume"):
        voxelize(clouds.points, grid_like=VolumeSequence(volumes, ONE, ZERO))


def test_a_mesh_with_a_small_hole_is_filled():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=6.0)
    holed = trimesh.Trimesh(sphere.vertices, sphere.faces[3:])  # three triangles gone
    assert not holed.is_watertight
    closed = voxelize([sphere, sphere], options=VoxelizeOptions(grid=24)).volumes
    seq = voxelize([holed, holed], options=VoxelizeOptions(grid=24))
    assert _iou(seq.volumes[0], closed[0]) > 0.97


def test_options_are_checked():
    with pytest.raises(InputError, match="grid"):
        VoxelizeOptions(grid=4)
    with pytest.raises(InputError, match="voxel_size"):
        VoxelizeOptions(voxel_size=-1.0)
    with pytest.raises(InputError, match="closing"):
        VoxelizeOptions(closing=True)


def test_cli_voxelize_writes_volumes_and_refuses_in_one_line(tmp_path, capsys):
    folder = tmp_path / "meshes"
    _write_boxes(folder, ".off", 2)
    out = tmp_path / "v.npz"
    assert main(["voxelize", str(folder), "--out", str(out), "--grid", "20", "--quiet"]) == 0
    seq = load_volumes(out)
    assert seq.volumes.shape == (2, 20, 18, 15) and seq.volumes.dtype == torch.bool
    like = tmp_path / "like.npz"
    artiseg.io.save_volumes(like, VolumeSequence(_box_volumes(), ONE, ZERO))
    out2 = tmp_path / "w.npz"
    assert main(["voxelize", *map(str, sorted(folder.iterdir())), "--out", str(out2), "--like", str(like),
                 "--quiet"]) == 0  # fmt: skip
    assert torch.equal(load_volumes(out2).volumes, _box_volumes())
    capsys.readouterr()
    bad = tmp_path / "bad.npz"
    assert main(["voxelize", str(folder), "--out", str(bad), "--like", str(like), "--grid", "20"]) == 2
    assert main(["voxelize", str(tmp_path / "nowhere"), "--out", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("artiseg: error: ") for line in err)
    assert not bad.exists()


def test_a_surface_folder_is_no_silhouette_folder(tmp_path):
    _write_boxes(tmp_path / "m", ".ply", 2)
    assert not is_silhouettes(tmp_path / "m")
    (tmp_path / "m" / "cam0").mkdir()
    (tmp_path / "m" / "cam0" / "0.png").write_bytes(b"")
    assert is_silhouettes(tmp_path / "m")  # cameras' images beside a point cloud: silhouettes


@pytest.mark.slow
def test_fit_from_a_mesh_folder(tmp_path):
    arm = artiseg.make_arm(frames=9, grid=32)
    save_surfaces(tmp_path / "arm", scene_meshes(arm.volumes, arm.spacing, arm.origin), suffix=".stl")
    seq, carved = load_sequence(tmp_path / "arm", voxelize=VoxelizeOptions(grid=32))
    assert not carved and seq.frames == 9
    result = artiseg.fit(seq, 3, progress=False)
    truth = labels_on_grid(arm.labels, arm.spacing, arm.origin, seq)
    # the arm's own 32^3 volumes fit to 0.95 (README, Limits); the margin allows for the truth read by nearest
    # voxel on another grid, whose part boundaries alias by up to half a voxel
    assert artiseg.evaluate(result.labels, truth).accuracy > 0.85
    # (artiseg fit FOLDER reads the folder through the same load_sequence, at the default grid 96: 2 minutes here,
    # too long for the suite; test_a_surface_folder_is_no_silhouette_folder holds its dispatch)
