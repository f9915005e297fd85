"""icarus_jax.runtime: the persistent compilation cache (on by default, an off switch, the user's
own setting kept) and MJX's two Warp lines dropped from every command, nothing else."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from icarus_jax.runtime import drop_warp_lines, enable_compile_cache

ROOT = Path(__file__).resolve().parents[1]


def _env(tmp_path: Path, **extra: str) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("ICARUS_JAX_CACHE", "ICARUS_JAX_NO_COMPILE_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    env.update(XDG_CACHE_HOME=str(tmp_path / "xdg"), JAX_PLATFORMS="cpu", **extra)
    return env


def _run(args: list[str], env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


def test_eval_command_prints_no_warp_line_and_fills_the_cache(tmp_path):
    out = _run(["-m", "icarus_jax.eval", "--pilot", "scripted", "--episodes", "2", "--max-steps", "50"],
               _env(tmp_path))
    assert out.returncode == 0, out.stderr
    text = out.stdout + out.stderr
    assert "Failed to import" not in text
    assert "completion rate" in out.stdout and "grade" in out.stdout  # the KPI table still prints
    cache = tmp_path / "xdg" / "icarus_jax" / "xla"
    assert cache.is_dir() and any(cache.iterdir())  # the rollout's compile was kept


@pytest.fixture
def no_cache_config(monkeypatch, tmp_path):
    """This process with no cache directory chosen yet (conftest's choice restored afterwards)."""
    import jax
    before = jax.config.jax_compilation_cache_dir
    min_time = jax.config.jax_persistent_cache_min_compile_time_secs
    for name in ("ICARUS_JAX_CACHE", "ICARUS_JAX_NO_COMPILE_CACHE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    jax.config.update("jax_compilation_cache_dir", None)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 5.0)  # JAX's default is 1 s
    yield jax.config
    jax.config.update("jax_compilation_cache_dir", before)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_time)


def test_cache_goes_to_the_user_cache_directory(no_cache_config, tmp_path):
    expected = tmp_path / "xdg" / "icarus_jax" / "xla"
    assert enable_compile_cache() == expected and expected.is_dir()
    assert no_cache_config.jax_compilation_cache_dir == str(expected)
    # Every program is kept: a start's ~100 small set-up programs read back faster than they compile.
    assert no_cache_config.jax_persistent_cache_min_compile_time_secs == 0.0


def test_off_switch_leaves_the_cache_off(no_cache_config, monkeypatch, tmp_path):
    monkeypatch.setenv("ICARUS_JAX_NO_COMPILE_CACHE", "1")
    assert enable_compile_cache() is None
    assert no_cache_config.jax_compilation_cache_dir is None
    assert not (tmp_path / "xdg").exists()


def test_a_cache_directory_the_user_chose_is_kept(no_cache_config, monkeypatch, tmp_path):
    # Set in JAX by the user (JAX_COMPILATION_CACHE_DIR lands there when jax is imported) ...
    no_cache_config.update("jax_compilation_cache_dir", str(tmp_path / "jax_own"))
    assert enable_compile_cache() == tmp_path / "jax_own"
    # ... or through ours.
    no_cache_config.update("jax_compilation_cache_dir", None)
    monkeypatch.setenv("ICARUS_JAX_CACHE", str(tmp_path / "ours"))
    assert enable_compile_cache() == tmp_path / "ours"
    assert no_cache_config.jax_compilation_cache_dir == str(tmp_path / "ours")


def test_only_the_warp_lines_are_dropped():
    text = ("Failed to import warp: No module named 'warp'\n"
            "something else MJX says\n"
            "Failed to import mujoco_warp: No module named 'warp'\n"
            "  Failed to import warp: indented, not MJX's line\n")
    assert drop_warp_lines(text) == "something else MJX says\n  Failed to import warp: indented, not MJX's line\n"


def test_threefry_compiles_straight_line_on_the_cpu_with_the_same_numbers():
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax._src.random.threefry2x32 import _threefry2x32_lowering
    from jax.extend.random import threefry_2x32

    from icarus_jax.runtime import unroll_threefry_on_cpu

    assert unroll_threefry_on_cpu() and unroll_threefry_on_cpu()  # in place, and again
    hash_fn = jax.jit(threefry_2x32)
    # Known-answer vectors of Threefry-2x32-20 (Salmon et al. 2011, Random123's kat_vectors).
    for key, count, expected in [
            ((0x00000000, 0x00000000), (0x00000000, 0x00000000), (0x6B200159, 0x99BA4EFE)),
            ((0xFFFFFFFF, 0xFFFFFFFF), (0xFFFFFFFF, 0xFFFFFFFF), (0x1CB996FC, 0xBB002BE7)),
            ((0x13198A2E, 0x03707344), (0x243F6A88, 0x85A308D3), (0xC4923A9C, 0x483DF7A0))]:
        out = hash_fn(jnp.asarray(key, jnp.uint32), jnp.asarray(count, jnp.uint32))
        assert tuple(int(v) for v in np.asarray(out)) == expected
    # The program has no loop left, and a batch of draws equals JAX's rolled (looped) form bit
    # for bit: the random numbers of every run are what they were before.
    keys = jax.random.split(jax.random.PRNGKey(7), 64)
    draw = jax.vmap(lambda k: jax.random.uniform(k, (5,)))
    assert "while" not in jax.jit(draw).lower(keys).as_text()
    k1, k2 = (jnp.uint32(0x1234), jnp.uint32(0xBEEF))
    x1, x2 = jnp.arange(4096, dtype=jnp.uint32), jnp.arange(4096, 8192, dtype=jnp.uint32)
    rolled = jax.jit(lambda *a: _threefry2x32_lowering(*a, use_rolled_loops=True))(k1, k2, x1, x2)
    straight = jax.jit(threefry_2x32)(jnp.stack([k1, k2]), jnp.concatenate([x1, x2]))
    np.testing.assert_array_equal(np.concatenate([np.asarray(r) for r in rolled]), np.asarray(straight))


# A fresh interpreter that records every child process and reports what the command left behind.
_NO_CHILD_PROBE = r"""
import json, os, sys
children = []
sys.addaudithook(lambda ev, args: children.append(str(args[1])[:80]) if ev == "subprocess.Popen" else None)
from icarus_jax.train.cli import main
code = main(sys.argv[1:])
print(json.dumps({"code": code, "children": children, "glfw": "glfw" in sys.modules,
                  "MUJOCO_GL": os.environ.get("MUJOCO_GL"), "mjx": "mujoco.mjx" in sys.modules}))
"""


def test_the_train_command_starts_no_child_process_and_loads_no_opengl(tmp_path):
    # A bad value is refused after the set-up (MuJoCo and MJX imported), before anything compiles.
    env = {k: v for k, v in _env(tmp_path).items() if k != "MUJOCO_GL"}
    out = _run(["-c", _NO_CHILD_PROBE, "--preset", "smoke", "--num-envs", "0", "--out", str(tmp_path / "r")], env)
    assert out.returncode == 0, out.stderr
    seen = json.loads(out.stdout.strip().splitlines()[-1])
    assert seen["code"] == 2 and "num_envs" in out.stderr  # the bad value, named
    assert seen["mjx"] and seen["children"] == [] and not seen["glfw"]
    assert seen["MUJOCO_GL"] is None  # the process's environment is as it was


def test_a_mujoco_gl_the_user_set_is_kept(tmp_path):
    code = "import os; from icarus_jax.runtime import configure; configure(compile_cache=False, gl=False); print(os.environ['MUJOCO_GL'])"
    out = _run(["-c", code], _env(tmp_path, MUJOCO_GL="egl"))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "egl"


def test_the_benches_hashless_threefry_is_the_stand_in_it_says(tmp_path):
    """bench --threefry none: threefry2x32 lowered as (x1 + k1, x2 ^ k2), in a process of its own
    (a lowering is process-wide); the real hash gives other words."""
    code = """
import jax, jax.numpy as jnp, numpy as np
from jax.extend.random import threefry_2x32
key = jnp.array([0x12345678, 0x9ABCDEF0], jnp.uint32); count = jnp.arange(6, dtype=jnp.uint32) * 977
real = np.asarray(jax.jit(threefry_2x32)(key, count))
from bench.common import install_hashless_threefry
install_hashless_threefry()
fake = np.asarray(jax.jit(lambda k, c: threefry_2x32(k, c))(key, count))  # a new function: lowered again
x1, x2 = np.asarray(count[:3]), np.asarray(count[3:])
print(int((fake == np.concatenate([x1 + np.uint32(0x12345678), x2 ^ np.uint32(0x9ABCDEF0)])).all()), int((real != fake).all()))
"""
    out = _run(["-c", code], _env(tmp_path))
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-2:] == ["1", "1"]


