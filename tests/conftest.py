"""Shared fixtures: one small env and its compiled functions, built once per test session.

JIT compilation dominates small tests on a 2-core CPU, so compiled functions are shared and a
persistent compilation cache is used across processes.
"""

from __future__ import annotations

import collections
import os

import jax
import jax.numpy as jnp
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


# -- shared rollouts for the racing-world tests (tests/test_env.py, test_observation.py, ...) ------
#
# Each distinct (function, batch size) compiles the env step once (~10 s on a 2-core CPU), so
# the tests share a few rollouts instead of compiling their own.

# How many times each shared rollout function was traced (a retrace is a recompile).
TRACE_COUNTS: collections.Counter = collections.Counter()


def _record(state) -> dict:
    """What the scripted rollout keeps of each step: the step's outcome (before any auto-reset)
    and the state the env continues from (after it)."""
    info, race = state.info, state.info["race"]
    keep = ("crashed", "timed_out", "lap_complete", "success", "gates_passed", "n_gates",
            "episode_steps", "episode_time_s", "episode_stage", "jerk_mean", "jerk_max",
            "truncation", "episode_done", "steps", "final_obs")
    rec = {k: info[k] for k in keep}
    rec.update(
        done=state.done, reward=state.reward, obs=state.obs, qpos=state.pipeline_state.qpos,
        qvel=state.pipeline_state.qvel, reset_n_gates=race.course.n_gates,
        reset_episode_stage=race.episode_stage, reset_start_pos=race.course.start_pos,
        reset_gate_pos=race.course.pos, applied=race.prev_applied, race_steps=race.steps,
        **state.metrics)
    return rec


@pytest.fixture(scope="session")
def trace_counts() -> collections.Counter:
    """How many times each shared rollout function has been traced so far in this session."""
    return TRACE_COUNTS


@pytest.fixture(scope="session")
def rollout(env):
    """Jitted `rollout(state, actions) -> (state, records)` of the default env: a batched state,
    actions (T, B, 4), one `lax.scan` of the vmapped step; records are stacked (T, B, ...)."""
    step = jax.vmap(env.step)

    def run(state, actions):
        TRACE_COUNTS["rollout"] += 1

        def body(s, a):
            s = step(s, a)
            return s, _record(s)

        return jax.lax.scan(body, state, actions)

    return jax.jit(run)


@pytest.fixture(scope="session")
def random_rollout(env):
    """Jitted `random_rollout(state, key, n_steps)`: i.i.d. uniform actions in [-1, 1] for
    `n_steps` (static) steps, reduced inside the scan to a few statistics (no (T, B, 73) arrays)."""
    step = jax.vmap(env.step)

    def run(state, key, n_steps):
        TRACE_COUNTS["random_rollout"] += 1
        batch = state.obs.shape[0]

        def body(carry, k):
            s, acc = carry
            a = jax.random.uniform(k, (batch, 4), minval=-1.0, maxval=1.0)
            s = step(s, a)
            ps = s.pipeline_state
            finite = jnp.all(jnp.isfinite(ps.qpos)) & jnp.all(jnp.isfinite(ps.qvel))
            acc = {
                "state_finite": acc["state_finite"] & finite,
                "reward_finite": acc["reward_finite"] & jnp.all(jnp.isfinite(s.reward)),
                "obs_finite": acc["obs_finite"] + jnp.sum(jnp.isfinite(s.obs), 0),
                "obs_within_5": acc["obs_within_5"] + jnp.sum(jnp.abs(s.obs) <= 5.0, 0),
                "obs_abs_max": jnp.maximum(acc["obs_abs_max"], jnp.max(jnp.abs(s.obs), 0)),
                "episodes": acc["episodes"] + jnp.sum(s.done),
                "crashes": acc["crashes"] + jnp.sum(s.info["crashed"]),
                "timeouts": acc["timeouts"] + jnp.sum(s.info["timed_out"]),
                "gates": acc["gates"] + jnp.sum(s.metrics["reward/gate_pass"] > 0),
                "stages_seen": acc["stages_seen"] | (
                    jnp.arange(3)[:, None] == s.info["race"].episode_stage[None, :]).any(1),
            }
            return (s, acc), None

        n_obs = state.obs.shape[1]
        acc0 = {
            "state_finite": jnp.array(True), "reward_finite": jnp.array(True),
            "obs_finite": jnp.zeros(n_obs, jnp.int32), "obs_within_5": jnp.zeros(n_obs, jnp.int32),
            "obs_abs_max": jnp.zeros(n_obs), "episodes": jnp.zeros(()), "crashes": jnp.zeros((), jnp.int32),
            "timeouts": jnp.zeros((), jnp.int32), "gates": jnp.zeros((), jnp.int32),
            "stages_seen": jnp.zeros(3, bool),
        }
        (state, acc), _ = jax.lax.scan(body, (state, acc0), jax.random.split(key, n_steps))
        return state, acc

    return jax.jit(run, static_argnums=2)


