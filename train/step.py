"""The fused training step: rollout, curriculum, GAE and PPO epochs in one pure function.

`make_train_step(config, env)` returns `train_step(TrainState) -> (TrainState, metrics)`;
`make_train_chunk` scans it over a chunk of iterations under one `jit` with the state donated,
so the host sees the device once per chunk; with `seeds` it vmaps that chunk over a stack of
TrainStates, one per seed (each with its own env batch), as PureJaxRL does. Nothing in here
calls back to Python.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree
from brax.envs.base import State
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from icarus_jax.config import TrainConfig
from icarus_jax.program_cache import CachedProgram, cached_jit, exported_jit
from icarus_jax.errors import ConfigError
from icarus_jax.envs.curriculum import (
    CurriculumState, difficulty, init_curriculum, start_stage_index, success_rate, update_curriculum, widen_windows,
    window_size)
from icarus_jax.envs.env import RacingEnv
from icarus_jax.envs.stages import StageTable
from icarus_jax.envs.outcome import EpisodeOutcome
from icarus_jax.envs.tracks import track_file_digest
from icarus_jax.envs.wrappers import POOL_KEY, AutoResetWrapper, default_pool_size, pool_reuse
from icarus_jax.train.gae import compute_gae
from icarus_jax.train.losses import Batch, ppo_loss
from icarus_jax.train.networks import LOG_STD_MAX, LOG_STD_MIN, Networks, Params, bounded_log_std, sample_action
from icarus_jax.train.policy import initial_params, modules_for, networks_for


DATA_AXIS = "data"


@struct.dataclass
class TrainState:
    params: Params
    opt_state: optax.OptState
    env_state: State  # batched over num_envs (AutoResetWrapper's state; its reset pool unbatched)
    curriculum: CurriculumState
    key: jax.Array
    iteration: jax.Array  # () int32 training iterations done
    env_steps: jax.Array  # () float32 env steps done (float: int32 overflows past 2^31)


@struct.dataclass
class Transition:
    obs: jax.Array
    u: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array
    done: jax.Array
    final_obs: jax.Array  # the observation before any auto-reset, for bootstrapping
    outcome: EpisodeOutcome  # of the step taken, before any auto-reset
    terms: dict


def make_optimizer(config: TrainConfig, flat: bool = True) -> optax.GradientTransformation:
    """Gradient clipping by global norm, then Adam. `flat` runs both on the parameters raveled
    into one vector (the same arithmetic): a gradient step then compiles to about a third fewer
    operations than with one per parameter array (the GPU default's step on the CPU: 100 against
    164, `python -m bench.update_ops`), and a GPU's update of small networks waits on the
    launches: on one H200 the PPO update took 32.4 ms against 36.0 ms per-array, 4.52M env steps/s
    against 4.39M (BENCHMARKS.md, "Training throughput"). `flat=False`
    is the per-array form, whose optimizer state older checkpoints hold (`flat_opt_state`)."""
    if config.lr_schedule == "linear":
        updates = config.num_iterations * config.update_epochs * config.num_minibatches
        lr = optax.linear_schedule(config.learning_rate, 0.0, max(updates, 1))
    else:
        lr = config.learning_rate
    chain = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(lr, eps=1e-5))
    return optax.flatten(chain) if flat else chain


def _is_params(x) -> bool:
    return isinstance(x, Params)


def flat_opt_state(tree_state: optax.OptState) -> optax.OptState:
    """`make_optimizer(config, flat=False)`'s state as `make_optimizer(config)`'s: every
    per-parameter tree in it (Adam's moments) raveled the way the flat optimizer ravels the
    parameters. The same optimizer, so training goes on exactly as it would have."""
    leaves, treedef = jax.tree_util.tree_flatten(tree_state, is_leaf=_is_params)
    return jax.tree_util.tree_unflatten(treedef, [ravel_pytree(x)[0] if _is_params(x) else x for x in leaves])


def build(config: TrainConfig, env: RacingEnv) -> tuple[Networks, optax.GradientTransformation]:
    return modules_for(config), make_optimizer(config)


# Fields that only the host reads, or that reach the programs only through the TrainState's
# values (the seed draws the initial state; init names its parameters): a change of these
# reuses the traced programs of `program_key`.
_HOST_ONLY_FIELDS = ("seed", "init", "total_steps", "checkpoint_every_chunks", "keep_checkpoints",
                     "eval_every_chunks", "eval_episodes", "devices")


def program_key(config: TrainConfig) -> dict:
    """What the training programs close over besides the code (program_cache's `key`): the
    config's fields that shape them, and the bytes of a track file the config names. A linear
    learning-rate schedule reads total_steps, so there it stays in."""
    fields = {k: v for k, v in config.to_json().items()
              if k not in _HOST_ONLY_FIELDS or (k == "total_steps" and config.lr_schedule == "linear")}
    return {"config": fields, "track_file": track_file_digest(config.track)}


def _program(fn: Callable, name: str, config: TrainConfig, keep_traced: bool, donate: bool = False):
    """One of the training programs, through `jax.export`: kept on disk under `program_key(config)`
    for the train CLI's runs (`keep_traced`), else in memory only (a caller's own env)."""
    if keep_traced:
        return cached_jit(fn, name, program_key(config), donate=donate)
    return exported_jit(fn, name, donate=donate)


def init_train_state(config: TrainConfig, env: RacingEnv, keep_traced: bool = False) -> TrainState:
    """Fresh parameters (or `config.init`'s, with a fresh optimizer), optimizer, env batch and
    curriculum at `config.start_stage`, all from `config.seed`: one compiled program. With
    `keep_traced` (the train CLI's runs) its traced form is kept on disk (program_cache), so a
    second start neither traces nor compiles it; its arrays are then committed to the device,
    as the cached chunk's are (`make_train_chunk`). Either way the program goes through
    `jax.export`, so that a kept and an unkept one compile to one cached XLA program."""
    init, args = init_program(config, env, keep_traced)
    return unalias(init(*args))


def init_program(config: TrainConfig, env: RacingEnv, keep_traced: bool = False) -> tuple[CachedProgram, tuple]:
    """`init_train_state`'s program and its arguments: `unalias(program(*args))` is the state,
    and `program.out_like(*args)` its shapes before anything is compiled."""
    loaded = initial_params(config)
    loaded = None if loaded is None else jax.device_put(loaded)  # one transfer, no program per shape
    table, train_env, optimizer = curriculum_table(config, env), batch_env(config, env), make_optimizer(config)

    start_stage = start_stage_index(config.start_stage, table.n_stages)

    def fresh(key: jax.Array, loaded_params: Params | None) -> TrainState:
        key, k_net, k_env = jax.random.split(key, 3)
        params = networks_for(config, k_net)[1] if loaded_params is None else loaded_params
        curriculum = init_curriculum(table, start_stage, config.ramp_rungs)
        env_state = train_env.reset(jax.random.split(k_env, config.num_envs), stage=start_stage,
                                    difficulty=difficulty(curriculum, config.ramp_rungs))
        return TrainState(params=params, opt_state=optimizer.init(params), env_state=env_state,
                          curriculum=curriculum, key=key,
                          iteration=jnp.zeros((), jnp.int32), env_steps=jnp.zeros((), jnp.float32))

    return _program(fresh, "init", config, keep_traced), (jax.random.PRNGKey(config.seed), loaded)


def init_sweep_state(config: TrainConfig, env: RacingEnv, seeds: list[int], keep_traced: bool = False) -> TrainState:
    """TrainStates of `seeds` stacked along a leading axis; entry k is exactly
    `init_train_state` of `config` with seed `seeds[k]`."""
    states = [init_train_state(dataclasses.replace(config, seed=int(s)), env, keep_traced) for s in seeds]
    return stack_states(states)


def stack_states(states: list[TrainState]) -> TrainState:
    """`states` stacked leaf by leaf along a new leading axis, in one program (stacked one leaf
    at a time, eagerly, they compiled a program per leaf shape: 54 for a TrainState)."""
    return _stack_leaves(list(states))


@jax.jit
def _stack_leaves(states: list[TrainState]) -> TrainState:
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)


def batch_env(config: TrainConfig, env: RacingEnv) -> AutoResetWrapper:
    """The training batch: `env` vmapped over `config.num_envs`, auto-reset from a pool of starts
    (a `config.stage_mix` fraction of them from earlier stages, a `config.start_along` fraction
    before a later gate)."""
    return AutoResetWrapper(env, default_pool_size(config.num_envs, config.unroll_length),
                            stage_mix=config.stage_mix, start_along=config.start_along)


def curriculum_table(config: TrainConfig, env: RacingEnv) -> StageTable:
    """The env's stages with every promotion window widened to `config.min_promotion_window`."""
    return widen_windows(env.table, config.min_promotion_window)


@jax.jit
def _copy_leaves(tree):
    return jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), tree)


def unalias(tree):
    """A copy in which no two leaves share a buffer (jit may return one buffer for equal outputs,
    and a donated argument must not hold the same buffer twice). One program for the whole tree:
    the TrainState's 448 leaves copied one by one were 448 dispatches and a compile per shape
    (0.9 s of a warm start on this CPU)."""
    return _copy_leaves(tree)


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    return jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def _holds_params(opt_state: optax.OptState) -> bool:
    """Whether an optimizer state keeps trees shaped like the parameters (the per-array layout)."""
    return any(_is_params(x) for x in jax.tree_util.tree_leaves(opt_state, is_leaf=_is_params))


def make_ppo_update(config: TrainConfig, nets: Networks, optimizer: optax.GradientTransformation
                    ) -> Callable[[Params, optax.OptState, jax.Array, Batch], tuple[Params, optax.OptState, dict]]:
    """One iteration's PPO update: `update_epochs` passes over the batch, each a fresh permutation
    cut into `num_minibatches` minibatches, one clipped Adam step per minibatch (the log-std held
    inside its bounds after each). Returns (params, opt_state, the loss parts of every step).

    The steps carry the parameters raveled into one vector, as the flat optimizer takes them: a
    step then adds its update to the parameters in one operation, not one per parameter array,
    and writes its loss parts as one vector. The same arithmetic as stepping the tree: the
    parameters come out bit for bit the same (tests/test_train.py)."""

    def update(params: Params, opt_state: optax.OptState, key: jax.Array, batch: Batch):
        theta, unravel = ravel_pytree(params)
        # After each step the log-std is moved back inside its bounds, on its slice of the vector
        # (its place found from ravel_pytree's leaf order). The clip in `bounded_log_std` has no
        # gradient past a bound, so a parameter that had stepped past the cap could never lower
        # the std again: the 400M-step GPU default ended with every std pinned there (parameter
        # +0.0008), whatever the entropy coefficient of a later fine-tune. Held inside, the
        # parameter keeps a gradient (half of it exactly at a bound).
        marks = params.replace(policy=jax.tree_util.tree_map(lambda x: np.zeros(x.shape, bool), params.policy),
                               value=jax.tree_util.tree_map(lambda x: np.zeros(x.shape, bool), params.value),
                               log_std=np.ones(params.log_std.shape, bool))
        lo, hi = np.flatnonzero(np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(marks)]))[[0, -1]]
        lo, hi = int(lo), int(hi) + 1
        per_array = _holds_params(opt_state)
        names: list[str] = []

        def sgd_step(carry, mb):
            theta, opt_state = carry
            grad_fn = jax.value_and_grad(ppo_loss, has_aux=True)
            (_, parts), grads = grad_fn(unravel(theta), nets, mb, clip_eps=config.clip_eps,
                                        vf_coef=config.vf_coef, ent_coef=config.ent_coef,
                                        normalize_advantage=config.normalize_advantage)
            g = ravel_pytree(grads)[0]
            if per_array:  # the per-array optimizer (bench comparisons): a tree in, a tree out
                updates, opt_state = optimizer.update(unravel(g), opt_state, unravel(theta))
                updates = ravel_pytree(updates)[0]
            else:
                updates, opt_state = optimizer.update(g, opt_state, theta)
            theta = optax.apply_updates(theta, updates)
            theta = theta.at[lo:hi].set(jnp.clip(theta[lo:hi], LOG_STD_MIN, LOG_STD_MAX))
            # Of the raveled gradient, as the flat optimizer's clip computes it: one reduction.
            parts["grad_norm"] = jnp.linalg.norm(g)
            names[:] = sorted(parts)
            return (theta, opt_state), jnp.stack([parts[k] for k in names])

        def sgd_epoch(carry, _):
            theta, opt_state, key = carry
            key, k_perm = jax.random.split(key)
            perm = jax.random.permutation(k_perm, batch.advantage.shape[0])
            shuffled = jax.tree_util.tree_map(
                lambda x: x[perm].reshape((config.num_minibatches, -1) + x.shape[1:]), batch)
            (theta, opt_state), parts = jax.lax.scan(sgd_step, (theta, opt_state), shuffled)
            return (theta, opt_state, key), parts

        (theta, opt_state, _), parts = jax.lax.scan(
            sgd_epoch, (theta, opt_state, key), None, length=config.update_epochs)
        return unravel(theta), opt_state, {k: parts[..., i] for i, k in enumerate(names)}

    return update


