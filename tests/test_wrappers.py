"""The episode wrappers: pool auto-reset draws courses as `build_gates` does, freeze-on-done holds
an episode's end. (Pool order, stage changes and reuse counting: tests/test_env.py.)"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from conftest import N_STAGES, RANDOM_POOL, course_features
from icarus_jax.envs.course import build_gates

N_REFERENCE = 4096  # direct `build_gates` draws per stage


def test_pool_resets_draw_courses_like_build_gates(env, random_rollout_256):
    # Every episode that a reset started in the random 256-env run (20 refreshes cycling through
    # the stages) against direct draws of the same stage: means and spreads of the first gates'
    # poses and apertures, the start pose and the gate count.
    r = random_rollout_256
    draw = jax.jit(jax.vmap(lambda stage, k: course_features(build_gates(env.table.at(stage), k)),
                            in_axes=(None, 0)))
    assert r["stages_seen"].all()
    for stage in range(N_STAGES):
        n = int(r["starts"][stage])
        distinct = int(r["distinct_starts"][stage])
        assert distinct >= 3 * RANDOM_POOL, (stage, distinct)  # several refreshes' worth
        mean = r["feature_sum"][stage] / n
        std = np.sqrt(np.maximum(r["feature_sq_sum"][stage] / n - mean**2, 0.0))
        ref = np.asarray(draw(stage, jax.random.split(jax.random.PRNGKey(100 + stage), N_REFERENCE)))
        ref_mean, ref_std = ref.mean(0), ref.std(0)
        # A reused start counts once: the sample is worth at most its distinct draws.
        se = np.sqrt(ref_std**2 / distinct + ref_std**2 / N_REFERENCE)
        np.testing.assert_array_less(np.abs(mean - ref_mean), 5.0 * se + 1e-4, err_msg=f"stage {stage} means")
        np.testing.assert_array_less(np.abs(std - ref_std), 0.2 * ref_std + 1e-4, err_msg=f"stage {stage} spreads")
    # More resets than the pool holds happened within some iterations, and were counted.
    assert r["reused"] > 0 and r["starts"].sum() == r["distinct_starts"].sum() + r["reused"]


def test_freeze_on_done_holds_the_terminal_state(short_step):
    short, step = short_step
    state = short.reset(jax.random.PRNGKey(4))
    for _ in range(3):
        state = step(state, jnp.full(4, 0.3, jnp.float32))  # not weakly typed: no retrace
    assert float(state.done) == 1.0  # the 3-step limit
    terminal = jax.tree_util.tree_map(np.asarray, state)
    for _ in range(2):
        state = step(state, jnp.full(4, -1.0, jnp.float32))
    # Every leaf, physics included, is the terminal step's, though the actions went on.
    for a, b in zip(jax.tree_util.tree_leaves(terminal), jax.tree_util.tree_leaves(state)):
        np.testing.assert_array_equal(a, np.asarray(b))
    assert int(state.info["outcome"].episode_steps) == 3


def test_default_pool_covers_an_iteration_of_128_step_episodes():
    from icarus_jax.envs.wrappers import default_pool_size

    for num_envs, unroll in ((8192, 32), (256, 32), (64, 16), (10, 2048)):  # presets' shapes
        size = default_pool_size(num_envs, unroll)
        assert size >= num_envs // 4 and size * 128 >= num_envs * unroll, (num_envs, unroll, size)
    assert default_pool_size(8192, 32) == 2048  # the GPU default's measured pool, unchanged
    assert default_pool_size(10, 2048) == 160  # the seed preset: 20480 steps / 128


def test_reset_draws_each_envs_start_and_the_pool_as_separate_draws_would(env):
    # One batched `start` serves the envs and the pool at once; every leaf must be what the two
    # separate draws give: each env's own start from the course start, and the pool a refresh
    # would draw from the reset's pool key (with stage mixing and starts along the course on).
    # Integers (keys, stages, gate counts) exactly; floats to rounding, since separately compiled
    # programs may fuse the same arithmetic differently (another draw would differ by metres).
    from icarus_jax.envs.wrappers import _POOL_STREAM, POOL_KEY, AutoResetWrapper

    wrapped = AutoResetWrapper(env, pool_size=6, stage_mix=0.5, start_along=0.5)
    keys = jax.random.split(jax.random.PRNGKey(11), 4)
    stage, progress, difficulty = 2, 0.25, 0.75
    state = jax.jit(lambda k: wrapped.reset(k, stage, progress, difficulty))(keys)

    own = jax.jit(jax.vmap(lambda k: env.state_from_start(env.start(k, stage, progress, 0, difficulty), progress)))(keys)
    pool = jax.jit(lambda k: wrapped._draw(k, stage, progress, difficulty))(jax.random.fold_in(keys[0], _POOL_STREAM))
    info = dict(state.info)
    got_pool = info.pop(POOL_KEY)
    for a, b in zip(jax.tree_util.tree_leaves(got_pool), jax.tree_util.tree_leaves(pool)):
        _same(a, b)
    assert set(info) == set(own.info) | {"final_obs"}
    _same(info.pop("final_obs"), own.obs)
    for a, b in zip(jax.tree_util.tree_leaves(state.replace(info=info)), jax.tree_util.tree_leaves(own)):
        _same(a, b)
    assert int(got_pool.stage) == stage and int(got_pool.used) == 0


def _same(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype
    if np.issubdtype(a.dtype, np.floating):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    else:
        np.testing.assert_array_equal(a, b)
