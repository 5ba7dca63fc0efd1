"""What importing artiseg costs: the package and the command line's parser load without torch (``artiseg --help``
answers in a fraction of a second; torch takes seconds), and the lazily imported names resolve as before."""

import subprocess
import sys

import pytest

import artiseg


def _modules_after(code: str) -> set[str]:
    """The top-level modules loaded by a fresh interpreter that ran ``code``."""
    out = subprocess.run([sys.executable, "-c", f"{code}\nimport sys; print(' '.join(sorted(sys.modules)))"],
                         capture_output=True, text=True, check=True)  # fmt: skip
    return {name.split(".")[0] for name in out.stdout.split()}


@pytest.mark.parametrize(
    "code",
    [
        "import artiseg",
        "import artiseg.cli.app as app; app.build_parser()",
        "import artiseg.cli.app as app\ntry:\n    app.main(['--help'])\nexcept SystemExit:\n    pass",
        "import artiseg.cli.app as app\ntry:\n    app.main(['export', '--help'])\nexcept SystemExit:\n    pass",
        "import artiseg.config, artiseg.io.atomic, artiseg.io.readers",
    ],
)
def test_the_package_and_the_parser_load_without_torch(code):
    loaded = _modules_after(code)
    assert "artiseg" in loaded
    assert "torch" not in loaded, "a module on this path imports torch at the top: defer it into the function"


def test_lazy_names_resolve_to_the_library_objects():
    from artiseg import FitResult, fit, make_arm
    from artiseg.core.fit import fit as core_fit
    from artiseg.core.result import FitResult as core_result
    from artiseg.io import VolumeSequence, volumes
    from artiseg.scenes.arm import make_arm as scene_arm

    assert fit is core_fit and FitResult is core_result and make_arm is scene_arm
    assert VolumeSequence is volumes.VolumeSequence
    assert set(artiseg.__all__) <= set(dir(artiseg))
    for name in artiseg.__all__:
        assert getattr(artiseg, name) is not None
    assert artiseg.core.fit.fit is core_fit  # subpackages by attribute


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'fitt'"):
        artiseg.fitt  # noqa: B018
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        artiseg.io.nothing  # noqa: B018
