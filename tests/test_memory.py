"""Handing freed memory back to the system (artiseg.core.memory): it returns what the allocator holds freed, the
fit calls it in its loops, and the results do not change."""

from __future__ import annotations

import os
import platform
import sys

import numpy as np
import pytest
import torch

import artiseg
from artiseg.core import distance, engine, memory, starts
from artiseg.core import fit as fit_module
from artiseg.scenes.arm import make_arm

glibc = pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc", reason="malloc_trim is glibc's"
)


def _resident_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@glibc
def test_release_freed_returns_the_holes_a_heap_keeps():
    # A freed 16 MB block raises glibc's mmap threshold, so the 1 MB blocks after it come from the heap; freeing
    # every other one leaves 1 MB holes between live blocks, which no free() hands back: they stay resident until
    # trimmed.
    np.ones(16 * 2**18, dtype=np.float32)  # 16 MB, allocated and freed
    blocks = [np.ones(2**18, dtype=np.float32) for _ in range(96)]  # 96 x 1 MB, every page touched
    live = blocks[1::2]
    del blocks
    before = _resident_mb()
    assert memory.release_freed() is True
    after = _resident_mb()
    assert before - after > 24, (before, after)  # of the 48 MB of holes
    assert all(float(b.sum()) == 2**18 for b in live)  # what is live is untouched


def test_release_freed_does_nothing_where_the_c_library_has_no_trim(monkeypatch):
    monkeypatch.setattr(memory, "_trim", lambda: None)
    assert memory.release_freed() is False


@pytest.mark.filterwarnings("ignore:parts the motion does not tell apart")
def test_the_fit_releases_in_its_loops_and_its_result_does_not_change(monkeypatch):
    arm = make_arm(frames=9, grid=24)
    config = artiseg.FitConfig()
    kept = artiseg.fit(arm.volumes, 3, config=config)
    calls = {"n": 0}

    def count() -> bool:
        calls["n"] += 1
        return False

    for module in (distance, engine, fit_module, starts):
        monkeypatch.setattr(module, "release_freed", count)
    plain = artiseg.fit(arm.volumes, 3, config=config)
    # once per chunk of distance fields, tracked motion, EM iteration (the start's included) and chunk of the final
    # refinement, and once before the result
    assert calls["n"] >= len(plain.history) + 3
    assert torch.equal(plain.labels, kept.labels)
    assert torch.equal(plain.poses, kept.poses)
    assert torch.equal(plain.posterior, kept.posterior)


@pytest.mark.filterwarnings("ignore:parts the motion does not tell apart", "ignore:the motion tells")
def test_a_given_count_frees_the_em_fields_before_the_final_refinement_and_fits_the_same(monkeypatch):
    arm = make_arm(frames=9, grid=24)
    freed = artiseg.fit(arm.volumes, 3)
    seen = {}
    original = engine.EMEngine.release_fields

    def spy(self):
        original(self)
        seen["em"] = self.problem.fields
        with pytest.raises(ValueError, match="not stored"):
            self.em_problem.residuals(self.problem.points.new_zeros(1, 1, 3, 3), self.problem.points.new_zeros(1, 1, 3))

    monkeypatch.setattr(engine.EMEngine, "release_fields", spy)
    again = artiseg.fit(arm.volumes, 3)
    assert seen["em"].nbytes == 0 and len(seen["em"]) == 9  # the same frames, nothing stored
    monkeypatch.setattr(engine.EMEngine, "release_fields", lambda self: None)
    kept = artiseg.fit(arm.volumes, 3)
    for a in (again, kept):
        assert torch.equal(a.labels, freed.labels) and torch.equal(a.poses, freed.poses)
        assert torch.equal(a.posterior, freed.posterior)
    calls = []
    monkeypatch.setattr(engine.EMEngine, "release_fields", lambda self: calls.append(self))
    merging = artiseg.fit(
        arm.volumes, 3, config=artiseg.FitConfig(parts=artiseg.config.fit.PartsOptions(unidentified="merge"))
    )
    assert not calls  # merging runs EM again on the fields: they are kept
    assert merging.labels.shape == freed.labels.shape


def test_em_fields_in_blocks_read_as_float_and_fit_the_same(monkeypatch):
    # Over 256 MiB of float32 EM fields (a long sequence on a fine grid), a fit keeps them in int16 blocks; each
    # read materialises its frames. Forced here on a small arm: the fields within half a step of the float32 ones
    # (the final fields' bound), the fit's labels the same, and its motions of the arm and forearm (106 and 78
    # voxels) within 0.05 voxel on their voxels, on average over the frames; the 23-voxel hand, which the motion does
    # not tell from the forearm (the warning), moves by up to 2 voxels with that rounding. A frame's pose is only as
    # fixed as its cost is curved: the pose solver stops where a step's gain falls under the cost's float32 rounding,
    # and along a direction its few voxels hardly constrain that leaves the forearm of one frame up to 0.13 voxel
    # from the other fit's (0.045 with the avx2 kernels, 0.126 with the default ones; 0.008 and 0.018 on average).
    from artiseg.core import fit as fitmod
    from artiseg.core.distance import BlockFields, fit_fields

    arm = make_arm(frames=9, grid=24)
    keep = [0, 4, 8]
    em, _ = fit_fields(arm.volumes, 1.0, band=6.0, smooth=1.0, final_smooth=0.6, keep=keep)
    blocks, _ = fit_fields(arm.volumes, 1.0, band=6.0, smooth=1.0, final_smooth=0.6, keep=keep, compact_em=True)
    assert isinstance(blocks, BlockFields) and blocks.rows == em.rows and blocks.nbytes < em.nbytes / 2
    dense, reference = blocks.frames(keep).dense(), em.frames(keep).dense()
    top = reference.abs().flatten(1).amax(1).view(-1, 1, 1, 1)
    assert bool(((dense - reference).abs() <= top / 32767 / 2 + 4 * torch.finfo(torch.float32).eps * top).all())
    with pytest.raises(ValueError, match="not stored"):
        blocks.frames([1]).dense()
    assert blocks.released().nbytes == 0 and len(blocks.released()) == 9
    assert not fitmod.compact_em_fields(51, 64**3) and fitmod.compact_em_fields(51, 128**3)  # 51 MB, 408 MB
    # The staged start alone: init.method=best runs the cluster start too, and on this small arm that start's fit
    # moves by 106 of 414 voxels with the blocks' rounding (both times it wins on its decided share, 0.720 and 0.686
    # against 0.657 and 0.676): the start's sensitivity, not the fields' storage, which this tests.
    staged = artiseg.FitConfig(init=artiseg.config.InitOptions(method="staged"))
    plain = artiseg.fit(arm.volumes, 3, config=staged)
    monkeypatch.setattr(fitmod, "_EM_FIELD_BYTES", 0)
    compact = artiseg.fit(arm.volumes, 3, config=staged)
    assert torch.equal(compact.labels, plain.labels)
    index = torch.nonzero(plain.labels).double()
    homogeneous = torch.cat([index, torch.ones(len(index), 1, dtype=index.dtype)], 1)
    labels = plain.labels[plain.labels > 0]
    for part in (1, 2):
        mine = homogeneous[labels == part]
        moved = [torch.einsum("tij,pj->tpi", r.poses[:, part - 1], mine) for r in (plain, compact)]
        assert float((moved[0] - moved[1]).norm(dim=-1).mean()) < 0.05
