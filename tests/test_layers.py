"""The package's layers: imports run one way, from the layer that uses to the layer used.

Each module of artiseg belongs to one layer (below); a module may import modules of its own layer and of the layers
below it, never of a layer above it, and no import -- deferred into a function, or hidden under ``TYPE_CHECKING`` --
is exempt. Within a layer the subpackages must not import each other in a cycle.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "artiseg"

LAYERS = [  # lowest first
    {"errors", "scalars", "checks", "_legacy"},
    {"config", "io"},
    {"core"},
    {"hull", "metrics", "kinematics"},
    {"scenes", "export"},
    {"cli", "__main__"},
]
LEVEL = {name: level for level, names in enumerate(LAYERS) for name in names}


def _unit(module: str) -> str:
    """The top-level name under artiseg a dotted module belongs to (``artiseg.core.em`` -> ``core``); names of the
    package root itself (``artiseg``, ``artiseg.__version__``) -> ``__init__``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LEVEL else "__init__"


def _imports(path: Path, source: str | None = None) -> list[tuple[str, int]]:
    """Every artiseg module the file ``path`` (or ``source`` as if it were that file) imports, absolute, with its
    line."""
    rel = path.relative_to(ROOT.parent).with_suffix("")
    package = list(rel.parts[:-1])
    found = []
    for node in ast.walk(ast.parse(path.read_text() if source is None else source)):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
                names = [target] if node.module else [f"{target}.{a.name}" for a in node.names]
            else:
                names = [node.module or ""]
            found += [(n, node.lineno) for n in names if n.startswith("artiseg")]
        elif isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names if a.name.startswith("artiseg")]
    return found


MODULES = sorted(p for p in ROOT.rglob("*.py") if p.name != "__init__.py" or p.parent != ROOT)


def test_every_top_level_module_has_a_layer():
    units = {p.relative_to(ROOT).parts[0].removesuffix(".py") for p in MODULES}
    assert units <= set(LEVEL), f"give these a layer in tests/test_layers.py: {sorted(units - set(LEVEL))}"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_imports_a_higher_layer(path):
    own = path.relative_to(ROOT).parts[0].removesuffix(".py")
    wrong = [
        f"line {line}: {target} (layer {LEVEL[_unit(target)]} > {LEVEL[own]})"
        for target, line in _imports(path)
        if _unit(target) != "__init__" and LEVEL[_unit(target)] > LEVEL[own]
    ]
    assert not wrong, f"artiseg/{path.relative_to(ROOT)} imports a higher layer: " + "; ".join(wrong)


def test_nothing_below_the_top_imports_the_package_root():
    # `from artiseg import x` inside the package would import everything (the root imports every layer)
    wrong = [
        f"artiseg/{p.relative_to(ROOT)}:{line}"
        for p in MODULES
        if p.relative_to(ROOT).parts[0] not in ("cli", "__main__.py")
        for target, line in _imports(p)
        if _unit(target) == "__init__" and target != "artiseg.__version__"
    ]
    assert not wrong, wrong


def test_no_import_cycle_between_modules():
    graph = {}
    for p in MODULES:
        name = ".".join(p.relative_to(ROOT.parent).with_suffix("").parts).removesuffix(".__init__")
        graph[name] = {t for t, _ in _imports(p)}
    modules = set(graph)
    edges = {m: {t for t in ts if t in modules and t != m} for m, ts in graph.items()}
    # a package's __init__ re-exporting its own modules is not a cycle of code: leave those edges out
    edges = {m: {t for t in ts if not t.startswith(m + ".")} for m, ts in edges.items()}
    state, path = {}, []

    def visit(m):
        state[m] = "open"
        path.append(m)
        for t in sorted(edges[m]):
            if state.get(t) == "open":
                cycle = path[path.index(t) :] + [t]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        path.pop()
        state[m] = "done"

    for m in sorted(edges):
        if m not in state:
            visit(m)


@pytest.mark.parametrize(
    ("source", "target"),
    [
        ("from ..cli import main\n", "artiseg.cli"),
        ("def f():\n    import artiseg.export.meshes\n", "artiseg.export.meshes"),
        (
            "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ..kinematics import tree\n",
            "artiseg.kinematics",
        ),
    ],
)
def test_the_check_sees_relative_deferred_and_hidden_imports(source, target):
    found = _imports(ROOT / "core" / "probe.py", source)  # a core module that does not exist
    assert [t for t, _ in found] == [target] and LEVEL[_unit(target)] > LEVEL["core"]
