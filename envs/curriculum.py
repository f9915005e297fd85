"""The 3 -> 5 -> 10 gate curriculum and the speed scheduler, as state carried through the scan.

`init_curriculum` / `update_curriculum` are a pure pair (optax style). The rolling window is a
ring buffer of the last `promotion_window` episode outcomes of the current stage; any number of
envs may finish in one call (only the last `window` of them, in order, can stay). The trainer
calls it once per env step (the seed's rule) or once per iteration with the iteration's outcomes
in time order (`train.step`), and may widen every stage's window to the batch (`widen_windows`),
so that the promotion test does not depend on how many envs finish per step. A stage whose full
window falls below a demotion threshold, long enough after its promotion, goes back one stage.

With a difficulty ramp (`ramp_rungs` R > 0), every stage after the first is climbed in R + 1
rungs: rung r draws its courses at difficulty r / R (`StageTable.ramped`: the previous stage's
geometry, noise and wind at 0, the stage's own at 1), and a full window at the stage's threshold
moves to the next rung exactly as a promotion moves to the next stage (new window, speed
scheduler back to entry); a rung below the stage's own values is climbed once its window reaches
`ramp_threshold` (or the stage's threshold, if that is lower). Only the last rung, the stage's
own values, promotes, at the stage's threshold: the promotion test keeps the seed's meaning. Only episodes of the current stage and rung that started at the
course start fill the window.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from icarus_jax.envs.rewards import ScheduledParams
from icarus_jax.envs.stages import StageTable

# The scheduler starts moving once the window's success rate passes this: with the seed's
# stage-1 numbers, 40% success gives (0.4 - 0.1) / (0.8 - 0.1) = 0.43 of the way to target.
SCHEDULER_START_RATE = 0.1


@struct.dataclass
class CurriculumState:
    stage: jax.Array  # () int32 current stage
    window: jax.Array  # (max_window,) float32 outcomes (1 success, 0 failure) of the current stage
    window_pos: jax.Array  # () int32 next write slot
    window_count: jax.Array  # () int32 outcomes written in this stage (not capped)
    episodes_total: jax.Array  # () int32
    successes_total: jax.Array  # () int32
    episodes_in_stage: jax.Array  # () int32
    promotions: jax.Array  # () int32
    demotions: jax.Array  # () int32
    speed_progress: jax.Array  # () float32 in [0, 1]: where the scheduler stands in this stage
    rung: jax.Array  # () int32 the stage's difficulty rung, 0..ramp_rungs (stage 0: always the last)


def difficulty(state: CurriculumState, ramp_rungs: int) -> jax.Array:
    """The difficulty (0..1) the current stage's courses are drawn at: rung / ramp_rungs."""
    if ramp_rungs <= 0:
        return jnp.ones((), jnp.float32)
    return state.rung.astype(jnp.float32) / ramp_rungs


def start_stage_index(start_stage: int, n_stages: int) -> int:
    """The stage `start_stage` names: an index, or negative from the last (-1: the last stage, the
    track's with --track, whatever the stage set's length). Raises ValueError outside [-n, n)."""
    if not -n_stages <= start_stage < n_stages:
        raise ValueError(f"start_stage={start_stage}: must be in [{-n_stages}, {n_stages - 1}]")
    return start_stage % n_stages


def init_curriculum(table: StageTable, start_stage: int = 0, ramp_rungs: int = 0) -> CurriculumState:
    """A curriculum at `start_stage` (its first rung; stage 0 at its own values) with an empty
    window sized for the largest stage window."""
    # numpy, not jnp: the window size is a shape, and a jnp reduction of the (concrete, closed
    # over) table would be a tracer when init runs inside a jitted `init`/`train` function.
    max_window = int(np.max(np.asarray(table.promotion_window)))
    zero = jnp.zeros((), jnp.int32)
    return CurriculumState(
        stage=jnp.asarray(start_stage, jnp.int32), window=jnp.zeros((max_window,), jnp.float32),
        window_pos=zero, window_count=zero, episodes_total=zero, successes_total=zero,
        episodes_in_stage=zero, promotions=zero, demotions=zero, speed_progress=jnp.zeros((), jnp.float32),
        rung=jnp.asarray(ramp_rungs if start_stage == 0 else 0, jnp.int32))


def widen_windows(table: StageTable, min_window: int) -> StageTable:
    """`table` with every stage's promotion window at least `min_window` outcomes.

    With thousands of envs, 100 outcomes arrive within one or two env steps: a window of the
    batch's size (or more) spans several steps of learning, whatever the batch."""
    widened = np.maximum(np.asarray(table.promotion_window), int(min_window))
    return table.replace(promotion_window=jnp.asarray(widened, jnp.int32))


def window_size(state: CurriculumState, table: StageTable) -> jax.Array:
    return table.promotion_window[state.stage]


def success_rate(state: CurriculumState, table: StageTable) -> jax.Array:
    """Success rate over the filled part of the window (0 when empty)."""
    w = window_size(state, table)
    filled = jnp.minimum(state.window_count, w)
    used = jnp.arange(state.window.shape[0]) < filled
    return jnp.sum(jnp.where(used, state.window, 0.0)) / jnp.maximum(filled, 1)


def scheduler_progress(rate: jax.Array, threshold: jax.Array) -> jax.Array:
    """Fraction of the way from entry to target reward parameters at a given success rate."""
    return jnp.clip((rate - SCHEDULER_START_RATE) / (threshold - SCHEDULER_START_RATE), 0.0, 1.0)


