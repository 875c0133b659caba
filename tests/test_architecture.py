"""The structure the tree promises: no import cycle, a cooker that never loads Vulkan, lint clean.

The import graph is built with `ast` from the source files themselves, so a function-level import
counts as much as a top-level one (hiding a cycle inside a function still makes one at run time);
only imports under `if TYPE_CHECKING:` are left out, since they never execute. An edge goes to the
module an import names: `from . import format` names `runtime.format`, `from .scene import Scene`
names `runtime.scene`, `from runtime import open` names the package `runtime` itself. The implicit
import of a parent package that Python performs first is not an edge: every submodule has it and
it cannot form a cycle of its own.
"""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("cooker", "runtime")
VULKAN_MODULES = ("vulkan", "runtime.vk")
"""Importing either loads the Vulkan binding (and with it libvulkan); so does any module that
imports one of them, which `_reaches` follows."""
CLI = "cooker.cli"
"""The one cooker module allowed to reach the GPU stack: its `render` command does, lazily."""


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST) -> list[ast.Import | ast.ImportFrom]:
    """Every import statement that can execute: all of them but the TYPE_CHECKING blocks'."""
    found: list[ast.Import | ast.ImportFrom] = []
    stack: list[ast.AST] = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.append(node)
        stack.extend(ast.iter_child_nodes(node))
    return found


def _targets(node: ast.Import | ast.ImportFrom, module: str, is_package: bool,
             known: set[str]) -> set[str]:
    if isinstance(node, ast.Import):
        return {alias.name for alias in node.names}
    if node.level:
        base = module.split(".") if is_package else module.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        origin = ".".join(base + ([node.module] if node.module else []))
    else:
        origin = node.module or ""
    out = set()
    for alias in node.names:
        sub = f"{origin}.{alias.name}"
        out.add(sub if sub in known else origin)
    return out


def import_graph() -> dict[str, set[str]]:
    """module -> the modules of `cooker`/`runtime` (and the Vulkan binding) it imports."""
    files = {p: _module_name(p) for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")}
    known = set(files.values())
    graph: dict[str, set[str]] = {}
    for path, module in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        edges: set[str] = set()
        for node in _imports(tree):
            edges |= _targets(node, module, path.name == "__init__.py", known)
        graph[module] = {t for t in edges if t in known or t in VULKAN_MODULES} - {module}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle as a path [a, b, ..., a], or None (iterative depth-first search, three colours)."""
    colour = dict.fromkeys(graph, 0)
    for root in sorted(graph):
        if colour[root]:
            continue
        path, iters = [root], [iter(sorted(graph[root]))]
        colour[root] = 1
        while path:
            nxt = next(iters[-1], None)
            if nxt is None:
                colour[path.pop()] = 2
                iters.pop()
            elif colour.get(nxt, 2) == 1:
                return path[path.index(nxt):] + [nxt]
            elif colour.get(nxt, 2) == 0:
                colour[nxt] = 1
                path.append(nxt)
                iters.append(iter(sorted(graph[nxt])))
    return None


def _reaches(graph: dict[str, set[str]], start: str, targets: tuple[str, ...]) -> list[str] | None:
    """A chain of imports from `start` to one of `targets`, or None."""
    prev: dict[str, str | None] = {start: None}
    queue = [start]
    while queue:
        node = queue.pop(0)
        if node in targets:
            chain = [node]
            while prev[chain[-1]] is not None:
                chain.append(prev[chain[-1]])  # type: ignore[arg-type]
            return chain[::-1]
        for nxt in sorted(graph.get(node, ())):
            if nxt not in prev:
                prev[nxt] = node
                queue.append(nxt)
    return None


def test_cooker_and_runtime_have_no_import_cycle() -> None:
    assert find_cycle(import_graph()) is None, f"import cycle: {find_cycle(import_graph())}"


def test_cycle_finder_reports_a_planted_cycle() -> None:
    graph = import_graph()
    graph["runtime.format"] = graph["runtime.format"] | {"runtime.scene"}
    graph.setdefault("runtime.scene", set()).add("runtime.format")
    cycle = find_cycle(graph)
    assert cycle is not None and cycle[0] == cycle[-1]


def test_function_level_imports_are_edges_and_type_checking_ones_are_not() -> None:
    tree = ast.parse("from typing import TYPE_CHECKING\n"
                     "if TYPE_CHECKING:\n    from .a import A\n"
                     "def f():\n    from .b import B\n")
    targets = set()
    for node in _imports(tree):
        targets |= _targets(node, "runtime.x", False, {"runtime.a", "runtime.b"})
    assert targets == {"typing", "runtime.b"}


def test_no_cooker_module_but_the_cli_loads_vulkan() -> None:
    graph = import_graph()
    for module in sorted(m for m in graph if m.startswith("cooker") and m != CLI):
        chain = _reaches(graph, module, VULKAN_MODULES)
        assert chain is None, " -> ".join(chain or [])


RUFF = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
"""ruff beside the interpreter running the tests (the project's venv), else on PATH."""


@pytest.mark.skipif(RUFF is None, reason="ruff is not installed")
def test_ruff_with_the_complexity_rule_is_clean() -> None:
    ruff = str(RUFF)
    result = subprocess.run([ruff, "check", "--no-cache", "cooker", "runtime", "tests", "samples",
                             "benchmarks"], cwd=REPO, capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]


def test_readme_layout_lists_every_module() -> None:
    """The README's Layout section is the map of the tree: a module missing there is unmapped."""
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    layout = readme[readme.index("## Layout"):]
    missing = []
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).glob("*.py")):
            if path.name != "__init__.py" and f"`{path.name}`" not in layout:
                missing.append(f"{pkg}/{path.name}")
        for sub in sorted(p for p in (REPO / pkg).iterdir() if (p / "__init__.py").is_file()):
            if f"`{sub.name}/`" not in layout:
                missing.append(f"{pkg}/{sub.name}/")
    assert not missing, f"README Layout does not list: {missing}"
