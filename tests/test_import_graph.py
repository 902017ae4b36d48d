"""atmom's import graph (with its plug-in atmom_cpu) has no circle, counting every import, those
inside functions and TYPE_CHECKING blocks too; nothing under atmom imports the plug-in; and
importing the trainer loads no Pallas."""

import ast
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).parents[1]


def _import_graph() -> dict[str, set[str]]:
    """Module -> the modules of atmom and atmom_cpu it imports anywhere in its source."""
    paths = {}
    for package in ("atmom", "atmom_cpu"):
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            paths[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph = {}
    for name, path in paths.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the module's own package up
                    package = name.split(".")[: -node.level + (path.stem == "__init__") or None]
                    base = ".".join([*package, *([base] if base else [])])
                targets |= {base, *(f"{base}.{a.name}" for a in node.names)}
        graph[name] = {t for t in targets if t in paths and t != name}
    return graph


def _circle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m):
        state[m] = 1
        path.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return path[path.index(n):] + [n]
            if n not in state and (found := visit(n)):
                return found
        state[m] = 2
        path.pop()
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_no_import_circle_and_the_core_never_imports_the_plug_in():
    graph = _import_graph()
    assert {"atmom.bc.train", "atmom.bc.step_trace", "atmom_cpu"} <= set(graph)
    assert "atmom.bc.step" in graph["atmom_cpu"]  # the graph sees imports of submodules
    assert _circle(graph) is None, " -> ".join(_circle(graph))
    assert _circle({"a": {"b"}, "b": {"a"}}) == ["a", "b", "a"]
    core = [m for m, deps in graph.items() if m.startswith("atmom.") or m == "atmom"]
    assert not [m for m in core if any(d.startswith("atmom_cpu") for d in graph[m])]


@pytest.mark.slow
def test_importing_the_trainer_loads_no_pallas():
    code = ("import sys, atmom.bc.train, atmom.bc.fit, atmom.bc.bcnd; "
            "print([m for m in sys.modules if m.startswith('jax.experimental.pallas')])")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True)
    assert out.stdout.strip() == "[]"
