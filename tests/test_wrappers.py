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
