"""The RacingRewardShaper: eight modular reward terms, each a pure function of arrays.

The formulas are the seed's (`shared/seed/inside-the-training-loop.txt`), plus a ninth named
term, `stall`, charged when the gate-time budget expires (the seed truncated those episodes,
which made stalling free). Dense terms are rates
per second of flight: the shaper multiplies them by the control period, so changing the control
rate does not change what a second of good flying earns. Event terms (gate, crash) are per event.
`shape_reward` returns the total and every term by name, for `reward/<name>` logging.

The two bonuses that depend on where the drone is rather than on how it moves (gate proximity
and heading alignment) come in two forms (`RewardParams.bonus_form`): the seed's, a rate paid at
every step ("rate"), or the difference of that same formula used as a potential,
Phi(s') - Phi(s), with Phi = 0 once an episode has terminated ("potential", Ng, Harada & Russell
1999). The rate form pays a drone for holding still in front of a gate; the potential form pays
only for moving to where the formula is higher, sums to -Phi(start) over any episode that ends
by a crash, a lap or a budget expiry, and so cannot change which way of flying is best.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

from icarus_jax.envs.course import to_gate_frame


@struct.dataclass
class RewardParams:
    """Weights of the terms that do not change with the curriculum (the scheduled ones live in
    the StageTable and reach the shaper as `ScheduledParams`)."""

    w_gate: float = 10.0  # per gate passed
    lap_bonus: float = 20.0  # extra on the last gate
    w_progress: float = 2.0  # per metre of approach to the next gate's centre
    w_proximity: float = 1.0  # per second, peak of the aperture Gaussian
    approach_range: float = 5.0  # m on the approach side where the Gaussian acts
    w_heading: float = 0.2  # per second, body x axis toward the next gate
    min_speed: float = 0.5  # m/s under which velocity alignment pays nothing
    speed_scale_max: float = 10.0  # m/s where velocity alignment's speed weight saturates
    w_action_change: float = 0.5  # per second, on |a_t - a_{t-1}|^2
    w_jerk: float = 0.25  # per second, on |a_t - 2 a_{t-1} + a_{t-2}|^2
    base_crash_penalty: float = 10.0
    crash_speed_scale: float = 0.3
    crash_progress_discount: float = 0.3
    min_penalty_fraction: float = 0.2
    # On gate-time-budget expiry: this fraction of the penalty a zero-speed crash with the same
    # progress would pay. At 0 (the default, the behaviour before the term existed) hovering until
    # the budget runs out costs nothing while a crash costs ~10, and the GPU sweep of session 2
    # learned to hover after promotions; whether a penalty fixes that is not measured yet.
    stall_penalty: float = 0.0
    # "rate": proximity and heading paid per second, the seed's form; "potential": their change.
    bonus_form: str = struct.field(pytree_node=False, default="rate")


@struct.dataclass
class ScheduledParams:
    """The reward parameters the speed scheduler moves from entry to target within a stage."""

    gate_time_budget: jax.Array  # control steps allowed between gates
    w_vel_align: jax.Array
    w_forward_speed: jax.Array
    target_speed: jax.Array
    w_lateral_drift: jax.Array
    min_forward_speed: jax.Array


def gate_passage_reward(passed: jax.Array, is_last: jax.Array, w_gate: float, lap_bonus: float) -> jax.Array:
    """w_gate per gate passed, plus lap_bonus when it was the course's last gate."""
    return passed * (w_gate + is_last * lap_bonus)


def progress_reward(prev_dist: jax.Array, dist: jax.Array, w_progress: float) -> jax.Array:
    """Reduction of the distance (m) to the next gate's centre since the last step."""
    return w_progress * (prev_dist - dist)


def gate_proximity_bonus(drone_pos: jax.Array, gate_pos: jax.Array, gate_yaw: jax.Array,
                         gate_size: jax.Array, w_proximity: float, approach_range: float) -> jax.Array:
    """The seed's 2-D Gaussian in the gate's local y-z plane, on the approach side only."""
    local = to_gate_frame(drone_pos, gate_pos, gate_yaw)
    on_approach = (local[0] < 0.0) & (local[0] >= -approach_range)
    approach_weight = 1.0 - jnp.abs(local[0]) / approach_range
    sigma = jnp.maximum(gate_size / 2.0, 0.1)
    gaussian = jnp.exp(-(local[1] ** 2 + local[2] ** 2) / (2.0 * sigma**2))
    return jnp.where(on_approach, w_proximity * gaussian * approach_weight, 0.0)


def heading_alignment(body_x_world: jax.Array, drone_pos: jax.Array, gate_pos: jax.Array,
                      w_heading: float) -> jax.Array:
    """Cosine between the body's forward axis and the direction to the gate, scaled."""
    to_gate = gate_pos - drone_pos
    to_gate = to_gate / (jnp.linalg.norm(to_gate) + 1e-6)
    return w_heading * jnp.dot(body_x_world, to_gate)


