"""The package's layers: what each may import, and no import cycles between modules (lazy imports
inside functions included; ``docs/architecture.md`` has the layers)."""

from __future__ import annotations

import ast
import collections
from pathlib import Path

import gcs

ROOT = Path(gcs.__file__).parent

PACKAGES = {"errors", "config", "resources", "lifeline", "geometry", "messages", "inertial", "vision", "slam", "pipeline", "sim", "link", "record",
            "server", "eval", "bench", "cli"}
# Each package and the gcs packages it must not import (the layers above it).
FORBIDDEN = {
    "errors": PACKAGES,
    "config": PACKAGES - {"errors"},
    "resources": PACKAGES - {"errors"},
    "lifeline": PACKAGES,
    "geometry": {"link", "sim", "vision", "slam", "inertial", "pipeline", "record", "server", "eval", "bench", "cli"},
    "messages": {"link", "sim", "vision", "slam", "inertial", "pipeline", "record", "server", "eval", "bench", "cli"},
    "inertial": {"link", "sim", "vision", "slam", "pipeline", "record", "server", "eval", "bench", "cli"},
    "vision": {"link", "sim", "slam", "pipeline", "record", "server", "eval", "bench", "cli"},
    "slam": {"link", "sim", "vision", "pipeline", "record", "server", "eval", "bench", "cli"},
    "pipeline": {"link", "sim", "record", "server", "eval", "bench", "cli"},
    "sim": {"pipeline", "record", "server", "eval", "bench", "cli"},
    "link": {"pipeline", "server", "eval", "bench", "cli"},
    "record": {"server", "eval", "bench", "cli"},
    "server": {"eval", "bench", "cli"},
    "eval": {"bench", "cli"},
    "bench": {"cli"},
}


def _modules() -> dict[str, Path]:
    modules = {}
    for path in ROOT.rglob("*.py"):
        parts = ["gcs", *path.relative_to(ROOT).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    return modules


def _imports(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Every gcs module each module imports, anywhere in it (``from pkg import sub`` is ``pkg.sub``)."""
    edges: dict[str, set[str]] = collections.defaultdict(set)
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "gcs":
                for alias in node.names:
                    sub = f"{node.module}.{alias.name}"
                    edges[name].add(sub if sub in modules else node.module)
            elif isinstance(node, ast.Import):
                edges[name].update(a.name for a in node.names if a.name.split(".")[0] == "gcs")
    return edges


def _package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "gcs"


def test_no_package_imports_a_layer_above_it():
    modules = _modules()
    wrong = []
    for module, imported in _imports(modules).items():
        forbidden = FORBIDDEN.get(_package(module), set())
        for target in imported:
            package = _package(target)
            if package != _package(module) and package in forbidden:
                wrong.append(f"{module} imports {target}")
    assert wrong == []


def test_no_import_cycles():
    modules = _modules()
    edges = _imports(modules)
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        path.append(module)
        for target in sorted(edges.get(module, ())):
            if module.startswith(target + "."):
                continue  # a module reading its own package's names (its __init__ runs first anyway)
            if state.get(target) == 1:
                cycles.append(path[path.index(target):] + [target])
            elif target not in state:
                visit(target, path)
        path.pop()
        state[module] = 2

    for module in sorted(modules):
        if module not in state:
            visit(module, [])
    assert cycles == []


def test_the_check_sees_an_import_where_it_is():
    # the walk reads lazy imports too: the command line's eval dispatch imports the live harness there
    assert "gcs.eval.live" in _imports(_modules())["gcs.eval.command"]