POOL_SIZE = 4096


@pytest.fixture(scope="session")
def reset_pool(batched):
    """4096 freshly reset envs (stage 0), drawn once: the rollouts below take their first 8 or
    256, the stress test all of them, so `reset` compiles for one batch size only."""
    reset, _ = batched
    return reset(jax.random.split(jax.random.PRNGKey(7), POOL_SIZE))


def take(state, n: int):
    """The first `n` envs of a batched state."""
    return jax.tree_util.tree_map(lambda x: x[:n], state)


@pytest.fixture(scope="session")
def random_rollout_256(reset_pool, random_rollout):
    """256 envs x 1000 steps of random actions; auto-resets draw stages 0, 1, 2 in turn (env i
    resets into stage i % 3), so every stage's courses, wind and randomization are exercised."""
    from icarus_jax.envs.env import set_curriculum

    n_envs, n_steps = 256, 1000
    state = take(reset_pool, n_envs)
    state = set_curriculum(state, jnp.arange(n_envs) % 3, 0.5)
    final, stats = random_rollout(state, jax.random.PRNGKey(8), n_steps)
    stats = jax.tree_util.tree_map(lambda x: jax.device_get(x), stats)
    return {"final": final, "n_envs": n_envs, "n_steps": n_steps, **stats}


# Scripted batch of 8 envs: what each env is given to do (tests/test_env.py checks the outcomes).
SCRIPT_STEPS = 210
SCRIPT = {
    "hover_timeout": 0,  # zero action at full scheduler progress: gate time budget 200 steps
    "fall_stage1": 1,  # collective thrust -1: floor crash, auto-resets into stage 1
    "random": 2,  # i.i.d. uniform actions: jerk statistics
    "nan_action": 3,  # zero action with NaNs injected
    "fall_stage2": 4,  # like fall_stage1, resets into stage 2
    "through_gate": 5,  # hover thrust, launched at 6 m/s straight at gate 1's centre
    "into_frame": 6,  # the same, aimed at the middle of gate 1's left bar
    "hover_entry_budget": 7,  # zero action at scheduler progress 0: budget 300 steps
}
LAUNCH_SPEED_MPS = 6.0


@pytest.fixture(scope="session")
def scripted(reset_pool, rollout):
    """One run of the shared `rollout` over the 8 scripted envs; returns the initial state, the
    actions, the final state and the per-step records (numpy, (T, 8, ...))."""
    import numpy as np

    from icarus_jax.envs.drone import GATE_FRAME_WIDTH_M
    from icarus_jax.envs.env import set_curriculum

    n = len(SCRIPT)
    state = take(reset_pool, n)
    stage = np.zeros(n, np.int32)
    stage[SCRIPT["fall_stage1"]], stage[SCRIPT["fall_stage2"]] = 1, 2
    progress = np.ones(n, np.float32)
    progress[SCRIPT["hover_entry_budget"]] = 0.0
    state = set_curriculum(state, jnp.asarray(stage), jnp.asarray(progress))

    # Launch two drones by setting their velocity: one at gate 1's centre, one at its left bar.
    course = state.info["race"].course
    qpos, qvel = np.asarray(state.pipeline_state.qpos), np.array(state.pipeline_state.qvel)
    for name, offset in (("through_gate", 0.0), ("into_frame", None)):
        i = SCRIPT[name]
        g, yaw, size = np.asarray(course.pos[i, 0]), float(course.yaw[i, 0]), float(course.size[i, 0])
        left = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        lateral = size / 2 + GATE_FRAME_WIDTH_M / 2 if offset is None else offset
        target = g + lateral * left
        direction = (target - qpos[i, :3]) / np.linalg.norm(target - qpos[i, :3])
        qvel[i, :3] = LAUNCH_SPEED_MPS * direction
    state = state.replace(pipeline_state=state.pipeline_state.replace(qvel=jnp.asarray(qvel)))

    actions = np.zeros((SCRIPT_STEPS, n, 4), np.float32)
    for name in ("fall_stage1", "fall_stage2"):
        actions[:, SCRIPT[name], 0] = -1.0
    rng = np.random.default_rng(0)
    actions[:, SCRIPT["random"]] = rng.uniform(-1.0, 1.0, (SCRIPT_STEPS, 4))
    i = SCRIPT["nan_action"]
    actions[3, i] = np.nan
    actions[5, i, 1] = np.nan
    actions[7:9, i, 2:] = np.nan
    actions[9, i, 0] = np.nan

    final, records = rollout(state, jnp.asarray(actions))
    records = {k: np.asarray(v) for k, v in records.items()}
    return {"initial": state, "actions": actions, "final": final, "records": records,
            "script": SCRIPT, "launch_speed_mps": LAUNCH_SPEED_MPS}
