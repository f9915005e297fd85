"""Shared fixtures: one small env and its compiled functions, built once per test session.

JIT compilation dominates small tests on a 2-core CPU, so compiled functions are shared and a
persistent compilation cache is used across processes.
"""

from __future__ import annotations

import collections

import jax
import jax.numpy as jnp
import pytest

from icarus_jax.runtime import MIN_COMPILE_TIME_S, default_cache_dir, unroll_threefry_on_cpu

# The commands' cache ($ICARUS_JAX_CACHE, else the user's), so the CLIs the tests start share it.
jax.config.update("jax_compilation_cache_dir", str(default_cache_dir()))
jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
unroll_threefry_on_cpu()  # as the commands compile (runtime.configure): the same numbers, faster


@pytest.fixture(scope="session")
def env():
    from icarus_jax.envs import make_env
    from icarus_jax.envs.rewards import RewardParams
    # The stall term switched on (it is off by default), so the budget-expiry test sees it.
    return make_env(reward=RewardParams(stall_penalty=1.0))


# Pool sizes of the shared auto-reset batches: the scripted 8 envs finish more often than 8 times
# in their run, so their pool wraps around; the random 256 envs draw from 64 starts per refresh.
SCRIPT_POOL = 8
RANDOM_POOL = 64


@pytest.fixture(scope="session")
def wrapped(env):
    """The training wrapper around the default env, one per pool size: {P: AutoResetWrapper}."""
    from icarus_jax.envs.wrappers import AutoResetWrapper
    return {p: AutoResetWrapper(env, p) for p in (SCRIPT_POOL, RANDOM_POOL)}


@pytest.fixture(scope="session")
def refresh(wrapped):
    """Jitted `refresh(state, stage, speed_progress)` of the 8-start pool wrapper."""
    return jax.jit(wrapped[SCRIPT_POOL].refresh)


# -- shared rollouts for the racing-world tests (tests/test_env.py, test_observation.py, ...) ------
#
# Each distinct (function, batch size) compiles the env step once (~10 s on a 2-core CPU), so
# the tests share a few rollouts instead of compiling their own.

# How many times each shared rollout function was traced (a retrace is a recompile).
TRACE_COUNTS: collections.Counter = collections.Counter()


def _record(state) -> dict:
    """What the scripted rollout keeps of each step: the step's outcome (before any auto-reset)
    and the state the env continues from (after it)."""
    info, race, out = state.info, state.info["race"], state.info["outcome"]
    rec = {k: getattr(out, k) for k in (
        "crashed", "timed_out", "lap_complete", "success", "gates_passed", "n_gates",
        "episode_steps", "episode_time_s", "episode_stage", "jerk_mean", "jerk_max")}
    rec.update({k: info[k] for k in ("truncation", "episode_done", "steps", "final_obs")})
    rec.update(
        done=state.done, reward=state.reward, obs=state.obs, qpos=state.pipeline_state.qpos,
        qvel=state.pipeline_state.qvel, reset_n_gates=race.course.n_gates,
        reset_episode_stage=race.episode_stage, reset_start_pos=race.course.start_pos,
        reset_gate_pos=race.course.pos, applied=race.prev_applied, race_steps=race.steps,
        pool_used=info["reset_pool"].used, **state.metrics)
    return rec


@pytest.fixture(scope="session")
def trace_counts() -> collections.Counter:
    """How many times each shared rollout function has been traced so far in this session."""
    return TRACE_COUNTS


@pytest.fixture(scope="session")
def rollout(wrapped):
    """Jitted `rollout(state, actions) -> (state, records)` of the 8-start auto-reset batch: a
    batched state, actions (T, B, 4), one `lax.scan` of the step, no refresh (the pool is the one
    in `state`); records are stacked (T, B, ...)."""
    step = wrapped[SCRIPT_POOL].step

    def run(state, actions):
        TRACE_COUNTS["rollout"] += 1

        def body(s, a):
            s = step(s, a)
            return s, _record(s)

        return jax.lax.scan(body, state, actions)

    return jax.jit(run)


N_STAGES = 3


