"""Fly a policy through the benchmark: every episode as one `vmap` inside one `jit`.

`evaluate` is the harness's entry point: the compiled rollout, then `eval.kpis.summarize`.
Compiled rollouts are cached by what they depend on (course, limits, action mode, recording,
episode count, the policy function and the parameters' shapes and dtypes), so scoring a new
checkpoint of the same shapes never re-traces. A policy function must therefore be hashable and
equal to another that computes the same (a module-level function, or `train.policy`'s
`DeterministicPolicy`, equal for equal networks).
"""

from __future__ import annotations

import functools
import time
from typing import Any

import jax
import jax.numpy as jnp

from icarus_jax.envs.env import RacingEnv
from icarus_jax.envs.wrappers import FreezeOnDone
from icarus_jax.eval.harness import (
    N_EPISODES_DEFAULT, EvalCourse, PolicyFn, default_max_steps, default_seed_base, make_eval_env, resolve_course)
from icarus_jax.eval.kpis import EvalResult, summarize

COMPILED_CACHE_SIZE = 16  # compiled evaluators kept (each holds an XLA executable)
EARLY_EXIT_BLOCK = 50  # without recording, the rollout stops at the first block of steps after all episodes end


def early_exit_block(max_steps: int) -> int:
    """The steps run between checks for "every episode has ended": the largest divisor of
    `max_steps` up to EARLY_EXIT_BLOCK, so that the rollout never runs past `max_steps`."""
    return max(d for d in range(1, min(EARLY_EXIT_BLOCK, max_steps) + 1) if max_steps % d == 0)


def rollout_fn(env: RacingEnv, policy_fn: PolicyFn, max_steps: int, record: bool):
    """A pure function (params, seeds (E,)) -> raw per-episode arrays; jitted by the caller.

    A finished episode holds its terminal state (`FreezeOnDone`), so once every episode has ended
    the remaining steps change nothing: without recording, the rollout runs blocks of steps in a
    `while_loop` and stops after the block in which the last episode ended, with exactly the state a
    `max_steps` scan would end in. A racing policy's episodes end within a few hundred of the 2000
    steps, so an evaluation costs a fraction of the fixed-length scan. Recording keeps the scan:
    its trajectories have `max_steps` rows."""
    step = jax.vmap(FreezeOnDone(env).step)

    def rollout(params, seeds):
        keys = jax.vmap(jax.random.PRNGKey)(seeds)
        state0 = jax.vmap(env.reset)(keys)
        act = jax.vmap(policy_fn, in_axes=(None, 0))

        def body(state, _):
            state = step(state, act(params, state.obs))
            return state, (state.pipeline_state.qpos[:, :7] if record else None)

        if record:
            final, qpos = jax.lax.scan(body, state0, None, length=max_steps)
            steps_run = jnp.int32(max_steps)
        else:
            block = early_exit_block(max_steps)

            def running(carry):
                t, state = carry
                return (t < max_steps) & ~jnp.all(state.done > 0)

            def run_block(carry):
                t, state = carry
                return t + block, jax.lax.scan(body, state, None, length=block)[0]

            steps_run, final = jax.lax.while_loop(running, run_block, (jnp.int32(0), state0))
        done, outcome = final.done > 0, final.info["outcome"]
        course = state0.info["race"].course
        out = {
            "done": done, "crashed": outcome.crashed & done, "completed": outcome.success & done,
            "timed_out": (outcome.timed_out & done) | ~done,
            "gates_reached": outcome.gates_passed, "steps": outcome.episode_steps,
            "gate_speed": outcome.gate_speed, "gate_step": outcome.gate_step,
            "jerk_mean": outcome.jerk_mean, "jerk_max": outcome.jerk_max,
            "episode_return": outcome.episode_return, "final_pos": final.pipeline_state.qpos[:, :3],
            "gate_pos": course.pos, "gate_yaw": course.yaw, "gate_size": course.size,
            "n_gates": course.n_gates, "start_pos": course.start_pos, "start_yaw": course.start_yaw,
            "bounds_lo": course.bounds_lo, "bounds_hi": course.bounds_hi,
            "steps_run": steps_run,  # control steps the rollout ran (all of them, or to the early exit)
        }
        if record:
            q0 = state0.pipeline_state.qpos[:, :7]
            out["qpos"] = jnp.concatenate([q0[None], qpos], 0).swapaxes(0, 1)  # (E, T + 1, 7)
        return out

    return rollout