def velocity_alignment_reward(velocity: jax.Array, drone_pos: jax.Array, gate_pos: jax.Array,
                              w_vel_align: jax.Array, min_speed: float, speed_scale_max: float) -> jax.Array:
    """The seed's speed-weighted cosine between velocity and the direction to the gate."""
    speed = jnp.linalg.norm(velocity)
    vel_unit = velocity / jnp.maximum(speed, 1e-6)
    to_gate = gate_pos - drone_pos
    to_gate_unit = to_gate / jnp.maximum(jnp.linalg.norm(to_gate), 1e-6)
    cos_align = jnp.dot(vel_unit, to_gate_unit)
    speed_weight = jnp.minimum(speed / speed_scale_max, 1.0)
    ok = (speed >= min_speed) & (cos_align > 0.0)
    return jnp.where(ok, w_vel_align * cos_align * speed_weight, 0.0)


def progressive_speed_reward(velocity: jax.Array, drone_pos: jax.Array, gate_pos: jax.Array,
                             w_forward_speed: jax.Array, target_speed: jax.Array,
                             w_lateral_drift: jax.Array, min_forward_speed: jax.Array) -> jax.Array:
    """tanh(v_forward / target) bonus above min_forward_speed, minus a quadratic lateral drift.

    Forward is toward the next gate; drift is the speed across that line, measured against the
    target speed so that the penalty is dimensionless.
    """
    to_gate = gate_pos - drone_pos
    direction = to_gate / jnp.maximum(jnp.linalg.norm(to_gate), 1e-6)
    v_forward = jnp.dot(velocity, direction)
    v_lateral = jnp.linalg.norm(velocity - v_forward * direction)
    bonus = jnp.where(v_forward > min_forward_speed, w_forward_speed * jnp.tanh(v_forward / target_speed), 0.0)
    return bonus - w_lateral_drift * (v_lateral / target_speed) ** 2


def smoothness_penalty(action: jax.Array, prev_action: jax.Array, prev_prev_action: jax.Array,
                       w_action_change: float, w_jerk: float) -> jax.Array:
    """Negative: squared action change plus squared second difference (jerk) of applied actions."""
    change = jnp.sum((action - prev_action) ** 2)
    jerk = jnp.sum((action - 2.0 * prev_action + prev_prev_action) ** 2)
    return -(w_action_change * change + w_jerk * jerk)


def scaled_crash_penalty(base_crash_penalty: float, gates_passed: jax.Array, total_gates: jax.Array,
                         speed_at_crash: jax.Array, crash_speed_scale: float,
                         crash_progress_discount: float, min_penalty_fraction: float) -> jax.Array:
    """The seed's crash penalty magnitude: discounted by progress, amplified by speed."""
    progress_ratio = gates_passed / jnp.maximum(total_gates, 1)
    progress_discount = crash_progress_discount * progress_ratio
    speed_norm = jnp.minimum(speed_at_crash / 10.0, 2.0)
    speed_amplifier = 1.0 + crash_speed_scale * speed_norm
    fraction = jnp.maximum((1.0 - progress_discount) * speed_amplifier, min_penalty_fraction)
    return base_crash_penalty * fraction


BONUS_FORMS = ("rate", "potential")
POTENTIAL_TERMS = ("proximity", "heading")  # the terms `bonus_form` switches


def potential_difference(phi_before: jax.Array, phi_after: jax.Array, terminal: jax.Array) -> jax.Array:
    """Phi(s') - Phi(s), with Phi(s') = 0 when the step ended the episode by a termination."""
    return jnp.where(terminal > 0, 0.0, phi_after) - phi_before


def _proximity_phi(p: RewardParams, pos, gate_pos, gate_yaw, gate_size) -> jax.Array:
    return gate_proximity_bonus(pos, gate_pos, gate_yaw, gate_size, p.w_proximity, p.approach_range)


def _proximity(p: RewardParams, s: ScheduledParams, x: SimpleNamespace) -> jax.Array:
    """The seed's aperture Gaussian on the approach side: per second ("rate"), or its change."""
    if p.bonus_form == "potential":
        return potential_difference(
            _proximity_phi(p, x.prev_drone_pos, x.gate_pos, x.gate_yaw, x.gate_size),
            _proximity_phi(p, x.drone_pos, x.next_gate_pos, x.next_gate_yaw, x.next_gate_size), x.terminal)
    return x.dt_s * _proximity_phi(p, x.drone_pos, x.gate_pos, x.gate_yaw, x.gate_size)