def make_train_step(config: TrainConfig, env: RacingEnv) -> Callable[[TrainState], tuple[TrainState, dict]]:
    """One PPO iteration as a pure function of the TrainState."""
    nets, optimizer = build(config, env)
    train_env = batch_env(config, env)  # not `batch`: train_step's minibatch data is
    table = curriculum_table(config, env)
    rule = dict(demotion_threshold=config.demotion_threshold, demotion_patience=config.demotion_patience,
                ramp_rungs=config.ramp_rungs, ramp_threshold=config.ramp_threshold)
    n_samples = config.steps_per_iteration
    ppo_update = make_ppo_update(config, nets, optimizer)

    def rollout_step(carry, _):
        env_state, params, key = carry
        key, k_act = jax.random.split(key)
        obs = env_state.obs
        action, u, log_prob = sample_action(nets, params, obs, k_act)
        value = nets.value_fn(params, obs)
        nxt = train_env.step(env_state, action)
        tr = Transition(
            obs=obs, u=u, log_prob=log_prob, value=value, reward=nxt.reward * config.reward_scale,
            done=nxt.done, final_obs=nxt.info["final_obs"], outcome=nxt.info["outcome"],
            terms=nxt.metrics)
        return (nxt, params, key), tr

    def train_step(ts: TrainState) -> tuple[TrainState, dict]:
        key, k_roll, k_sgd = jax.random.split(ts.key, 3)
        cur = ts.curriculum
        # The stage reaches the env as data: this iteration's resets start from a pool drawn
        # for the curriculum's stage, and every env runs at its scheduler progress.
        env_state = train_env.refresh(ts.env_state, cur.stage, cur.speed_progress,
                                      difficulty(cur, config.ramp_rungs))
        (env_state, _, _), tr = jax.lax.scan(
            rollout_step, (env_state, ts.params, k_roll), None, length=config.unroll_length)

        # Episode outcomes, in time order, drive the curriculum and the speed scheduler: tested
        # once per iteration over all of its outcomes, or after every env step (the seed's rule).
        out = tr.outcome
        if config.promotion_check == "step":
            def curriculum_step(c, xs):
                done, o = xs
                return update_curriculum(c, table, done > 0, o.success, episode_stage=o.episode_stage,
                                         start_gate=o.start_gate, episode_difficulty=o.episode_difficulty,
                                         **rule), None

            cur, _ = jax.lax.scan(curriculum_step, cur, (tr.done, out))
        else:
            def in_time_order(x):
                return x.reshape(-1)  # (T, B) -> T * B, step by step as the episodes ended

            cur = update_curriculum(cur, table, in_time_order(tr.done) > 0, in_time_order(out.success),
                                    episode_stage=in_time_order(out.episode_stage),
                                    start_gate=in_time_order(out.start_gate),
                                    episode_difficulty=in_time_order(out.episode_difficulty), **rule)

        next_values = nets.value_fn(ts.params, tr.final_obs)
        advantages, targets = compute_gae(tr.reward, tr.value, next_values, tr.done,
                                          out.truncated.astype(jnp.float32),
                                          config.gamma, config.gae_lambda)
        flat = lambda x: x.reshape((n_samples,) + x.shape[2:])  # noqa: E731
        batch = Batch(obs=flat(tr.obs), u=flat(tr.u), log_prob=flat(tr.log_prob),
                      advantage=flat(advantages), target=flat(targets))
        params, opt_state, parts = ppo_update(ts.params, ts.opt_state, k_sgd, batch)

        done = tr.done > 0
        # Episodes of an earlier stage than the iteration's (mixed in, or started before a
        # demotion went the other way: rare) against those of the stage being learned.
        mixed = done & (out.episode_stage < ts.curriculum.stage)
        # The current stage's episodes from the course start (those the window counts), and those
        # that started before a later gate.
        own = done & (out.episode_stage == ts.curriculum.stage)
        current = own & out.from_course_start
        along = own & ~out.from_course_start
        resets, reused = pool_reuse(env_state)
        metrics = {k: jnp.mean(v) for k, v in parts.items()}
        metrics.update({
            "reward/total": jnp.mean(tr.reward),
            "episodes": jnp.sum(done.astype(jnp.float32)),
            "episode/success": _masked_mean(out.success.astype(jnp.float32), done),
            "episode/crashed": _masked_mean(out.crashed.astype(jnp.float32), done),
            "episode/timed_out": _masked_mean(out.timed_out.astype(jnp.float32), done),
            "episode/gates_passed": _masked_mean(out.gates_passed.astype(jnp.float32), done),
            "episode/gate_fraction": _masked_mean(out.gates_passed / jnp.maximum(out.n_gates, 1), done),
            "episode/return": _masked_mean(out.episode_return, done),
            "episode/length_steps": _masked_mean(out.episode_steps.astype(jnp.float32), done),
            "episode/jerk_mean": _masked_mean(out.jerk_mean, done),
            # Resets beyond the pool's size took a start another env had this iteration.
            "reset/pool_reuse": reused.astype(jnp.float32) / jnp.maximum(resets, 1).astype(jnp.float32),
            "curriculum/stage": cur.stage.astype(jnp.float32),
            "curriculum/success_rate": success_rate(cur, table),
            "curriculum/speed_progress": cur.speed_progress,
            "curriculum/promotions": cur.promotions.astype(jnp.float32),
            "curriculum/demotions": cur.demotions.astype(jnp.float32),
            "curriculum/window": window_size(cur, table).astype(jnp.float32),
            "curriculum/rung": cur.rung.astype(jnp.float32),
            "curriculum/difficulty": difficulty(cur, config.ramp_rungs),
            "episode/stage_success": _masked_mean(out.success.astype(jnp.float32), current),
            "episode/stage_budget_expired": _masked_mean(out.budget_expired.astype(jnp.float32), current),
            "episode/stage_crashed": _masked_mean(out.crashed.astype(jnp.float32), current),
            "episode/stage_gates_passed": _masked_mean(out.gates_passed.astype(jnp.float32), current),
            "episode/budget_expired": _masked_mean(out.budget_expired.astype(jnp.float32), done),
            "episode/along_fraction": jnp.sum(along) / jnp.maximum(jnp.sum(done), 1),
            "episode/along_success": _masked_mean(out.success.astype(jnp.float32), along),
            "episode/mixed_fraction": jnp.sum(mixed) / jnp.maximum(jnp.sum(done), 1),
            "episode/mixed_success": _masked_mean(out.success.astype(jnp.float32), mixed),
            # Scales that change at a promotion (before the advantage normalization).
            "advantage/raw_std": jnp.std(advantages),
            "advantage/raw_abs_mean": jnp.mean(jnp.abs(advantages)),
            "value/target_mean": jnp.mean(targets),
            "value/explained_variance": 1.0 - jnp.var(targets - tr.value) / jnp.maximum(jnp.var(targets), 1e-8),
            "policy/std": jnp.mean(jnp.exp(bounded_log_std(params))),
            "value/mean": jnp.mean(tr.value),
        })
        metrics.update({k: jnp.mean(v) for k, v in tr.terms.items()})
        params_finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(params)]))
        metrics["health/finite"] = (params_finite & jnp.isfinite(metrics["loss/total"])).astype(jnp.float32)
        ts = TrainState(params=params, opt_state=opt_state, env_state=env_state, curriculum=cur,
                        key=key, iteration=ts.iteration + 1, env_steps=ts.env_steps + n_samples)
        return ts, metrics

    return train_step


