"""The seed's 73-dimensional refined observation with fixed per-group normalization.

No running statistics: every group is divided by a fixed scale, so evaluation is deterministic
and checkpoints compare. Gate-relative quantities are in the body frame ("B"), so the policy
learns to thread gates rather than memorize coordinates. Missing gates past the course's end
read as zeros with their valid flag 0.

| index | content                                               | frame | units  | scale  |
|-------|-------------------------------------------------------|-------|--------|--------|
| 0-2   | position relative to the course start                 | world | m      | /10    |
| 3-5   | velocity                                              | B     | m/s    | /10    |
| 6-8   | roll, pitch, yaw                                      | -     | rad    | /pi    |
| 9-11  | body rates                                            | B     | rad/s  | /10    |
| 12-14 | next gate (1) centre relative to the drone            | B     | m      | /10    |
| 15-17 | gate 1 normal (direction of travel)                   | B     | -      | 1      |
| 18-20 | gate 2 centre relative to the drone                   | B     | m      | /10    |
| 21-23 | gate 2 normal                                         | B     | -      | 1      |
| 24-26 | gate 3 centre relative to the drone                   | B     | m      | /10    |
| 27-29 | gate 3 normal                                         | B     | -      | 1      |
| 30-32 | aperture of gates 1-3                                 | -     | m      | /1     |
| 33-35 | gate yaw minus drone yaw, gates 1-3, wrapped          | -     | rad    | /pi    |
| 36-38 | distance to gates 1-3                                 | -     | m      | /10    |
| 39-41 | gate valid flags, gates 1-3                           | -     | 0/1    | 1      |
| 42-45 | previous raw policy action                            | -     | -      | 1      |
| 46-48 | gravity direction                                     | B     | -      | 1      |
| 49-51 | velocity                                              | world | m/s    | /10    |
| 52-54 | drone position in gate 1's frame (x along travel)     | gate1 | m      | /5     |
| 55-57 | drone velocity in gate 1's frame                      | gate1 | m/s    | /10    |
| 58-61 | motor thrusts, 0..max mapped to -1..1                 | -     | -      | 1      |
| 62    | fraction of the course's gates passed                 | -     | -      | 1      |
| 63    | gates remaining                                       | -     | gates  | /10    |
| 64    | gate time budget left: budget minus steps since gate  | -     | steps  | /300   |
| 65    | episode steps                                         | -     | steps  | /1000  |
| 66    | altitude above the floor                              | world | m      | /5     |
| 67-70 | previous applied (smoothed) action                    | -     | -      | 1      |
| 71    | speed                                                 | -     | m/s    | /10    |
| 72    | next gate is the last one (0/1)                       | -     | -      | 1      |
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from icarus_jax.envs.course import Course, to_gate_frame, vector_to_gate_frame
from icarus_jax.envs.drone import MAX_GATES, euler_from_mat

OBS_SIZE = 73
POS_SCALE_M = 10.0
VEL_SCALE_MPS = 10.0
RATE_SCALE_RADPS = 10.0
LOCAL_POS_SCALE_M = 5.0
ALT_SCALE_M = 5.0
# Timers use fixed scales, never the run's own limits, so that training (scheduled budgets,
# 1000-step episodes) and evaluation (a fixed 300-step budget, 2000-step episodes) show the
# policy the same number for the same situation.
GATE_TIMER_SCALE_STEPS = 300.0
EPISODE_TIMER_SCALE_STEPS = 1000.0
OBS_CLIP = 10.0

# name -> (start, stop) of each group; the table above in code form (tests check it).
OBS_LAYOUT: dict[str, tuple[int, int]] = {
    "position": (0, 3), "velocity_body": (3, 6), "euler": (6, 9), "body_rate": (9, 12),
    "gate1_rel": (12, 15), "gate1_normal": (15, 18), "gate2_rel": (18, 21), "gate2_normal": (21, 24),
    "gate3_rel": (24, 27), "gate3_normal": (27, 30), "gate_size": (30, 33), "gate_rel_yaw": (33, 36),
    "gate_dist": (36, 39), "gate_valid": (39, 42), "prev_raw_action": (42, 46),
    "gravity_body": (46, 49), "velocity_world": (49, 52), "gate1_local_pos": (52, 55),
    "gate1_local_vel": (55, 58), "motor_thrust": (58, 62), "progress": (62, 63),
    "gates_remaining": (63, 64), "gate_timer": (64, 65), "episode_timer": (65, 66),
    "altitude": (66, 67), "prev_applied_action": (67, 71), "speed": (71, 72), "last_gate": (72, 73),
}


def _wrap(angle: jax.Array) -> jax.Array:
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def observe(*, pos: jax.Array, vel: jax.Array, rot: jax.Array, body_rate: jax.Array, course: Course,
            next_gate: jax.Array, prev_raw_action: jax.Array, prev_applied_action: jax.Array,
            motor_thrust_frac: jax.Array, steps_since_gate: jax.Array, gate_time_budget: jax.Array,
            steps: jax.Array) -> jax.Array:
    """The 73-dim observation of one drone (see the module table).

    `gate_time_budget` is the number of control steps the episode allows between gates (the
    scheduled budget in training, the harness's fixed one in evaluation); the policy sees how
    much of it is left, so a budget expiry, which ends the episode as a failure, is observable.
    """
    rot_t = rot.T  # world -> body
    euler = euler_from_mat(rot)
    idx = next_gate + jnp.arange(3)
    valid = (idx < course.n_gates).astype(jnp.float32)
    safe = jnp.clip(idx, 0, course.max_gates - 1)
    gpos, gyaw, gsize = course.pos[safe], course.yaw[safe], course.size[safe]
    rel_world = gpos - pos
    rel_body = rel_world @ rot  # (3, 3): each row rot^T @ v
    normal_world = jnp.stack([jnp.cos(gyaw), jnp.sin(gyaw), jnp.zeros(3)], -1)
    normal_body = normal_world @ rot
    dist = jnp.linalg.norm(rel_world, axis=-1)
    v = valid[:, None]
    gate_block = jnp.concatenate([rel_body / POS_SCALE_M * v, normal_body * v], -1).reshape(-1)
    g1 = jnp.clip(next_gate, 0, course.max_gates - 1)
    local_pos = to_gate_frame(pos, course.pos[g1], course.yaw[g1]) * valid[0]
    local_vel = vector_to_gate_frame(vel, course.yaw[g1]) * valid[0]
    n = course.n_gates.astype(jnp.float32)
    obs = jnp.concatenate([
        (pos - course.start_pos) / POS_SCALE_M,
        rot_t @ vel / VEL_SCALE_MPS,
        euler / jnp.pi,
        body_rate / RATE_SCALE_RADPS,
        gate_block,
        gsize * valid,
        _wrap(gyaw - euler[2]) / jnp.pi * valid,
        dist / POS_SCALE_M * valid,
        valid,
        prev_raw_action,
        rot_t @ jnp.array([0.0, 0.0, -1.0]),
        vel / VEL_SCALE_MPS,
        local_pos / LOCAL_POS_SCALE_M,
        local_vel / VEL_SCALE_MPS,
        motor_thrust_frac * 2.0 - 1.0,
        jnp.stack([
            next_gate / n,
            (n - next_gate) / MAX_GATES,  # a fixed scale (10), whatever the course's slots
            (gate_time_budget - steps_since_gate) / GATE_TIMER_SCALE_STEPS,
            steps / EPISODE_TIMER_SCALE_STEPS,
            pos[2] / ALT_SCALE_M,
        ]),
        prev_applied_action,
        jnp.stack([jnp.linalg.norm(vel) / VEL_SCALE_MPS, (next_gate == course.n_gates - 1).astype(jnp.float32)]),
    ])
    return jnp.clip(obs, -OBS_CLIP, OBS_CLIP)