def params_signature(params: Any) -> tuple:
    """A hashable description of a parameter pytree: its structure and each leaf's shape and dtype."""
    leaves, treedef = jax.tree_util.tree_flatten(params)
    return treedef, tuple((tuple(t.shape), str(t.dtype), bool(t.weak_type))
                          for t in (jax.typeof(leaf) for leaf in leaves))


@functools.lru_cache(maxsize=COMPILED_CACHE_SIZE)
def _compile(policy_fn: PolicyFn, signature: tuple, n_episodes: int, course: EvalCourse, max_steps: int,
             action_mode: str, record: bool) -> tuple[Any, float]:
    treedef, leaves = signature
    abstract = jax.tree_util.tree_unflatten(
        treedef, [jax.ShapeDtypeStruct(shape, dtype, weak_type=weak) for shape, dtype, weak in leaves])
    seeds = jax.ShapeDtypeStruct((n_episodes,), jnp.uint32)
    env = make_eval_env(course, max_steps, action_mode)
    t0 = time.perf_counter()
    compiled = jax.jit(rollout_fn(env, policy_fn, max_steps, record)).lower(abstract, seeds).compile()
    return compiled, time.perf_counter() - t0


def compiled_rollout(policy_fn: PolicyFn, params: Any, n_episodes: int, course: EvalCourse, max_steps: int,
                     action_mode: str, record: bool) -> tuple[Any, float]:
    """The compiled evaluator for this policy and shapes, compiling on first use; (fn, compile_s),
    compile_s 0 when it came from the cache."""
    misses = _compile.cache_info().misses
    fn, compile_s = _compile(policy_fn, params_signature(params), n_episodes, course, max_steps,
                             action_mode, record)
    return fn, (compile_s if _compile.cache_info().misses > misses else 0.0)


def compiled_count() -> int:
    """How many compiled evaluators the cache holds (tests check that a re-evaluation adds none)."""
    return _compile.cache_info().currsize


def evaluate(policy_fn: PolicyFn, params: Any = None, *, episodes: int = N_EPISODES_DEFAULT,
             course: EvalCourse = "track_alpha", max_steps: int | None = None, seed_base: int | None = None,
             action_mode: str = "ctbr", trajectories: bool = False) -> EvalResult:
    """Score a deterministic policy: all episodes in one compiled, vmapped rollout.

    `policy_fn(params, obs)` maps one 73-dim observation to one action (4,) in [-1, 1]; it must
    be deterministic (the policy's mean action). `params` is passed into the compiled call as an
    argument, so scoring a new checkpoint of the same shapes does not recompile. `max_steps`
    shorter than 2000 is for tests and quick looks: it is no longer the benchmark (the KPIs say so
    in `benchmark`). `action_mode` must match the policy's ("ctbr" or "motors"). `course` is a
    family of harness.COURSES or an `envs.tracks.Track` (default max_steps: `default_max_steps`).
    """
    course = resolve_course(course)
    max_steps = default_max_steps(course) if max_steps is None else int(max_steps)
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: must be >= 1")
    if max_steps < 1:
        raise ValueError(f"max_steps={max_steps}: must be >= 1")
    seed_base = default_seed_base(course) if seed_base is None else int(seed_base)
    env = make_eval_env(course, max_steps, action_mode)
    seeds = seed_base + jnp.arange(episodes, dtype=jnp.uint32)
    # One device and concrete arrays, so the compiled call sees the inputs it was compiled for
    # (parameters may arrive as NumPy arrays, Python floats or replicated over a mesh).
    params = jax.device_put(params, jax.devices()[0])
    fn, compile_s = compiled_rollout(policy_fn, params, episodes, course, max_steps, action_mode, trajectories)
    t0 = time.perf_counter()
    raw = jax.device_get(fn(params, seeds))
    run_s = time.perf_counter() - t0
    return summarize(raw, course=course, seed_base=seed_base, max_steps=max_steps, dt_s=env.dt,
                     timing={"compile_s": compile_s, "run_s": run_s, "steps_run": int(raw["steps_run"])},
                     action_mode=action_mode)
