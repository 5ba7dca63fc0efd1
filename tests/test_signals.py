"""SIGTERM at every step of a write leaves nothing behind: no temporary or probe file, no staging folder, and the
output either absent or whole.

Each case runs a command through :func:`artiseg.cli.main` (which turns SIGTERM into an exception that unwinds like
Ctrl-C) and makes one step of the write -- one call of ``mkstemp``, ``mkdtemp``, ``chmod``, ``fsync``, ``close``,
``unlink`` or ``replace`` -- send SIGTERM to the process right after it returns, as a ``kill`` arriving there would.
The folder is then checked. The steps are counted in a clean run first, so every call on the write path is hit.
"""

import os
import signal
import tempfile

import numpy as np
import pytest

import artiseg
from artiseg.cli import main

pytestmark = pytest.mark.skipif(
    not hasattr(signal, "pthread_sigmask") or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL,
    reason="needs POSIX signal masks and SIGTERM's default action in this process",
)

STEPS = [(tempfile, "mkstemp"), (tempfile, "mkdtemp"), (os, "chmod"), (os, "fsync"), (os, "close"), (os, "unlink"),
         (os, "replace")]  # fmt: skip


def _instrument(monkeypatch, kill_at):
    """Count the calls of every step; with ``kill_at = (name, n)``, SIGTERM right after the n-th call of ``name``."""
    counts = dict.fromkeys((name for _, name in STEPS), 0)
    for module, name in STEPS:
        real = getattr(module, name)

        def step(*args, _real=real, _name=name, **kwargs):
            out = _real(*args, **kwargs)
            counts[_name] += 1
            if kill_at == (_name, counts[_name]):
                os.kill(os.getpid(), signal.SIGTERM)
            return out

        monkeypatch.setattr(module, name, step)
    return counts


def _cases(run, tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        counts = _instrument(mp, None)
        assert run(tmp_path_factory.mktemp("count")) == 0
    return [(name, n) for name, total in counts.items() for n in range(1, total + 1)]


def _left(folder):
    """Every hidden entry left anywhere under ``folder``."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob(".*"))


def _synth(folder):
    return main(["synth", "arm", "--out", str(folder / "out" / "arm.npz"), "--frames", "3", "--grid", "16"])


def test_a_killed_write_of_one_file_leaves_nothing_or_the_whole_file(tmp_path_factory, monkeypatch, capsys):
    cases = _cases(_synth, tmp_path_factory)
    assert ("mkstemp", 2) in cases and ("replace", 1) in cases  # the probe and the file itself were seen
    for case in cases:
        folder = tmp_path_factory.mktemp("kill")
        with pytest.MonkeyPatch.context() as mp:
            _instrument(mp, case)
            code = _synth(folder)
        assert code in (0, 143), (case, code)
        assert _left(folder) == [], (case, _left(folder))
        out = folder / "out" / "arm.npz"
        if out.exists():  # whole: it loads
            with np.load(out) as data:
                assert data["volumes"].shape == (3, 16, 16, 16), case
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    capsys.readouterr()


@pytest.fixture(scope="module")
def result_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("result")  # 20^3: every part keeps voxels (at 16^3 the hand has 4)
    arm = artiseg.make_arm(frames=3, grid=20)
    artiseg.fit(arm.volumes, 3, config=artiseg.config_from_dict({"em": {"iterations": 2}})).save(d / "r.npz")
    return d / "r.npz"


@pytest.mark.slow
@pytest.mark.parametrize("existing", [False, True], ids=["new folder", "replacing a folder"])
def test_a_killed_export_leaves_the_folder_as_it_was_or_complete(result_file, tmp_path_factory, existing, capsys):
    def export(folder):
        out = folder / "x"
        if existing and not out.exists():
            out.mkdir()
            (out / "old.txt").write_text("old")
        return main(["export", str(result_file), "--out", str(out), "--overwrite"])

    cases = _cases(export, tmp_path_factory)
    # the staging folder, the first file's temporary and the publishing renames: the first and last of each
    wanted = {(n, k) for n, k in cases if k in (1, 2) or (n, k + 1) not in cases}
    for case in sorted(wanted):
        folder = tmp_path_factory.mktemp("kill")
        with pytest.MonkeyPatch.context() as mp:
            _instrument(mp, case)
            code = export(folder)
        assert code in (0, 143), (case, code)
        assert _left(folder) == [], (case, _left(folder))
        names = sorted(p.name for p in (folder / "x").iterdir()) if (folder / "x").exists() else []
        complete = "kinematics.json" in names and "motion.glb" in names
        assert names in ([], ["old.txt"]) or (complete and "old.txt" not in names), (case, names)
        assert existing or names != ["old.txt"]
    capsys.readouterr()
