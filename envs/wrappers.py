"""Episode bookkeeping around the one-episode racing env, the brax/mujoco_playground way.

- `AutoResetWrapper` (training): a batched env whose finished episodes start again at once, from
  a pool of P fresh episode starts drawn for the curriculum's current stage. The trainer redraws
  the pool once per iteration (`refresh`, which carries the stage and the speed scheduler's
  progress), so a reset costs a gather, not a new course, wind and observation for every env at
  every step. Within one iteration the k-th env to finish takes pool entry (offset + k) mod P:
  starts are distinct until P resets have happened since the refresh, and `pool_reuse` counts
  the resets beyond that. With `stage_mix` > 0, each pool entry is instead, with that
  probability, a start of an earlier stage (uniform among them): old skills keep being trained
  after a promotion, and those episodes' outcomes never fill the current stage's window (their
  `episode_stage` differs). With `start_along` > 0, that fraction of the entries starts before a
  random later gate of its course instead of at the course start (Song et al. 2021; Swift,
  Kaufmann et al. 2023): the gates after the first are practised without first flying the ones
  before them. Their outcomes say where they started (`start_gate`) and never fill the window.
  Every entry of the current stage is drawn at the curriculum's difficulty (`refresh`); mixed-in
  earlier stages at their own values.
- `PeriodicRefresh`: the pool redrawn by the step itself, for trainers that do not call
  `refresh` (Brax's own PPO).
- `FreezeOnDone` (evaluation): a finished episode holds its terminal state, so the last state of
  a fixed-length rollout is every episode's end.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper
from flax import struct

from icarus_jax.envs.draws import uniform_block, uniform_int, unit
from icarus_jax.envs.env import EpisodeStart, RacingEnv

POOL_KEY = "reset_pool"
# Default pool size (bench/env_throughput.py --pool measures others): a quarter of the envs (a
# refresh of 2,048 starts was 3.6% of a default GPU iteration, BENCHMARKS.md session 2), and at
# least enough for every reset of an iteration whose episodes average this many steps: a long
# unroll (the seed preset: 10 envs x 2,048 steps) would otherwise share two starts among hundreds
# of resets. Early training's crash-heavy episodes are shorter; the resets beyond P are counted
# (`reset/pool_reuse`).
POOL_MIN_FRACTION = 4
POOL_EPISODE_STEPS = 128
_POOL_STREAM = 0x5EED  # folds the pool's key out of the first env's, apart from its own draws
_MIX_STREAM = 0x313  # folds the stage-mix draws out of a refresh's key (the starts' draws unchanged)
_ALONG_STREAM = 0xA11  # likewise the along-course starts' draws


@struct.dataclass
class ResetPool:
    """Episode starts for the envs that finish before the next refresh (unbatched fields)."""

    starts: EpisodeStart  # (P, ...) drawn for `stage` (or earlier ones, mixed in) at `speed_progress`
    stage: jax.Array  # () int32 the curriculum stage the pool was drawn for
    difficulty: jax.Array  # () float32 the stage's difficulty it was drawn at
    used: jax.Array  # () int32 resets taken from this pool since it was drawn
    key: jax.Array  # the next refresh's draw

    @property
    def size(self) -> int:
        return self.starts.obs.shape[0]


def default_pool_size(num_envs: int, steps_per_refresh: int) -> int:
    """Starts per pool for `num_envs` envs that run `steps_per_refresh` steps between refreshes."""
    return max(1, num_envs // POOL_MIN_FRACTION, -(-num_envs * steps_per_refresh // POOL_EPISODE_STEPS))


def _fresh_pool(starts: EpisodeStart, stage: jax.Array, difficulty: jax.Array, key: jax.Array) -> ResetPool:
    """A pool of `starts` just drawn for `stage` at `difficulty`: none used yet."""
    return ResetPool(starts=starts, stage=stage, difficulty=difficulty, used=jnp.zeros((), jnp.int32), key=key)


def _where(done: jax.Array, a, b):
    """Leaf by leaf `a` where `done` (a leading-axis mask), else `b`."""
    def pick(x, y):
        return jnp.where(done.reshape(done.shape + (1,) * (x.ndim - done.ndim)), x, y)
    return jax.tree_util.tree_map(pick, a, b)


class AutoResetWrapper(Wrapper):
    """Batched training env: vmaps the racing env over the batch and restarts finished episodes
    from a pool of starts of the current stage. `State.info[POOL_KEY]` holds the pool (its leaves
    are not batched), `info["final_obs"]` the observation before any reset (for bootstrapping)."""

    def __init__(self, env: RacingEnv, pool_size: int, stage_mix: float = 0.0, start_along: float = 0.0):
        super().__init__(env)
        if pool_size < 1:
            raise ValueError(f"pool_size={pool_size}: must be >= 1")
        if not 0.0 <= stage_mix < 1.0:
            raise ValueError(f"stage_mix={stage_mix}: must be in [0, 1)")
        if not 0.0 <= start_along < 1.0:
            raise ValueError(f"start_along={start_along}: must be in [0, 1)")
        self.pool_size = int(pool_size)
        self.stage_mix = float(stage_mix)
        self.start_along = float(start_along)
        self._step = jax.vmap(env.step)

    def reset(self, rng: jax.Array, stage: jax.Array | int = 0,
              speed_progress: jax.Array | float = 0.0, difficulty: jax.Array | float = 1.0) -> State:
        """`rng` (B, 2): one fresh episode per env of `stage` from the course start, and a pool
        drawn for it."""
        n = rng.shape[0]
        stage = jnp.asarray(stage, jnp.int32)
        difficulty = jnp.asarray(difficulty, jnp.float32)
        *drawn, key = self._pool_inputs(jax.random.fold_in(rng[0], _POOL_STREAM), stage, difficulty)
        # The envs' own starts and the pool's are one batch of `start` (one compiled copy of the
        # course generator, not two): the first n are the envs', at the course start.
        ours = (rng, jnp.full((n,), stage), jnp.zeros((n,), jnp.int32), jnp.full((n,), difficulty))
        starts = self._starts(*(jnp.concatenate([a, b]) for a, b in zip(ours, drawn)), speed_progress)
        state = jax.vmap(lambda st: self.env.state_from_start(st, speed_progress))(
            jax.tree_util.tree_map(lambda x: x[:n], starts))
        pool = _fresh_pool(jax.tree_util.tree_map(lambda x: x[n:], starts), stage, difficulty, key)
        info = {**state.info, "final_obs": state.obs, POOL_KEY: pool}
        return state.replace(info=info)

    def refresh(self, state: State, stage: jax.Array | int, speed_progress: jax.Array | float,
                difficulty: jax.Array | float = 1.0) -> State:
        """A new pool for `stage` at `difficulty`, and `speed_progress` for every env (once per
        iteration)."""
        info = dict(state.info)
        info[POOL_KEY] = self._draw(info[POOL_KEY].key, stage, speed_progress, difficulty)
        info["speed_progress"] = jnp.broadcast_to(jnp.asarray(speed_progress, jnp.float32),
                                                  info["speed_progress"].shape)
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        info = dict(state.info)
        pool: ResetPool = info.pop(POOL_KEY)
        nxt = self._step(state.replace(info=info), action)
        done = nxt.done > 0
        # The k-th env to finish (in batch order) takes entry (used + k) mod P.
        rank = jnp.cumsum(done.astype(jnp.int32)) - 1
        start = jax.tree_util.tree_map(lambda x: x[(pool.used + rank) % self.pool_size], pool.starts)
        race = nxt.info["race"]
        # Each env keeps its own key stream, so two envs given the same start still differ (gusts).
        start = start.replace(race=start.race.replace(key=race.key))
        restarted = jax.vmap(self.env.restart_data)(nxt.pipeline_state, start)
        info = {**nxt.info, "race": _where(done, start.race, race), "final_obs": nxt.obs,
                POOL_KEY: pool.replace(used=pool.used + jnp.sum(done.astype(jnp.int32)))}
        return nxt.replace(pipeline_state=_where(done, restarted, nxt.pipeline_state),
                           obs=_where(done, start.obs, nxt.obs), info=info)

    def _draw(self, key: jax.Array, stage, speed_progress, difficulty=1.0) -> ResetPool:
        stage = jnp.asarray(stage, jnp.int32)
        difficulty = jnp.asarray(difficulty, jnp.float32)
        *drawn, key = self._pool_inputs(key, stage, difficulty)
        return _fresh_pool(self._starts(*drawn, speed_progress), stage, difficulty, key)

    def _starts(self, keys, stages, start_gates, difficulties, speed_progress) -> EpisodeStart:
        return jax.vmap(lambda k, s, g, d: self.env.start(k, s, speed_progress, g, d))(
            keys, stages, start_gates, difficulties)

    def _pool_inputs(self, key: jax.Array, stage: jax.Array, difficulty: jax.Array):
        """Each pool entry's key, stage, start gate and difficulty, and the next refresh's key."""
        key, k_draw = jax.random.split(key)
        keys = jax.random.split(k_draw, self.pool_size)
        stages = jnp.full((self.pool_size,), stage)
        difficulties = jnp.full((self.pool_size,), difficulty)
        # Each option is settled when building: without it, the program is unchanged.
        if self.stage_mix > 0:
            u = uniform_block(jax.random.fold_in(k_draw, _MIX_STREAM), {"pick": (self.pool_size,),
                                                                        "which": (self.pool_size,)})
            mixed = (unit(u["pick"]) < self.stage_mix) & (stage > 0)
            earlier = uniform_int(u["which"], 0, stage)  # uniform over the stages 0 .. stage - 1
            stages = jnp.where(mixed, earlier, stage)
            difficulties = jnp.where(mixed, 1.0, difficulty)
        start_gates = jnp.zeros((self.pool_size,), jnp.int32)
        if self.start_along > 0:
            u = uniform_block(jax.random.fold_in(k_draw, _ALONG_STREAM), {"pick": (self.pool_size,),
                                                                          "gate": (self.pool_size,)})
            along = unit(u["pick"]) < self.start_along
            n_gates = self.env.table.n_gates[stages]
            # uniform over gates 1 .. n-1 (none on a one-gate course)
            later = uniform_int(u["gate"], 1, n_gates)
            start_gates = jnp.where(along & (n_gates > 1), later, 0)
        return keys, stages, start_gates, difficulties, key


def pool_reuse(state: State) -> tuple[jax.Array, jax.Array]:
    """(resets since the last refresh, how many of them reused a start already given out)."""
    pool: ResetPool = state.info[POOL_KEY]
    return pool.used, jnp.maximum(pool.used - pool.size, 0)


class PeriodicRefresh(Wrapper):
    """For trainers that never call `refresh` (Brax's `ppo.train`): the wrapped
    `AutoResetWrapper` redraws its pool itself every `every` steps (e.g. one iteration's unroll),
    at the pool's stage and a fixed scheduler progress. The branch is a real `lax.cond` where
    the step runs at batch level (Brax's rollout runs under pmap, not vmap)."""

    def __init__(self, env: AutoResetWrapper, every: int, speed_progress: float = 0.0):
        super().__init__(env)
        if every < 1:
            raise ValueError(f"every={every}: must be >= 1")
        self.every, self.speed_progress = int(every), float(speed_progress)

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng, speed_progress=self.speed_progress)
        return state.replace(info={**state.info, "refresh_clock": jnp.zeros((), jnp.int32)})

    def step(self, state: State, action: jax.Array) -> State:
        info = dict(state.info)
        clock = info.pop("refresh_clock")  # unbatched: kept away from the vmapped env
        state = jax.lax.cond(
            (clock > 0) & (clock % self.every == 0),
            lambda s: self.env.refresh(s, s.info[POOL_KEY].stage, self.speed_progress,
                                       s.info[POOL_KEY].difficulty), lambda s: s,
            state.replace(info=info))
        state = self.env.step(state, action)
        return state.replace(info={**state.info, "refresh_clock": clock + 1})


class FreezeOnDone(Wrapper):
    """Evaluation: once an episode has ended, `step` returns its terminal state unchanged (every
    leaf), so a fixed-length rollout ends with each episode's last state. Works on one env or on
    a batch (`done` of any leading shape)."""

    def step(self, state: State, action: jax.Array) -> State:
        return _where(state.done > 0, state, self.env.step(state, action))