def make_mesh(devices: str = "1") -> Mesh | None:
    """A 1-D mesh over the local devices for `devices="all"` (or a count); None for one device."""
    avail = jax.devices()
    n = len(avail) if devices == "all" else int(devices)
    if n > len(avail):
        raise ConfigError(f"devices={devices!r}: only {len(avail)} device(s) visible")
    return None if n == 1 else Mesh(np.array(avail[:n]), (DATA_AXIS,))


def state_shardings(ts: TrainState, mesh: Mesh):
    """Env batch split over the mesh's data axis; parameters, optimizer, curriculum replicated.

    XLA then inserts the all-reduce of gradients and metrics itself. The reset pool is replicated:
    any env may take any of its starts."""
    batched = NamedSharding(mesh, P(DATA_AXIS))
    replicated = NamedSharding(mesh, P())
    info = dict(ts.env_state.info)
    pool = info.pop(POOL_KEY)
    env_sh = jax.tree_util.tree_map(lambda x: batched if np.ndim(x) else replicated,
                                    ts.env_state.replace(info=info))
    env_sh = env_sh.replace(info={**env_sh.info, POOL_KEY: jax.tree_util.tree_map(lambda _: replicated, pool)})
    rest = jax.tree_util.tree_map(lambda _: replicated, ts.replace(env_state=None))
    return rest.replace(env_state=env_sh)


