"""Files: atomic writes, volume files in both formats."""

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import box_sequence

from artiseg.errors import InputError
from artiseg.io.atomic import atomic_write, save_npz_atomic
from artiseg.io.volumes import VolumeSequence, load_volumes, save_volumes


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "r.npz"
    save_npz_atomic(path, {"a": np.arange(3)})
    with pytest.raises(RuntimeError):
        with atomic_write(path) as fh:
            fh.write(b"half a file")
            raise RuntimeError("the run died")
    assert [p.name for p in tmp_path.iterdir()] == ["r.npz"]
    assert np.load(path)["a"].tolist() == [0, 1, 2]


def test_npz_round_trip_keeps_spacing_origin_and_extras(tmp_path):
    seq = VolumeSequence(
        box_sequence(), spacing=(0.5, 1.0, 2.0), origin=(1.0, 2.0, 3.0), extras={"gt_labels": np.ones(3)}
    )
    back = load_volumes(save_volumes(tmp_path / "v.npz", seq))
    assert torch.equal(back.volumes, seq.volumes)
    assert back.spacing.tolist() == [0.5, 1.0, 2.0] and back.origin.tolist() == [1.0, 2.0, 3.0]
    assert back.extras["gt_labels"].tolist() == [1.0, 1.0, 1.0]


def test_npy_stack(tmp_path):
    np.save(tmp_path / "v.npy", box_sequence().numpy())
    seq = load_volumes(tmp_path / "v.npy")
    assert seq.frames == 3 and seq.shape == (16, 16, 16) and seq.spacing.tolist() == [1.0, 1.0, 1.0]


def test_wrong_suffix_and_misspelled_key(tmp_path):
    with pytest.raises(InputError, match="expected a .npz or .npy"):
        load_volumes(tmp_path / "v.tif")
    np.savez(tmp_path / "v.npz", volumez=box_sequence().numpy())
    with pytest.raises(InputError, match="did you mean 'volumez'"):
        load_volumes(tmp_path / "v.npz")


def test_output_errors_name_the_output_not_a_temporary_file(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(NotADirectoryError, match="afile is a file, not a folder") as err:
        save_npz_atomic(tmp_path / "afile" / "deeper" / "r.npz", {"a": np.zeros(1)})
    assert err.value.filename == str(tmp_path / "afile" / "deeper" / "r.npz")
    proc = Path("/proc")  # a folder no one can make files in, root included (Linux)
    if not proc.is_dir():
        pytest.skip("no /proc here")
    with pytest.raises(OSError) as err:
        save_npz_atomic(proc / "r.npz", {"a": np.zeros(1)})
    assert err.value.filename == str(proc / "r.npz") and ".part" not in str(err.value)


def test_output_checks_make_nothing_and_npy_data_that_looks_like_a_zip_reads(tmp_path):
    from artiseg.io.atomic import check_output_file

    check_output_file(tmp_path / "a" / "b" / "r.npz")
    assert list(tmp_path.iterdir()) == []  # no folder, no probe left: folders are made when the file is written
    data = np.zeros((2, 4, 4, 4), np.float32)
    data[:, 1:3, 1:3, 1:3] = 1.0
    data.reshape(-1)[10] = np.frombuffer(b"PK\x05\x06", np.float32)[0]  # a zip's end-record bytes in the data
    np.save(tmp_path / "v.npy", data)
    assert (tmp_path / "v.npy").read_bytes().find(b"PK\x05\x06") > 0
    assert load_volumes(tmp_path / "v.npy").volumes.shape == (2, 4, 4, 4)
