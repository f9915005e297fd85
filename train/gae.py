"""Generalized advantage estimation that tells time limits from terminations.

A crash or a finished lap is a termination: nothing follows, the next value is 0. A time limit
(episode limit or gate time budget) is a truncation: the episode could have gone on, so the
value of its final observation bootstraps. Either way the advantage chain stops at the episode's
end, since the next step belongs to a new episode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def compute_gae(rewards: jax.Array, values: jax.Array, next_values: jax.Array, dones: jax.Array,
                truncations: jax.Array, gamma: float, lam: float) -> tuple[jax.Array, jax.Array]:
    """Advantages and value targets, all arrays (T, B) in time order.

    `next_values[t]` is V of the observation reached by step t *before* any auto-reset.
    """
    terminations = dones * (1.0 - truncations)
    deltas = rewards + gamma * (1.0 - terminations) * next_values - values
    carry_on = gamma * lam * (1.0 - dones)

    def back(acc, xs):
        delta, keep = xs
        acc = delta + keep * acc
        return acc, acc

    _, advantages = jax.lax.scan(back, jnp.zeros_like(deltas[0]), (deltas, carry_on), reverse=True)
    return advantages, advantages + values
