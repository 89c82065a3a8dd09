"""The layout of ``formation.tools`` (issue 18): sub-packages with no import circle among its modules.

The import graph is read from the source (every ``import`` statement, also those inside functions
and under ``TYPE_CHECKING``: a lazy import only hides a circle), and each module is also imported
alone in a fresh interpreter (slow), which fails on a circle that breaks at import time.
"""

import ast
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import formation.tools

TOOLS = Path(formation.tools.__file__).parent


def tools_modules() -> dict[str, Path]:
    """Every module under formation.tools by dotted name (packages by their ``__init__.py``)."""
    out = {"formation.tools": TOOLS / "__init__.py"}
    for info in pkgutil.walk_packages([str(TOOLS)], prefix="formation.tools."):
        rel = Path(*info.name.split(".")[2:])
        out[info.name] = TOOLS / rel / "__init__.py" if info.ispkg else (TOOLS / rel).with_suffix(".py")
    return out


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The formation.tools modules that module ``name`` imports, with the packages that importing them runs."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            continue
        for t in targets:
            parts = t.split(".")
            for i in range(3, len(parts) + 1):  # formation.tools.x.y also runs formation.tools.x
                if ".".join(parts[:i]) in modules:
                    found.add(".".join(parts[:i]))
    found.discard(name)
    return {m for m in found if not name.startswith(m + ".")}  # a module's own packages run before it


def test_no_import_circle_under_tools():
    modules = tools_modules()
    graph = {name: imports_of(name, path, modules) for name, path in modules.items()}
    state: dict[str, int] = {}  # 1: on the path, 2: done
    circles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                circles.append(path[path.index(nxt):] + [node, nxt] if nxt in path else [node, nxt])
            elif nxt not in state:
                visit(nxt, path + [node])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [])
    assert not circles, "import circles under formation.tools:\n" + "\n".join(" -> ".join(c) for c in circles)
    assert len(modules) > 30 and any(graph.values())  # the walk found the modules and their imports


def test_the_sub_packages_exist_and_say_what_they_are_for():
    for sub in ("cli", "launch", "logs", "foxglove", "sweeps", "bench"):
        init = TOOLS / sub / "__init__.py"
        assert init.exists(), f"tools/{sub}/ is not a package"
        assert ast.get_docstring(ast.parse(init.read_text())), f"tools/{sub}/__init__.py has no docstring"


@pytest.mark.slow
@pytest.mark.parametrize("module", sorted(tools_modules()))
def test_each_tools_module_imports_alone(module):
    r = subprocess.run([sys.executable, "-c", f"import {module}"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
