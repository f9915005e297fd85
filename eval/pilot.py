"""A scripted reference pilot: a geometric controller, no learning, flying from the observation alone.

It proves the world and the harness can be flown, gives a lap-time reference, and is a strong test
fixture. It is a `policy_fn(params, obs)` like any trained policy (`params=None` = the default
gains) and uses only the 73-dim observation, in the body frame where the observation gives it:

1. guidance: a target velocity of constant speed toward an aim point a little beyond the next
   gate's centre along its normal, so the drone crosses the gate plane near the centre while
   already moving through; close to the gate the aim slides toward the gate after it, so the turn
   starts early; a drone that missed the gate (past its plane) aims before it to come round;
2. a PD law on velocity gives the desired acceleration; adding gravity gives the desired thrust
   vector, whose direction is the desired body z axis and whose projection on the current body
   z axis is the collective thrust;
3. body-rate commands turn the body z axis toward the desired one (roll and pitch) and the body
   x axis toward the target velocity (yaw);
4. the env's EMA smoothing of actions is undone from the previous applied action in the
   observation, so the applied action is close to the one intended.

The drone constants it needs (thrust-to-weight, rate limits) are the nominal `DroneParams`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from icarus_jax.envs.drone import GRAVITY_MPS2, DroneParams
from icarus_jax.envs.observation import LOCAL_POS_SCALE_M, OBS_LAYOUT, POS_SCALE_M, VEL_SCALE_MPS

_NOMINAL = DroneParams()


@struct.dataclass
class PilotGains:
    """The pilot's tuning, a pytree of floats: new gains do not recompile the evaluator."""

    cruise_speed_mps: float = 12.0  # target speed along the path
    aim_beyond_m: float = 1.0  # aim point beyond the gate centre along its normal
    lookahead_m: float = 1.5  # within this distance of the gate plane, blend toward the next gate
    lookahead_blend: float = 0.5  # how far (0..1) the aim moves toward the next gate's aim point
    k_vel_per_s: float = 8.0  # velocity error -> acceleration
    max_accel_mps2: float = 30.0  # cap on the commanded horizontal plus vertical acceleration
    k_att_per_s: float = 12.0  # tilt error (rad) -> roll/pitch rate (rad/s)
    k_yaw_per_s: float = 2.0  # heading error (rad) -> yaw rate (rad/s)
    recover_m: float = 2.0  # past the plane but missed: aim this far before the gate to come round
    approach_frac: float = 0.0  # aim this fraction of the distance to the plane back along the gate's
    # axis, so a drone off to the side curves onto the axis and crosses square (0: at the gate)
    ema_compensation: float = 1.0  # 1 undoes the env's EMA (alpha 0.5) exactly, 0 ignores it
    ema_alpha: float = 0.5  # the env's action smoothing coefficient


def _group(obs: jax.Array, name: str) -> jax.Array:
    start, stop = OBS_LAYOUT[name]
    return obs[start:stop]


def _collective_action(thrust_to_weight: jax.Array) -> jax.Array:
    """Invert the env's piecewise-linear thrust map: 0 -> -1, hover -> 0, max -> +1."""
    tw_max = _NOMINAL.thrust_to_weight
    return jnp.where(thrust_to_weight < 1.0, thrust_to_weight - 1.0,
                     (thrust_to_weight - 1.0) / (tw_max - 1.0))


def _unit(v: jax.Array) -> jax.Array:
    return v / jnp.maximum(jnp.linalg.norm(v), 1e-6)


