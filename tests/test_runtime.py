"""icarus_jax.runtime: the persistent compilation cache (on by default, an off switch, the user's
own setting kept) and MJX's two Warp lines dropped from every command, nothing else."""

from __future__ import annotations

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
