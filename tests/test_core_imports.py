"""The core (`icarus_jax/`) depends on nothing above it: no module of envs/, train/, eval/ or
export/ is imported by a core module, at import time or lazily inside a function."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parents[1] / "icarus_jax"
CORE_MODULES = sorted("icarus_jax" if p.stem == "__init__" else f"icarus_jax.{p.stem}" for p in CORE.glob("*.py"))
UPPER = ("icarus_jax.envs", "icarus_jax.train", "icarus_jax.eval", "icarus_jax.export")

# Run in a fresh interpreter: import one module, print which upper-layer modules got loaded.
_PROBE = """
import importlib, json, sys
importlib.import_module(sys.argv[1])
upper = tuple(sys.argv[2:])
print(json.dumps(sorted(m for m in sys.modules if m.startswith(upper))))
"""


def test_the_core_is_what_the_test_thinks():
    assert {"icarus_jax.config", "icarus_jax.checkpoint", "icarus_jax.errors"} <= set(CORE_MODULES)


def test_importing_a_core_module_loads_no_upper_module():
    # One fresh interpreter per module (started together: most of the time is Python's start-up).
    root = CORE.parent
    procs = {m: subprocess.Popen([sys.executable, "-c", _PROBE, m, *UPPER], cwd=root, text=True,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE) for m in CORE_MODULES}
    loaded = {}
    for module, proc in procs.items():
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, f"import {module} failed: {err.strip().splitlines()[-1:]}"
        loaded[module] = json.loads(out.strip().splitlines()[-1])
    assert loaded == {m: [] for m in CORE_MODULES}


@pytest.mark.parametrize("module", CORE_MODULES)
def test_no_core_module_imports_an_upper_module_even_lazily(module):
    path = CORE / ("__init__.py" if module == "icarus_jax" else f"{module.split('.')[-1]}.py")
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names += [node.module] + [f"{node.module}.{a.name}" for a in node.names]
    assert [n for n in names if n.startswith(UPPER)] == []
