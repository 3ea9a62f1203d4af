"""The package tree: every import of hdfd_cli goes down the layers or stays in its own package,
the module import graph has no cycle (lazy imports inside functions included), and every
module is under 800 lines. The test suite: no test module imports another, and importing
them writes nothing."""

from __future__ import annotations

import ast
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

import hdfd_cli
from hdfd_cli import _moved

PACKAGE = Path(hdfd_cli.__file__).parent
LAYERS = {"io": 0, "models": 1, "synth": 1, "lightfield": 1, "methods": 2, "steps": 3, "cli": 4}
"""Sub-package -> layer; top-level modules are layer 0 (``__main__``: the top). Layer 0 (the
top-level modules and the ``io`` package) may be imported from anywhere; the cycle test
keeps it acyclic."""


def _modules() -> dict[str, Path]:
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        found[".".join(parts)] = path
    return found


def _imports(modules: dict[str, Path]) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            else:
                continue
            graph[name] |= {t for t in targets if t in modules and t != name}
    return graph


def _place(module: str) -> tuple[int, str | None]:
    """(layer, sub-package or None for a top-level module)."""
    parts = module.split(".")
    if parts[1:] == ["__main__"]:
        return 9, None
    if len(parts) > 2 or (len(parts) == 2 and parts[1] in LAYERS):
        return LAYERS[parts[1]], parts[1]
    return 0, None


GRAPH = _imports(_modules())


def test_the_tree_has_capability_packages_and_few_top_level_modules():
    top = [m for m in GRAPH if _place(m) == (0, None)]
    assert set(LAYERS) <= {m.split(".")[1] for m in GRAPH if m.count(".") >= 1}
    assert len(top) <= 14, sorted(top)


def test_nothing_imports_upward_or_across():
    wrong = []
    for module, targets in GRAPH.items():
        layer, package = _place(module)
        for target in targets:
            t_layer, t_package = _place(target)
            if target == "hdfd_cli" or t_layer == 0 and t_package in (None, "io"):
                continue
            if t_layer > layer or (t_layer == layer and t_package != package):
                wrong.append(f"{module} -> {target}")
    assert not wrong


def test_the_import_graph_has_no_cycle():
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(node: str, stack: list[str]) -> bool:
        state[node] = 1
        for target in sorted(GRAPH[node]):
            if state.get(target) == 1:
                cycle.extend([*stack[stack.index(target) :], target])
                return True
            if target not in state and visit(target, [*stack, target]):
                return True
        state[node] = 2
        return False

    for start in sorted(GRAPH):
        if start not in state and visit(start, [start]):
            break
    assert not cycle, " -> ".join(cycle)


@pytest.mark.parametrize("old", sorted(_moved.MOVED))
def test_the_old_module_paths_import_the_moved_modules(old):
    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match="moved to"):
        module = importlib.import_module(old)
    assert module is importlib.import_module(_moved.MOVED[old])


def test_the_old_package_paths_re_export_the_old_modules():
    from hdfd_cli import cli, lightfield, methods

    assert cli.main is cli.app.main and methods.resolve_model is methods.model.resolve_model
    assert lightfield.decode_lightfield is lightfield.decode.decode_lightfield


MAX_MODULE_LINES = 800
SPLIT_ELSEWHERE: set[str] = set()
"""Modules over the limit that another branch splits (none left: the light-field container
and decoder were split on the issue-22 branch)."""


def test_every_module_is_under_800_lines():
    long = {
        str(path.relative_to(PACKAGE.parent)): n
        for path in _modules().values()
        if (n := len(path.read_text(encoding="utf-8").splitlines())) >= MAX_MODULE_LINES
    }
    assert set(long) <= SPLIT_ELSEWHERE, long


TESTS = Path(__file__).parent


def test_no_test_module_imports_another():
    """Helpers live in tests/fakes.py and conftest.py, never in a test module."""
    test_modules = {p.stem for p in TESTS.glob("test_*.py")}
    found = []
    for path in sorted(TESTS.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            else:
                continue
            found += [f"{path.name}: {n}" for n in names if n.split(".")[-1] in test_modules]
    assert not found


@pytest.mark.slow
def test_importing_the_test_modules_writes_nothing(tmp_path):
    """Collection writes no file: every test module imported in a fresh process whose working
    folder and TMPDIR are empty folders leaves both empty (and the tests folder unchanged)."""
    work, tmp = tmp_path / "cwd", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    before = sorted(p.name for p in TESTS.iterdir())
    code = (
        "import importlib, pathlib, sys\n"
        f"sys.path.insert(0, {str(TESTS)!r})\n"
        f"for p in sorted(pathlib.Path({str(TESTS)!r}).glob('test_*.py')):\n"
        "    importlib.import_module(p.stem)\n"
    )
    env = {**os.environ, "TMPDIR": str(tmp), "PYTHONDONTWRITEBYTECODE": "1"}
    subprocess.run([sys.executable, "-c", code], cwd=work, env=env, check=True, timeout=300)
    assert not list(work.iterdir()) and not list(tmp.iterdir())
    assert sorted(p.name for p in TESTS.iterdir()) == before