def scripted_policy(params: PilotGains | None, obs: jax.Array) -> jax.Array:
    """The scripted pilot's action (4,) in [-1, 1] for one observation (73,)."""
    p = PilotGains() if params is None else params
    g = GRAVITY_MPS2
    gate1 = _group(obs, "gate1_rel") * POS_SCALE_M  # next gate centre relative to the drone, body
    normal1 = _group(obs, "gate1_normal")
    gate2 = _group(obs, "gate2_rel") * POS_SCALE_M
    normal2 = _group(obs, "gate2_normal")
    has_gate2 = _group(obs, "gate_valid")[1]
    local = _group(obs, "gate1_local_pos") * LOCAL_POS_SCALE_M  # drone in gate 1's frame
    vel = _group(obs, "velocity_body") * VEL_SCALE_MPS
    up = -_group(obs, "gravity_body")  # world up in the body frame

    # 1. guidance: aim beyond gate 1; near its plane slide the aim toward gate 2's. A drone past
    # the plane has missed the gate: aim before it to come round to the approach side.
    missed = local[0] > 0.0
    before1 = jnp.maximum(-local[0], 0.0)  # distance to gate 1's plane, m
    before2 = jnp.maximum(jnp.dot(gate2, normal2), 0.0)  # ... and to gate 2's
    aim1 = gate1 + jnp.where(missed, -p.recover_m, p.aim_beyond_m - p.approach_frac * before1) * normal1
    aim2 = gate2 + (p.aim_beyond_m - p.approach_frac * before2) * normal2
    near = jnp.clip(1.0 + local[0] / p.lookahead_m, 0.0, 1.0) * has_gate2 * ~missed  # 1 at the plane
    aim = aim1 + p.lookahead_blend * near * (aim2 - aim1)
    vel_target = p.cruise_speed_mps * _unit(aim)

    # 2. velocity PD -> desired acceleration -> thrust vector (specific force, body frame).
    accel = p.k_vel_per_s * (vel_target - vel)
    accel = accel * jnp.minimum(1.0, p.max_accel_mps2 / jnp.maximum(jnp.linalg.norm(accel), 1e-6))
    force = accel + g * up
    z_target = _unit(force)
    thrust_to_weight = jnp.maximum(force[2], 0.0) / g  # what the current attitude can deliver

    # 3. rates: rotate body z onto z_target (axis z x z_target), yaw the nose toward the aim.
    axis = jnp.stack([-z_target[1], z_target[0]])
    tilt_err = jnp.arctan2(jnp.linalg.norm(axis), z_target[2])
    rate_rp = p.k_att_per_s * tilt_err * axis / jnp.maximum(jnp.linalg.norm(axis), 1e-6)
    heading_err = jnp.arctan2(vel_target[1], vel_target[0])
    rate_yaw = p.k_yaw_per_s * heading_err

    action = jnp.concatenate([
        _collective_action(thrust_to_weight)[None],
        rate_rp / _NOMINAL.max_rate_rp_radps,
        (rate_yaw / _NOMINAL.max_rate_yaw_radps)[None],
    ])
    action = jnp.clip(action, -1.0, 1.0)

    # 4. pre-compensate the EMA: applied = alpha raw + (1 - alpha) prev  =>  raw for applied = action.
    prev = _group(obs, "prev_applied_action")
    raw = prev + (action - prev) / p.ema_alpha
    first_step = _group(obs, "episode_timer")[0] <= 0.0  # the env passes the first action through
    raw = action + jnp.where(first_step, 0.0, p.ema_compensation) * (raw - action)
    return jnp.clip(raw, -1.0, 1.0)


# Tuned on Track Alpha (100 seeds: all complete, lap ~4.5 s, peak gate speed ~12 m/s), and a
# slower variant for the random courses of the last curriculum stage (sharper turns, 3 m/s wind,
# +-10% dynamics), where 12 m/s hits frames: ~98% complete at 7 m/s on the held-out seeds.
# Other tracks (sharp turns of 90 degrees and more between gates 5 m apart, 2 m climbs, 0.8 m
# gates) need the approach along each gate's axis and less lookahead: with them every built-in
# track completes on 100 seeds at 10 m/s (the README's table; 8-10 m/s all complete on 50 seeds,
# 12 m/s crashes on figure8).
TRACK_ALPHA_GAINS = PilotGains()
RANDOM_COURSE_GAINS = PilotGains(cruise_speed_mps=7.0)
TRACK_GAINS = PilotGains(cruise_speed_mps=10.0, approach_frac=0.6, lookahead_blend=0.3)


def gains_for_course(course) -> PilotGains:
    """The pilot's gains for an evaluation course: a family ("track_alpha", "random", "random_max")
    or an `envs.tracks.Track` (Track Alpha's gains when it is Track Alpha)."""
    from icarus_jax.envs.tracks import Track, is_track_alpha
    if isinstance(course, Track):
        return TRACK_ALPHA_GAINS if is_track_alpha(course) else TRACK_GAINS
    return RANDOM_COURSE_GAINS if course in ("random", "random_max") else TRACK_ALPHA_GAINS


def as_arrays(gains: PilotGains) -> PilotGains:
    """The gains as float32 arrays, so gains of any values share one compiled evaluator."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), gains)