def _heading(p: RewardParams, s: ScheduledParams, x: SimpleNamespace) -> jax.Array:
    """Cosine of the body's forward axis to the next gate: per second ("rate"), or its change."""
    if p.bonus_form == "potential":
        return potential_difference(
            heading_alignment(x.prev_body_x_world, x.prev_drone_pos, x.gate_pos, p.w_heading),
            heading_alignment(x.body_x_world, x.drone_pos, x.next_gate_pos, p.w_heading), x.terminal)
    return x.dt_s * heading_alignment(x.body_x_world, x.drone_pos, x.gate_pos, p.w_heading)


def _crash(p: RewardParams, s: ScheduledParams, x: SimpleNamespace) -> jax.Array:
    """Minus the seed's scaled crash penalty, on the step of a crash."""
    return -x.crashed * scaled_crash_penalty(p.base_crash_penalty, x.gates_passed_before, x.n_gates, x.speed,
                                             p.crash_speed_scale, p.crash_progress_discount, p.min_penalty_fraction)


def _stall(p: RewardParams, s: ScheduledParams, x: SimpleNamespace) -> jax.Array:
    """Minus stall_penalty x a zero-speed crash's penalty, when the gate time budget expires."""
    return -x.stalled * p.stall_penalty * scaled_crash_penalty(
        p.base_crash_penalty, x.gates_passed_before, x.n_gates, jnp.zeros(()), p.crash_speed_scale,
        p.crash_progress_discount, p.min_penalty_fraction)


# The terms, in the order they are summed and logged (`reward/<name>`): the one list of their names.
# Each reads the step's inputs (`shape_reward`'s arguments, plus the drone's speed) as `x`.
_TERMS: dict[str, Callable[[RewardParams, ScheduledParams, SimpleNamespace], jax.Array]] = {
    "gate_pass": lambda p, s, x: gate_passage_reward(x.passed, x.is_last, p.w_gate, p.lap_bonus),
    "progress": lambda p, s, x: progress_reward(x.prev_dist, x.dist, p.w_progress),
    "proximity": _proximity,
    "heading": _heading,
    "vel_align": lambda p, s, x: x.dt_s * velocity_alignment_reward(
        x.velocity, x.drone_pos, x.gate_pos, s.w_vel_align, p.min_speed, p.speed_scale_max),
    "speed": lambda p, s, x: x.dt_s * progressive_speed_reward(
        x.velocity, x.drone_pos, x.gate_pos, s.w_forward_speed, s.target_speed, s.w_lateral_drift,
        s.min_forward_speed),
    "smoothness": lambda p, s, x: x.dt_s * smoothness_penalty(
        x.action, x.prev_action, x.prev_prev_action, p.w_action_change, p.w_jerk),
    "crash": _crash,
    "stall": _stall,
}
REWARD_TERMS = tuple(_TERMS)


def shape_reward(p: RewardParams, s: ScheduledParams, *, dt_s: float, passed: jax.Array,
                 is_last: jax.Array, crashed: jax.Array, stalled: jax.Array, terminal: jax.Array,
                 gates_passed_before: jax.Array, n_gates: jax.Array, prev_dist: jax.Array,
                 dist: jax.Array, prev_drone_pos: jax.Array, drone_pos: jax.Array,
                 velocity: jax.Array, prev_body_x_world: jax.Array, body_x_world: jax.Array,
                 gate_pos: jax.Array, gate_yaw: jax.Array, gate_size: jax.Array,
                 next_gate_pos: jax.Array, next_gate_yaw: jax.Array, next_gate_size: jax.Array,
                 action: jax.Array, prev_action: jax.Array, prev_prev_action: jax.Array) -> tuple[jax.Array, dict]:
    """Total reward and every term by name. Dense terms are scaled by dt_s (rates per second).

    The geometry terms refer to the gate that was next at the start of the step (`gate_*`); on
    the step that passes it, progress is taken against that gate, so passing never looks like
    moving away. The potential form of the bonuses (`bonus_form="potential"`) compares the state
    before the step (`prev_*`, that gate) with the state after it (the gate next after the step,
    `next_gate_*`), and takes Phi = 0 after a `terminal` step (a crash, a lap, a budget expiry;
    not the episode step limit, whose value bootstraps). `stalled` (the gate-time budget expired
    on this step) costs `stall_penalty` times a zero-speed crash's penalty at the same progress.
    """
    step = dict(locals())  # exactly the arguments: the terms read them by name
    x = SimpleNamespace(**step, speed=jnp.linalg.norm(velocity))
    terms = {name: term(p, s, x) for name, term in _TERMS.items()}
    # After a crash only the penalty counts: no progress or bonus for flying into a frame. (A
    # potential term already paid its -Phi there: zeroing it would keep what it had earned.)
    keep = {"crash"} | (set(POTENTIAL_TERMS) if p.bonus_form == "potential" else set())
    terms = {k: v if k in keep else jnp.where(crashed > 0, 0.0, v) for k, v in terms.items()}
    total = sum(terms.values())
    return total, terms