def scheduled_params(table: StageTable, stage: jax.Array, progress: jax.Array) -> ScheduledParams:
    """Reward parameters of `stage` at scheduler `progress`: lerp(entry, target, progress)."""
    row = table.at(stage)

    def lerp(a, b):
        return a + (b - a) * progress

    speed_frac = lerp(row.speed_entry_fraction, 1.0)
    return ScheduledParams(
        gate_time_budget=lerp(row.gate_time_budget_entry, row.gate_time_budget_target),
        w_vel_align=lerp(row.w_vel_align_entry, row.w_vel_align_target),
        w_forward_speed=row.w_forward_speed * speed_frac,
        target_speed=row.target_speed,
        w_lateral_drift=row.w_lateral_drift * speed_frac,
        min_forward_speed=row.min_forward_speed,
    )


def update_curriculum(state: CurriculumState, table: StageTable, done: jax.Array,
                      success: jax.Array, episode_stage: jax.Array | None = None, *,
                      start_gate: jax.Array | None = None, episode_difficulty: jax.Array | None = None,
                      ramp_rungs: int = 0, ramp_threshold: float = 1.0, demotion_threshold: float = 0.0,
                      demotion_patience: float = 1.0) -> CurriculumState:
    """Record the outcomes of the envs that finished (`done`, `success`: (N,) bool, in the order
    they finished), then promote if the full window reaches the stage's threshold. On promotion
    the window and the speed scheduler start over.

    `episode_stage` (N,), the stage each finished episode was drawn for (`info["episode_stage"]`),
    keeps episodes of any other stage (started before a promotion or demotion, or mixed in from
    earlier stages) out of the current stage's window. Without it, a large batch fills the new
    window within a few steps with the old, easier stage's outcomes and promotes again at once.

    `start_gate` (N,) keeps episodes that started before a later gate out of it too, and
    `episode_difficulty` (N,) those drawn at another rung of the ramp (`ramp_rungs` and
    `ramp_threshold`, above).

    Demotion (off at `demotion_threshold` 0): once the stage has recorded `demotion_patience`
    windows of its own episodes, a full window whose success rate is below `demotion_threshold`
    sends the curriculum back one stage (at its own values), with an empty window and the speed
    scheduler at the lower stage's entry values.
    """
    w = window_size(state, table)
    finished = done.astype(bool)
    n_finished = jnp.sum(finished.astype(jnp.int32))
    n_success = jnp.sum((finished & success.astype(bool)).astype(jnp.int32))
    done = finished if episode_stage is None else finished & (episode_stage == state.stage)
    if start_gate is not None:
        done = done & (start_gate == 0)
    if episode_difficulty is not None:
        done = done & (episode_difficulty == difficulty(state, ramp_rungs))
    k = jnp.sum(done.astype(jnp.int32))
    rank = jnp.cumsum(done.astype(jnp.int32)) - 1  # order of each finisher among this call's
    keep = done & (rank >= k - w)  # only the last w finishers fit in the window
    slot = jnp.where(keep, (state.window_pos + rank) % w, state.window.shape[0])  # OOB = dropped
    window = state.window.at[slot].set(success.astype(jnp.float32), mode="drop")
    state = state.replace(
        window=window, window_pos=(state.window_pos + k) % w, window_count=state.window_count + k,
        episodes_total=state.episodes_total + n_finished,
        successes_total=state.successes_total + n_success,
        episodes_in_stage=state.episodes_in_stage + k)
    rate = success_rate(state, table)
    threshold = table.promotion_threshold[state.stage]
    last = table.n_stages - 1
    full = state.window_count >= w
    passed = full & (rate >= threshold)
    top = jnp.asarray(max(ramp_rungs, 0), jnp.int32)
    # A rung below the stage's own values is climbed at `ramp_threshold` (or the stage's, if lower).
    climb = full & (rate >= jnp.minimum(threshold, ramp_threshold)) & (state.rung < top)
    promote = passed & ~climb & (state.rung >= top) & (state.stage < last)
    patience = jnp.maximum(jnp.ceil(demotion_patience * w).astype(jnp.int32), w)
    demote = ((state.stage > 0) & (state.episodes_in_stage >= patience) & (rate < demotion_threshold)
              & ~passed & ~climb)
    zero = jnp.zeros((), jnp.int32)

    def moved_to(stage, rung, promotions, demotions):
        return state.replace(
            stage=stage, rung=rung, window=jnp.zeros_like(state.window), window_pos=zero,
            window_count=zero, episodes_in_stage=zero, promotions=promotions, demotions=demotions,
            speed_progress=jnp.zeros((), jnp.float32))

    climbed = moved_to(state.stage, state.rung + 1, state.promotions, state.demotions)
    promoted = moved_to(state.stage + 1, zero, state.promotions + 1, state.demotions)
    demoted = moved_to(state.stage - 1, top, state.promotions, state.demotions + 1)
    stayed = state.replace(speed_progress=scheduler_progress(rate, threshold))
    out = stayed
    for cond, case in ((climb, climbed), (promote, promoted), (demote, demoted)):  # exclusive
        out = jax.tree_util.tree_map(lambda a, b, c=cond: jnp.where(c, a, b), case, out)
    return out