def shard_train_state(ts: TrainState, mesh: Mesh | None) -> TrainState:
    if mesh is None:
        return ts
    n = mesh.devices.size
    num_envs = ts.env_state.obs.shape[0]
    if num_envs % n:
        raise ConfigError(f"num_envs={num_envs}: must be divisible by the {n} devices it is sharded over")
    return jax.device_put(ts, state_shardings(ts, mesh))


def scan_iterations(train_step: Callable[[TrainState], tuple[TrainState, dict]],
                    n: int) -> Callable[[TrainState], tuple[TrainState, dict]]:
    """`n` iterations of `train_step` as one lax.scan, metrics stacked: what a chunk compiles."""
    def chunk(ts: TrainState) -> tuple[TrainState, dict]:
        return jax.lax.scan(lambda c, _: train_step(c), ts, None, length=n)
    return chunk


def make_train_chunk(config: TrainConfig, env: RacingEnv, iterations: int | None = None,
                     mesh: Mesh | None = None, template: TrainState | None = None,
                     sweep: bool = False, keep_traced: bool = False):
    """jit of a lax.scan of the train step over a chunk of iterations; the state is donated.

    Returns per-iteration metrics stacked along a leading axis of length `iterations`. With a
    mesh (and a `template` state to read the tree from), the env batch stays sharded across calls.
    With `sweep`, the chunk is vmapped over a leading seed axis of the state (`init_sweep_state`)
    and the metrics gain that axis in front: one compiled program trains every seed. With
    `keep_traced` (the train CLI's runs, on one device) the traced chunk is kept on disk beside
    the compilation cache, and a later start of the same run reads it back (`program_cache`);
    without it the chunk still goes through `jax.export` (one XLA program for both forms).
    """
    n = iterations or config.iterations_per_chunk
    chunk = scan_iterations(make_train_step(config, env), n)

    if sweep:
        if mesh is not None:
            raise ConfigError(f"devices={config.devices!r}: a seed sweep runs on one device")
        return _program(jax.vmap(chunk), f"sweep_chunk{n}", config, keep_traced, donate=True)
    if mesh is None:
        return _program(chunk, f"chunk{n}", config, keep_traced, donate=True)
    if template is None:
        raise ValueError("make_train_chunk: a sharded chunk needs a template TrainState")
    shardings = state_shardings(template, mesh)
    return jax.jit(chunk, in_shardings=(shardings,), out_shardings=(shardings, NamedSharding(mesh, P())),
                   donate_argnums=0)
