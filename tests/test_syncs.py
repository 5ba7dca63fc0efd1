"""Host reads inside the EM loop: an EM iteration reads back once (its record and how many points the pose solver
packs for each part), so that on an accelerator the loop never waits on the device more than that.

On the CPU a read costs nothing and the pose solver stops early on it (``artiseg.core.mstep.reads_are_free``);
these tests turn that off, as on an accelerator, and count the reads with a dispatch mode: every op that makes the
host wait on a device's result (a Python scalar from a tensor, a data-dependent shape such as ``nonzero`` or a boolean
index, a linear-algebra error check) and every ``Tensor.tolist``. With CUDA, ``torch.cuda.set_sync_debug_mode``
checks the same on the device (the test at the end).
"""

from __future__ import annotations

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import artiseg.core.mstep as mstep
from artiseg.config.fit import FitConfig
from artiseg.core.engine import EMEngine
from artiseg.core.fit import _problems
from artiseg.core.starts import Starts
from artiseg.scenes import make_arm

_SYNCING = {"_local_scalar_dense", "nonzero", "masked_select", "_linalg_check_errors", "is_nonzero", "equal",
            "_unique2", "unique_dim", "unique_consecutive"}  # fmt: skip


class HostReads(TorchDispatchMode):
    """Counts the ops that read a tensor's value back to the host (``reads``: their names, in order)."""

    def __init__(self) -> None:
        super().__init__()
        self.reads: list[str] = []
        self.active = False

    def __enter__(self):
        self.active = True
        return super().__enter__()

    def __exit__(self, *exc):
        self.active = False
        return super().__exit__(*exc)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        boolean_index = name.startswith("index") and any(
            isinstance(i, torch.Tensor) and i.dtype == torch.bool
            for a in args
            if isinstance(a, (list, tuple))
            for i in a  # fmt: skip
        )
        if name in _SYNCING or boolean_index:
            self.reads.append(name)
        return func(*args, **(kwargs or {}))


@pytest.fixture
def counted(monkeypatch):
    """A :class:`HostReads` that also counts ``Tensor.tolist`` (which bypasses the dispatcher), with the pose
    solver's early exit off, as on an accelerator."""
    monkeypatch.setattr(mstep, "reads_are_free", lambda device: False)
    mode = HostReads()
    tolist = torch.Tensor.tolist

    def counting_tolist(self):
        if mode.active:
            mode.reads.append("tolist")
        return tolist(self)

    monkeypatch.setattr(torch.Tensor, "tolist", counting_tolist)
    return mode


def _engine(device: str = "cpu") -> tuple[EMEngine, object]:
    scene = make_arm(frames=7, grid=20)
    volumes = scene.volumes.to(device)
    config = FitConfig()
    problem, final, flat = _problems(volumes, volumes[0], torch.ones(3, dtype=torch.float64), config)
    engine = EMEngine(problem, flat, tuple(volumes.shape[1:]), 3, config, 1.0, None, final)
    return engine, Starts(engine).start(config.init.method).state


@pytest.fixture(scope="module")
def started():
    return _engine()


def test_an_em_iteration_reads_back_once(started, counted):
    engine, state = started
    state = engine.iterate(state)  # warm: lazy set-up stays out of the count
    with counted:
        new = engine.iterate(state)
    assert counted.reads == ["tolist"], counted.reads
    record = new.history[-1]
    assert isinstance(record.label_change, float) and isinstance(record.beta, float)


def test_the_pose_solver_gives_the_same_poses_with_and_without_its_early_exit(started, monkeypatch):
    engine, state = started
    early = engine.iterate(state)
    monkeypatch.setattr(mstep, "reads_are_free", lambda device: False)
    full = engine.iterate(state)
    assert torch.equal(early.rotation, full.rotation) and torch.equal(early.translation, full.translation)
    assert torch.equal(early.posterior, full.posterior)
    assert torch.equal(early.alpha, full.alpha) and torch.equal(early.beta, full.beta)  # update_mrf's early exit too


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_an_em_iteration_does_not_wait_on_the_gpu_but_for_its_one_read():
    engine, state = _engine("cuda")
    state = engine.iterate(state)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("warn")
    try:
        with pytest.warns(UserWarning) as caught:
            engine.iterate(state)
    finally:
        torch.cuda.set_sync_debug_mode(0)
    assert len([w for w in caught if "synchroniz" in str(w.message)]) == 1, [str(w.message) for w in caught]
