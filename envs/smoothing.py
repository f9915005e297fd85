"""Action smoothing: the seed's EMA filter on policy outputs, and per-episode jerk statistics.

The filter state lives in the env state (no Python-side `_prev_action`), so it is carried through
`lax.scan` and reset with the episode. Jerk here is the second difference of the applied action
per control step, |a_t - 2 a_{t-1} + a_{t-2}|; the first step of an episode has none.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


def ema_filter(raw: jax.Array, prev_applied: jax.Array, alpha: jax.Array, first_step: jax.Array) -> jax.Array:
    """`alpha * raw + (1 - alpha) * prev`; the first action of an episode passes through."""
    return jnp.where(first_step, raw, alpha * raw + (1.0 - alpha) * prev_applied)


@struct.dataclass
class JerkStats:
    """Running per-episode jerk statistics of the applied action."""

    total: jax.Array  # () sum of per-step jerk
    peak: jax.Array  # () max per-step jerk
    count: jax.Array  # () int32 steps with a jerk value

    @classmethod
    def zero(cls) -> "JerkStats":
        return cls(total=jnp.zeros(()), peak=jnp.zeros(()), count=jnp.zeros((), jnp.int32))

    @property
    def mean(self) -> jax.Array:
        return self.total / jnp.maximum(self.count, 1)


def step_jerk(applied: jax.Array, prev: jax.Array, prev_prev: jax.Array) -> jax.Array:
    """|a_t - 2 a_{t-1} + a_{t-2}| (Euclidean norm over the 4 action values)."""
    return jnp.linalg.norm(applied - 2.0 * prev + prev_prev)


def update_jerk(stats: JerkStats, jerk: jax.Array, valid: jax.Array) -> JerkStats:
    """Add one step's jerk when `valid` (the episode has two earlier actions)."""
    return JerkStats(
        total=stats.total + jnp.where(valid, jerk, 0.0),
        peak=jnp.where(valid, jnp.maximum(stats.peak, jerk), stats.peak),
        count=stats.count + valid.astype(jnp.int32),
    )