@pytest.fixture(scope="session")
def random_rollout(wrapped):
    """Jitted `random_rollout(state, key, iterations, steps)`: `iterations` (static) as training
    runs them, each a pool refresh for stage (iteration % 3) at scheduler progress 0.5, then
    `steps` (static) steps of i.i.d. uniform actions in [-1, 1]; reduced inside the scan to a few
    statistics (no (T, B, 73) arrays), among them the sums of `course_features` of every
    episode started by a reset, per stage."""
    from icarus_jax.envs.wrappers import pool_reuse

    wrapper = wrapped[RANDOM_POOL]

    def run(state, key, iterations, steps):
        TRACE_COUNTS["random_rollout"] += 1
        batch = state.obs.shape[0]

        def body(carry, k):
            s, acc = carry
            a = jax.random.uniform(k, (batch, 4), minval=-1.0, maxval=1.0)
            s = wrapper.step(s, a)
            ps, race = s.pipeline_state, s.info["race"]
            finite = jnp.all(jnp.isfinite(ps.qpos)) & jnp.all(jnp.isfinite(ps.qvel))
            started = (s.done > 0)[:, None] & (jnp.arange(N_STAGES)[None, :] == race.episode_stage[:, None])
            f = jax.vmap(course_features)(race.course)  # (B, F)
            acc = {
                "state_finite": acc["state_finite"] & finite,
                "reward_finite": acc["reward_finite"] & jnp.all(jnp.isfinite(s.reward)),
                "obs_finite": acc["obs_finite"] + jnp.sum(jnp.isfinite(s.obs), 0),
                "obs_within_5": acc["obs_within_5"] + jnp.sum(jnp.abs(s.obs) <= 5.0, 0),
                "obs_abs_max": jnp.maximum(acc["obs_abs_max"], jnp.max(jnp.abs(s.obs), 0)),
                "episodes": acc["episodes"] + jnp.sum(s.done),
                "crashes": acc["crashes"] + jnp.sum(s.info["outcome"].crashed),
                "timeouts": acc["timeouts"] + jnp.sum(s.info["outcome"].timed_out),
                "gates": acc["gates"] + jnp.sum(s.metrics["reward/gate_pass"] > 0),
                "stages_seen": acc["stages_seen"] | started.any(0),
                "starts": acc["starts"] + jnp.sum(started, 0),
                "feature_sum": acc["feature_sum"] + started.T.astype(jnp.float32) @ f,
                "feature_sq_sum": acc["feature_sq_sum"] + started.T.astype(jnp.float32) @ (f * f),
            }
            return (s, acc), None

        def iteration(carry, xs):
            s, acc = carry
            acc = dict(acc)
            i, k = xs
            stage = i % N_STAGES
            s = wrapper.refresh(s, stage, 0.5)
            per_iteration = {k: acc.pop(k) for k in ("distinct_starts", "reused")}
            (s, acc), _ = jax.lax.scan(body, (s, acc), jax.random.split(k, steps))
            resets, reused = pool_reuse(s)
            # Distinct starts handed out this iteration: at most the pool's size.
            acc["distinct_starts"] = per_iteration["distinct_starts"].at[stage].add(resets - reused)
            acc["reused"] = per_iteration["reused"] + reused
            return (s, acc), None

        n_obs = state.obs.shape[1]
        n_feat = course_features(jax.tree_util.tree_map(lambda x: x[0], state.info["race"].course)).shape[0]
        acc0 = {
            "state_finite": jnp.array(True), "reward_finite": jnp.array(True),
            "obs_finite": jnp.zeros(n_obs, jnp.int32), "obs_within_5": jnp.zeros(n_obs, jnp.int32),
            "obs_abs_max": jnp.zeros(n_obs), "episodes": jnp.zeros(()), "crashes": jnp.zeros((), jnp.int32),
            "timeouts": jnp.zeros((), jnp.int32), "gates": jnp.zeros((), jnp.int32),
            "stages_seen": jnp.zeros(N_STAGES, bool), "starts": jnp.zeros(N_STAGES, jnp.int32),
            "feature_sum": jnp.zeros((N_STAGES, n_feat)), "feature_sq_sum": jnp.zeros((N_STAGES, n_feat)),
            "distinct_starts": jnp.zeros(N_STAGES, jnp.int32), "reused": jnp.zeros((), jnp.int32),
        }
        xs = (jnp.arange(iterations), jax.random.split(key, iterations))
        (state, acc), _ = jax.lax.scan(iteration, (state, acc0), xs)
        return state, acc

    return jax.jit(run, static_argnums=(2, 3))


