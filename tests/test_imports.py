"""The package's import graph: importing any module prints nothing, and no two modules import
each other, directly or around a loop (at import time or lazily inside a function)."""

from __future__ import annotations

import ast
import collections
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# The installed packages and the folders they come from (pyproject.toml's package-dir).
PACKAGES = {"icarus_jax": "icarus_jax", "icarus_jax.envs": "envs", "icarus_jax.train": "train",
            "icarus_jax.eval": "eval", "icarus_jax.export": "export"}


def package_modules() -> dict[str, Path]:
    modules = {}
    for package, folder in PACKAGES.items():
        for path in sorted((ROOT / folder).glob("*.py")):
            modules[package if path.stem == "__init__" else f"{package}.{path.stem}"] = path
    return modules


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the package modules it imports anywhere in its source."""
    graph = collections.defaultdict(set)
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            graph[name] |= {t for t in targets if t in modules and t != name}
    return graph


def cycles(graph: dict[str, set[str]], nodes) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_loop_of_three():
    graph = collections.defaultdict(set, {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}})
    assert cycles(graph, "abcd") == [["a", "b", "c"]]


def test_the_package_has_no_import_cycle():
    modules = package_modules()
    assert len(modules) > 40 and "icarus_jax.train.policy" in modules
    assert cycles(import_graph(modules), modules) == []


def test_importing_any_module_prints_nothing():
    # A fresh interpreter imports every module of the package; its stdout and stderr stay empty
    # (MJX's "Failed to import warp" lines included).
    # (`__main__` modules are the commands: importing one runs it.)
    probe = "import importlib, sys\nfor m in sys.argv[1:]:\n    importlib.import_module(m)\n"
    names = [m for m in package_modules() if not m.endswith(".__main__")]
    out = subprocess.run([sys.executable, "-c", probe, *names], capture_output=True, text=True,
                         timeout=300, cwd=ROOT.parent)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout == "" and out.stderr == "", (out.stdout + out.stderr)[-2000:]