_BACKEND_PROBE = r"""
import json, sys
from icarus_jax import runtime
from icarus_jax.train import cli
seen = {}
def start_backend():
    seen["mjx_imported_before"] = "mujoco.mjx" in sys.modules
    runtime.start_backend()
    seen["started"] = [t.name for t in runtime._BACKEND]
cli.start_backend = start_backend
code = cli.main(sys.argv[1:])
runtime._BACKEND[0].join()
runtime.start_backend()  # once per process: no second thread
seen.update(code=code, threads=len(runtime._BACKEND), alive=runtime._BACKEND[0].is_alive())
print(json.dumps(seen))
"""


def test_the_train_command_starts_the_backend_on_a_thread_before_its_imports(tmp_path):
    """The backend's thread starts before MuJoCo and MJX are imported (so that it overlaps those
    imports), once per process, and a command refused at once (a bad value: exit 2) still exits
    cleanly with it."""
    out = _run(["-c", _BACKEND_PROBE, "--preset", "smoke", "--num-envs", "0", "--out", str(tmp_path / "r")],
               _env(tmp_path))
    assert out.returncode == 0, out.stderr
    seen = json.loads(out.stdout.strip().splitlines()[-1])
    assert seen["mjx_imported_before"] is False
    assert seen["started"] == ["icarus-backend"] and seen["threads"] == 1 and seen["alive"] is False
    assert seen["code"] == 2 and "num_envs" in out.stderr
