"""The package structure the docs promise: one namespace, rooms that import only downwards, no cycles.

Every rule walks the packages recursively, so a module moved into a subfolder stays checked.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# installed name -> folder in the repository (pyproject.toml's package-dir)
FOLDERS = {"uwbench.scenes": "scenes", "uwbench.methods": "methods", "uwbench.bench": "bench", "uwbench": "uwbench"}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT)
    for name, folder in FOLDERS.items():
        if rel.parts[0] == folder:
            parts = [*name.split("."), *rel.with_suffix("").parts[1:]]
            return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    raise AssertionError(path)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for folder in FOLDERS.values() for p in sorted((ROOT / folder).rglob("*.py"))}


def _imports(path: Path, name: str) -> set[str]:
    """The uwbench modules this file imports (module level and inside functions), TYPE_CHECKING blocks aside."""
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            node.body = []
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")
                base = ".".join(up[: len(up) - node.level + 1] + ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
    return {m for m in out if m == "uwbench" or m.startswith("uwbench.")}


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {m: {d for d in _imports(p, m) if d in mods and d != m} for m, p in mods.items()}


def test_every_module_is_found():
    """The walk sees the rooms' subfolders (a flat glob would drop them)."""
    mods = _modules()
    assert {"uwbench.bench.rig.detect", "uwbench.bench.harness.sweep", "uwbench.bench.runtime.executor",
            "uwbench.methods.sun_ga", "uwbench.scenes.optics", "uwbench"} <= set(mods)


def test_no_import_cycles():
    graph = _graph()
    state: dict[str, int] = {}

    def visit(m, path):
        if state.get(m) == 1:
            raise AssertionError(f"import cycle: {' -> '.join(path + [m])}")
        if state.get(m) == 2:
            return
        state[m] = 1
        for d in sorted(graph[m]):
            if d.startswith(m + ".") or m.startswith(d + "."):
                continue  # a package and its own modules
            visit(d, path + [m])
        state[m] = 2

    for m in sorted(graph):
        visit(m, [])


# room -> the rooms it must not import. Each room may use uwbench.core; methods see no truth and no
# renderer; the rig toolchain works on photos without the harness; the runtime knows no stage.
FORBIDDEN = {
    "uwbench.core": ("uwbench.scenes", "uwbench.methods", "uwbench.bench"),
    "uwbench.api": ("uwbench.scenes", "uwbench.bench"),  # what a plugin imports: the methods' interface alone
    "uwbench.methods": ("uwbench.scenes", "uwbench.bench"),
    "uwbench.scenes": ("uwbench.methods", "uwbench.bench"),
    "uwbench.bench.runtime": ("uwbench.bench.rig", "uwbench.bench.harness", "uwbench.bench.cli"),
    "uwbench.bench.rig": ("uwbench.bench.harness", "uwbench.bench.cli"),
    "uwbench.bench.harness": ("uwbench.bench.cli",),
}


@pytest.mark.parametrize("room", sorted(FORBIDDEN))
def test_rooms_import_only_downwards(room):
    bad = []
    for m, p in _modules().items():
        if m == room or m.startswith(room + "."):
            bad += [f"{p.relative_to(ROOT)} imports {d}" for d in sorted(_imports(p, m))
                    if any(d == f or d.startswith(f + ".") for f in FORBIDDEN[room])]
    assert not bad, bad


def test_importing_every_method_loads_neither_scenes_nor_bench():
    code = ("import sys\nimport uwbench.api\nfrom uwbench import methods\nfor n in methods.available(): methods.get(n)\n"
            "bad = [m for m in sys.modules if m.startswith(('uwbench.scenes', 'uwbench.bench'))]\nassert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_one_namespace_is_installed(tmp_path):
    """From a folder outside the checkout: uwbench imports, the rooms' folder names do not."""
    code = ("import importlib.util, uwbench, uwbench.bench.cli\n"
            "assert all(importlib.util.find_spec(n) is None for n in ('bench', 'methods', 'scenes')), 'top-level room'\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=tmp_path)


def test_a_room_imported_by_its_folder_name_is_refused():
    """In the checkout the folders are on sys.path; importing one by its own name would load a second
    copy of every class (isinstance checks across the copies fail), so it is refused with the fix."""
    done = subprocess.run([sys.executable, "-c", "import methods"], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode != 0 and "import uwbench.methods" in done.stderr


def test_the_architecture_doc_lists_every_module():
    """docs/architecture.md's "Modules by room" names every module of every room, and nothing that is gone."""
    text = (ROOT / "docs" / "architecture.md").read_text()
    section = text[text.index("### Modules by room"):text.index("## Import rules")]
    listed = set()
    for block in section.split("\n**`")[1:]:
        room = block.split("`", 1)[0]
        listed |= {f"{room}.{name}" for name in re.findall(r"^\| `(\w+)` \|", block, flags=re.M)}
    rooms = {"uwbench.core", "uwbench.scenes", "uwbench.methods", "uwbench.bench"}
    have = {m for m in _modules() if m.count(".") >= 2 or m.startswith("uwbench.core.") or (m.count(".") == 1 and m not in rooms)}
    # the rooms' own packages are the headings; the methods' registry (its __init__) is a module of its own
    have = (have - {"uwbench.bench.rig", "uwbench.bench.harness", "uwbench.bench.runtime", "uwbench.bench.cli"}) | {"uwbench.methods.__init__"}
    assert sorted(have - listed) == [], "modules missing from docs/architecture.md"
    assert sorted(listed - have) == [], "docs/architecture.md lists modules that are gone"
