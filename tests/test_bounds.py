"""The lap-time bound against closed forms."""

import math

import pytest

from icarus_jax.envs.drone import DroneParams
from icarus_jax.eval.bounds import min_time_on_circle, track_alpha_lap_bound


def test_straight_line_limit_is_uniform_acceleration():
    # On a huge circle the centripetal part vanishes: t = sqrt(2 d / a).
    assert min_time_on_circle(10.0, 1e9, 2.0) == pytest.approx(math.sqrt(2 * 10.0 / 2.0), rel=1e-4)


def test_track_alpha_bound_between_top_speed_and_no_curvature():
    b = track_alpha_lap_bound(DroneParams())
    assert b["distance_m"] == pytest.approx(2 * math.pi * 8.0 * 0.95)
    assert b["a_max_mps2"] == pytest.approx(9.81 * math.sqrt(15.0))
    # never faster than flying at the circle's top speed all the way ...
    assert b["lap_bound_s"] > b["distance_m"] / b["v_max_mps"]
    # ... and slower than a straight-line sprint with the full acceleration
    assert b["lap_bound_s"] > math.sqrt(2 * b["distance_m"] / b["a_max_mps2"])
    # a weaker drone is slower
    assert track_alpha_lap_bound(DroneParams(thrust_to_weight=2.0))["lap_bound_s"] > b["lap_bound_s"]
