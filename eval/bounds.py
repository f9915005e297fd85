"""The physical lap-time bound for Track Alpha from the drone's own limits.

A point mass starting at rest that must stay on the 8 m circle, with total acceleration at most
the drone's largest horizontal acceleration at constant altitude, a_max = g sqrt(TW^2 - 1)
(drag ignored, so the bound is optimistic). Its fastest run spends the acceleration budget left
after the centripetal part on speeding up: dv/dt = sqrt(a_max^2 - (v^2 / R)^2), approaching
v_max = sqrt(a_max R). The lap ends at the last gate: the start sits half a gate gap before
gate 0, so the distance is (1 - 1/(2 n)) of the circumference.
"""

from __future__ import annotations

import math

from icarus_jax.envs.course import TRACK_ALPHA_N_GATES, TRACK_ALPHA_RADIUS_M
from icarus_jax.envs.drone import DroneParams


def min_time_on_circle(distance_m: float, radius_m: float, a_max: float, dt: float = 1e-4) -> float:
    """Fastest time to cover `distance_m` along a circle from rest with |a| <= a_max."""
    s = v = t = 0.0
    while s < distance_m:
        a_t = math.sqrt(max(a_max**2 - (v * v / radius_m) ** 2, 0.0))
        v_new = min(v + a_t * dt, math.sqrt(a_max * radius_m))
        step = 0.5 * (v + v_new) * dt
        if s + step >= distance_m:  # interpolate the last step
            return t + dt * (distance_m - s) / step
        s, v, t = s + step, v_new, t + dt
    return t


def track_alpha_lap_bound(params: DroneParams = DroneParams()) -> dict:
    n, r = TRACK_ALPHA_N_GATES, TRACK_ALPHA_RADIUS_M
    distance = 2 * math.pi * r * (1 - 1 / (2 * n))
    a_max = params.max_accel_mps2
    return {"distance_m": distance, "a_max_mps2": a_max, "v_max_mps": math.sqrt(a_max * r),
            "lap_bound_s": min_time_on_circle(distance, r, a_max)}
