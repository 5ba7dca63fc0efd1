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
