"""Shared fixtures: one small env and its compiled functions, built once per test session.

JIT compilation dominates small tests on a 2-core CPU, so compiled functions are shared and a
persistent compilation cache is used across processes.
"""

from __future__ import annotations

import os

import jax
import pytest

jax.config.update("jax_compilation_cache_dir", os.environ.get("ICARUS_JAX_CACHE", os.path.expanduser("~/.cache/icarus_jax/xla")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@pytest.fixture(scope="session")
def env():
    from icarus_jax.envs import make_env
    return make_env()


@pytest.fixture(scope="session")
def batched(env):
    """Jitted, vmapped reset and step of the default env."""
    return jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