def course_features(course) -> jax.Array:
    """What the course-statistics test compares, for one course: the first three gates' centres,
    yaws and apertures, the start position and heading, and the gate count."""
    return jnp.concatenate([course.pos[:3].reshape(-1), course.yaw[:3], course.size[:3],
                            course.start_pos, course.start_yaw[None],
                            course.n_gates[None].astype(jnp.float32)])


BATCH_SIZE = 4096


@pytest.fixture(scope="session")
def reset_batch(wrapped):
    """4096 freshly reset envs (stage 0) with a 64-start pool, drawn once: the rollouts below take
    their first 8 or 256, the stress test all of them, so `reset` compiles for one batch size only."""
    reset = jax.jit(wrapped[RANDOM_POOL].reset)
    return reset(jax.random.split(jax.random.PRNGKey(7), BATCH_SIZE))


def take(state, n: int):
    """The first `n` envs of a batched auto-reset state (its pool unchanged)."""
    from icarus_jax.envs.wrappers import POOL_KEY

    info = dict(state.info)
    pool = info.pop(POOL_KEY)
    part = jax.tree_util.tree_map(lambda x: x[:n], state.replace(info=info))
    return part.replace(info={**part.info, POOL_KEY: pool})


@pytest.fixture(scope="session")
def random_rollout_256(reset_batch, random_rollout):
    """256 envs x 1000 steps of random actions in 20 iterations of 50 steps; each iteration's
    resets draw from a pool of stage 0, 1, 2 in turn, so every stage's courses, wind and
    randomization are exercised."""
    n_envs, iterations, steps = 256, 20, 50
    final, stats = random_rollout(take(reset_batch, n_envs), jax.random.PRNGKey(8), iterations, steps)
    stats = jax.tree_util.tree_map(lambda x: jax.device_get(x), stats)
    return {"final": final, "n_envs": n_envs, "n_steps": iterations * steps, **stats}


# Scripted batch of 8 envs: what each env is given to do (tests/test_env.py checks the outcomes).
SCRIPT_STEPS = 210
SCRIPT = {
    "hover_timeout": 0,  # zero action at full scheduler progress: gate time budget 200 steps
    "fall": 1,  # collective thrust -1: floor crash, auto-resets (into stage 1, the pool's)
    "random": 2,  # i.i.d. uniform actions: jerk statistics
    "nan_action": 3,  # zero action with NaNs injected
    "fall_too": 4,  # like fall
    "through_gate": 5,  # hover thrust, launched at 6 m/s straight at gate 1's centre
    "into_frame": 6,  # the same, aimed at the middle of gate 1's left bar
    "hover_entry_budget": 7,  # zero action at scheduler progress 0: budget 300 steps
}
LAUNCH_SPEED_MPS = 6.0
SCRIPT_STAGE = 1  # the stage of the scripted run's reset pool


@pytest.fixture(scope="session")
def scripted(reset_batch, rollout, refresh):
    """One run of the shared `rollout` over the 8 scripted envs, one iteration (no refresh) with
    a pool of 8 stage-1 starts; returns the initial state, the actions, the final state and the
    per-step records (numpy, (T, 8, ...))."""
    import numpy as np

    from icarus_jax.envs.drone import GATE_FRAME_WIDTH_M

    n = len(SCRIPT)
    state = refresh(take(reset_batch, n), SCRIPT_STAGE, 1.0)
    progress = np.ones(n, np.float32)
    progress[SCRIPT["hover_entry_budget"]] = 0.0
    state = state.replace(info={**state.info, "speed_progress": jnp.asarray(progress)})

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
    for name in ("fall", "fall_too"):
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
            "script": SCRIPT, "launch_speed_mps": LAUNCH_SPEED_MPS, "stage": SCRIPT_STAGE}


@pytest.fixture(scope="session")
def short_step():
    """A 3-step-episode env and its jitted single-env freeze-on-done step (an unfinished episode
    steps exactly as the env does): (env, step)."""
    from icarus_jax.envs import make_env
    from icarus_jax.envs.wrappers import FreezeOnDone

    short = make_env(max_episode_steps=3)
    return short, jax.jit(FreezeOnDone(short).step)
