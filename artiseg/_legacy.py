"""The module names of artiseg before its subpackages (0.1 and earlier), kept importable.

``import artiseg.warp`` or ``from artiseg.mstep import optimize_poses`` still work: each old name is the module
that now holds the same code (``artiseg.core.warp``, ``artiseg.core.mstep``), imported on first use with a
``DeprecationWarning`` that names the new place.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings
from types import ModuleType

__all__ = ["MOVED"]

MOVED = {  # old module under artiseg -> where it lives now
    "grid": "core.grid", "poses": "core.poses", "distance": "core.distance", "warp": "core.warp",
    "likelihood": "core.likelihood", "mrf": "core.mrf", "estep": "core.estep", "mstep": "core.mstep",
    "state": "core.state", "start": "core.starts", "em": "core.em", "result": "core.result", "fit": "core.fit",
    "volumes": "io.volumes", "synthetic": "scenes.arm", "meshes": "export.meshes", "render": "export.figures",
    "articulate": "kinematics.articulate",
}  # fmt: skip


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds ``artiseg.<old>`` and hands out the module now at ``artiseg.<new>`` under both names."""

    def __init__(self) -> None:
        self._specs: dict[str, importlib.machinery.ModuleSpec] = {}  # alias -> the real module's own spec

    def find_spec(
        self, fullname: str, path: object = None, target: object = None
    ) -> importlib.machinery.ModuleSpec | None:
        prefix, _, old = fullname.partition(".")
        if prefix != "artiseg" or old not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        new = "artiseg." + MOVED[spec.name.partition(".")[2]]
        warnings.warn(f"{spec.name} is now {new}; import it from there", DeprecationWarning, stacklevel=3)
        module = importlib.import_module(new)
        self._specs[spec.name] = module.__spec__
        return module

    def exec_module(self, module: ModuleType) -> None:
        """Nothing to run: the module was imported under its new name, whose spec the import machinery has just
        overwritten with the alias's; it is set back."""
        module.__spec__ = self._specs.pop(module.__spec__.name)


if not any(isinstance(f, _Alias) for f in sys.meta_path):
    sys.meta_path.append(_Alias())
