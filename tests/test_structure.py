"""The package structure the docs promise: no import cycles inside a package."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _graph(package: str) -> dict[str, set[str]]:
    """module -> the modules of the same package it imports (module level and inside functions)."""
    mods = {p.stem for p in (ROOT / package).glob("*.py")}
    graph = {}
    for m in mods:
        deps = set()
        tree = ast.parse((ROOT / package / f"{m}.py").read_text())
        # Imports for type checkers only never run: they cannot make a cycle.
        for node in ast.walk(tree):
            if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
                node.body = []
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level == 1 and node.module:
                    deps.add(node.module.split(".")[0])
                elif node.level == 1:
                    deps |= {a.name for a in node.names}
                elif node.module and node.module.startswith(f"{package}."):
                    deps.add(node.module.split(".")[1])
            elif isinstance(node, ast.Import):
                deps |= {a.name.split(".")[1] for a in node.names if a.name.startswith(f"{package}.")}
        graph[m] = {d for d in deps if d in mods and d != m}
    return graph


@pytest.mark.parametrize("package", ["bench", "methods", "scenes"])
def test_no_import_cycles(package):
    graph = _graph(package)
    state: dict[str, int] = {}

    def visit(m, path):
        if state.get(m) == 1:
            raise AssertionError(f"import cycle in {package}: {' -> '.join(path + [m])}")
        if state.get(m) == 2:
            return
        state[m] = 1
        for d in sorted(graph[m]):
            visit(d, path + [m])
        state[m] = 2

    for m in sorted(graph):
        visit(m, [])
