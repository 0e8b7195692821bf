"""The house's shape: no module imports another that imports it back (at any depth, imports
inside functions included), and both packages stand on persim_core, which stands on neither."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("persim_core", "persim_gym", "persim_agent")


def _imports() -> dict[str, set[str]]:
    """Module -> the persim modules it imports (package ``__init__`` files left out: importing a
    package's submodule runs its ``__init__``, which is not a dependency of the submodule's)."""
    files = {".".join(f.relative_to(ROOT).with_suffix("").parts): f
             for p in PACKAGES for f in (ROOT / p).rglob("*.py") if f.name != "__init__.py"}
    graph = {}
    for name, file in files.items():
        found = set()
        for node in ast.walk(ast.parse(file.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                found |= {node.module, *(f"{node.module}.{a.name}" for a in node.names)}
            elif isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
        graph[name] = {m for m in found if m in files and m != name}
    return graph


def test_no_import_circle():
    graph, state, circles = _imports(), {}, []

    def visit(module: str, path: list[str]) -> None:
        state[module] = "open"
        for dep in sorted(graph[module]):
            if state.get(dep) == "open":
                circles.append(" -> ".join(path[path.index(dep):] + [module, dep]))
            elif dep not in state:
                visit(dep, path + [module])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [])
    assert len(graph) > 30 and circles == []


def test_core_stands_on_neither_package():
    graph = _imports()
    core = {m: deps for m, deps in graph.items() if m.startswith("persim_core.")}
    assert set(core) >= {"persim_core.files", "persim_core.backend", "persim_core.tables",
                         "persim_core.paper"}
    assert all(d.startswith("persim_core.") for deps in core.values() for d in deps)
    gym_side = {d for m, deps in graph.items() if m.startswith("persim_gym.") for d in deps}
    assert not any(d.startswith("persim_agent.") for d in gym_side)
