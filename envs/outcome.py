"""The outcome of one env step as one typed struct: what training, the curriculum, evaluation and
Brax's trainer read about an episode, instead of string-keyed copies of it.

The env writes it into `State.info["outcome"]` on every step, before any reset, so the step on
which an episode ends carries that episode's outcome even when an auto-reset has already put the
next episode in the state. `brax_info` derives the few names Brax's own PPO reads from it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct



@struct.dataclass
class EpisodeOutcome:
    """One step's view of its episode (shapes for one env; a batch adds a leading axis)."""

    gates_passed: jax.Array  # () int32 gates passed in order so far
    n_gates: jax.Array  # () int32 gates in this course
    crashed: jax.Array  # () bool gate frame, floor, out of bounds or non-finite physics
    timed_out: jax.Array  # () bool the gate time budget expired or the step limit was reached
    truncated: jax.Array  # () bool the step limit only: a time limit whose value bootstraps
    lap_complete: jax.Array  # () bool every gate passed
    success: jax.Array  # () bool lap complete without a crash
    episode_steps: jax.Array  # () int32 control steps so far
    episode_time_s: jax.Array  # () float32 s
    episode_return: jax.Array  # () float32 sum of rewards so far
    jerk_mean: jax.Array  # () float32 mean action jerk so far
    jerk_max: jax.Array  # () float32 largest action jerk so far
    episode_stage: jax.Array  # () int32 the curriculum stage this episode's course was drawn for
    episode_difficulty: jax.Array  # () float32 the stage's difficulty ramp (1: the stage's own values)
    start_gate: jax.Array  # () int32 the gate the episode started before (0: the course start)
    gate_speed: jax.Array  # (max_gates,) m/s at each passage, 0 until passed
    gate_step: jax.Array  # (max_gates,) int32 control step of each passage, -1 until passed

    @property
    def done(self) -> jax.Array:
        """The episode ended on this step (a crash, a complete lap, or a time-out)."""
        return self.crashed | self.success | self.timed_out

    @property
    def next_gate(self) -> jax.Array:
        """Index of the gate the drone flies at (the last one once the lap is complete)."""
        return jnp.minimum(self.gates_passed, self.n_gates - 1)

    @property
    def budget_expired(self) -> jax.Array:
        """The episode ended because the gate time budget ran out (a failure, not a time limit)."""
        return self.timed_out & ~self.truncated

    @property
    def from_course_start(self) -> jax.Array:
        """The episode started at the course start (not before a later gate)."""
        return self.start_gate == 0

    @classmethod
    def start(cls, n_gates: jax.Array, episode_stage: jax.Array, max_gates: int,
              start_gate: jax.Array | int = 0, difficulty: jax.Array | float = 1.0) -> "EpisodeOutcome":
        """The outcome of an episode that has not taken a step yet (courses of `max_gates` slots)."""
        zero_b, zero_f = jnp.zeros((), bool), jnp.zeros((), jnp.float32)
        start_gate = jnp.asarray(start_gate, jnp.int32)
        return cls(
            gates_passed=start_gate, n_gates=jnp.asarray(n_gates, jnp.int32), crashed=zero_b,
            timed_out=zero_b, truncated=zero_b, lap_complete=zero_b, success=zero_b,
            episode_steps=jnp.zeros((), jnp.int32), episode_time_s=zero_f, episode_return=zero_f,
            jerk_mean=zero_f, jerk_max=zero_f, episode_stage=jnp.asarray(episode_stage, jnp.int32),
            episode_difficulty=jnp.asarray(difficulty, jnp.float32), start_gate=start_gate,
            gate_speed=jnp.zeros((max_gates,), jnp.float32),
            gate_step=jnp.full((max_gates,), -1, jnp.int32))


def brax_info(outcome: EpisodeOutcome) -> dict:
    """The info entries `brax.training.agents.ppo.train` reads (`truncation` bootstraps the value,
    `episode_done` and `episode_metrics` feed its training-metrics logger), all float32."""
    length = outcome.episode_steps.astype(jnp.float32)
    return {
        "truncation": outcome.truncated.astype(jnp.float32),
        "steps": length,
        "episode_done": outcome.done.astype(jnp.float32),
        "episode_metrics": {"sum_reward": outcome.episode_return, "length": length},
    }
