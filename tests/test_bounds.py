"""The lap-time bounds against closed forms, Track Alpha's circle figure, and a replay of the
solver's own thrust through an independent point-mass integration."""

import math

import numpy as np
import pytest

from icarus_jax.envs.drone import GRAVITY_MPS2, DroneParams
from icarus_jax.envs.tracks import load_track, parse_track
from icarus_jax.eval.bounds import min_time_on_circle, min_time_through, race_bound, track_alpha_lap_bound

LINE = np.array([[5.0, 0.0, 2.0], [10.0, 0.0, 2.0], [15.0, 0.0, 2.0]])  # gates on +x, from (0, 0, 2)
START = np.array([0.0, 0.0, 2.0])


def test_circle_limit_is_uniform_acceleration():
    # On a huge circle the centripetal part vanishes: t = sqrt(2 d / a).
    assert min_time_on_circle(10.0, 1e9, 2.0) == pytest.approx(math.sqrt(2 * 10.0 / 2.0), rel=1e-4)


def test_track_alpha_circle_bound_between_top_speed_and_no_curvature():
    b = track_alpha_lap_bound(DroneParams())
    assert b["distance_m"] == pytest.approx(2 * math.pi * 8.0 * 0.95)
    assert b["a_max_mps2"] == pytest.approx(9.81 * math.sqrt(15.0))
    assert b["lap_bound_s"] == pytest.approx(2.98, abs=0.005)
    # never faster than flying at the circle's top speed all the way ...
    assert b["lap_bound_s"] > b["distance_m"] / b["v_max_mps"]
    # ... and slower than a straight-line sprint with the full acceleration
    assert b["lap_bound_s"] > math.sqrt(2 * b["distance_m"] / b["a_max_mps2"])
    # a weaker drone is slower
    assert track_alpha_lap_bound(DroneParams(thrust_to_weight=2.0))["lap_bound_s"] > b["lap_bound_s"]


def test_straight_line_from_rest_flying_through_is_full_acceleration():
    # No gravity: bang-bang from rest, t = sqrt(2 d / a) at every gate on the way.
    a = 10.0
    res = min_time_through(START, LINE, a, gravity_mps2=0.0)
    assert res.time_s == pytest.approx(math.sqrt(2 * 15.0 / a), rel=1e-4)
    np.testing.assert_allclose(res.gate_times_s, np.sqrt(2 * LINE[:, 0] / a), rtol=1e-3)
    # With gravity the thrust also holds the altitude: the horizontal limit is g sqrt(TW^2 - 1).
    params = DroneParams()
    res = min_time_through(START, LINE, params.thrust_to_weight * GRAVITY_MPS2)
    assert res.time_s == pytest.approx(math.sqrt(2 * 15.0 / params.max_accel_mps2), rel=1e-4)


def test_out_and_back_passes_the_far_gate_at_the_stop_to_stop_time():
    # Start at rest, through a gate d away, back through one at the start. The fastest way stops
    # at the far gate (accelerate, brake: t = 2 sqrt(d / a)) and then falls back: sqrt(2 d / a).
    a, d = 10.0, 8.0
    gates = np.array([[d, 0.0, 2.0], [0.0, 0.0, 2.0]])
    res = min_time_through(START, gates, a, gravity_mps2=0.0)
    assert res.gate_times_s[0] == pytest.approx(2 * math.sqrt(d / a), rel=2e-3)
    assert res.time_s == pytest.approx((2 + math.sqrt(2)) * math.sqrt(d / a), rel=1e-3)


def _replay(start, thrust, time_s, gate_times_s):
    """Integrate x'' = f - g z exactly over the equal pieces; positions at the gate times."""
    h = time_s / len(thrust)
    accel = thrust - np.array([0.0, 0.0, GRAVITY_MPS2])
    pos, vel = np.array(start, float), np.zeros(3)
    knots = [(pos, vel)]
    for a in accel:
        pos, vel = pos + vel * h + 0.5 * a * h * h, vel + a * h
        knots.append((pos, vel))
    out = []
    for t in gate_times_s:
        k = min(int(t // h), len(accel) - 1)
        (p, v), dt = knots[k], t - k * h
        out.append(p + v * dt + 0.5 * accel[k] * dt * dt)
    return np.array(out)


def test_the_solver_thrust_flies_figure8_within_the_limit():
    track = load_track("figure8")
    pos, _, _ = track.race_gates()
    thrust = DroneParams().thrust_to_weight * GRAVITY_MPS2
    res = min_time_through(np.array(track.start_pos), pos, thrust)
    assert np.linalg.norm(res.thrust_mps2, axis=1).max() <= thrust * (1 + 1e-9)
    reached = _replay(track.start_pos, res.thrust_mps2, res.time_s, res.gate_times_s)
    np.testing.assert_allclose(reached, pos, atol=1e-3)
    assert np.all(np.diff(res.gate_times_s) > 0)


def test_track_alpha_bound_agrees_with_the_circle():
    track = load_track("track_alpha")
    centre = race_bound(track)
    circle = track_alpha_lap_bound()["lap_bound_s"]
    # Free to leave the circle between the gate centres, the point mass is a little faster.
    assert circle * 0.99 < centre["race_s"] < circle
    assert centre["lap_s"] == [pytest.approx(centre["race_s"])]
    # Anywhere in the apertures (0.48 m each way from the centre) is faster still.
    aperture = race_bound(track, through="aperture")["race_s"]
    assert 0.9 * centre["race_s"] < aperture < centre["race_s"]


def test_bound_falls_as_the_drone_gets_stronger():
    track = load_track("split_s")
    times = [race_bound(track, DroneParams(thrust_to_weight=tw))["race_s"] for tw in (2.0, 3.0, 4.0, 6.0)]
    assert all(a > b for a, b in zip(times, times[1:])), times


def test_multi_lap_race():
    triangle = {"name": "triangle", "start": {"pos": [2.0, -4.0, 2.0], "yaw_deg": 60.0},
                "gates": [{"pos": [4.0, 0.0, 2.0], "yaw_deg": 90.0, "size_m": 1.2},
                          {"pos": [-2.0, 3.5, 2.0], "yaw_deg": 210.0, "size_m": 1.2},
                          {"pos": [-2.0, -3.5, 2.0], "yaw_deg": -30.0, "size_m": 1.2}]}
    one = race_bound(parse_track(triangle))
    two = race_bound(parse_track({**triangle, "laps": 2}))
    three = race_bound(parse_track({**triangle, "laps": 3}))
    assert len(three["gate_times_s"]) == 9 and len(three["lap_s"]) == 3
    assert sum(three["lap_s"]) == pytest.approx(three["race_s"])
    np.testing.assert_allclose(np.cumsum(three["lap_s"]), np.array(three["gate_times_s"])[2::3])
    # The first k laps of a longer race are a k-lap race that must also set up the next lap:
    # never faster than the k-lap race itself.
    assert three["lap_s"][0] >= one["race_s"] * (1 - 1e-4)
    assert three["gate_times_s"][5] >= two["race_s"] * (1 - 1e-4)
    assert two["race_s"] > one["race_s"] + min(three["lap_s"]) * 0.5


def test_thrust_margin_reads_the_thrust_a_flight_needed():
    """bench.thrust_margin against hand-worked flights: a hover needs 1/TW of the most thrust; a
    level circle at speed v needs sqrt((v^2/R)^2 + g^2 + (drag/m)^2), the drag along the path."""
    from bench.thrust_margin import circle_speed, thrust_use

    p, dt, n = DroneParams(), 0.02, 200
    level = np.tile([1.0, 0.0, 0.0, 0.0], (n + 1, 1))
    hover = thrust_use(np.zeros((n + 1, 3)), level, n, dt)
    assert np.allclose(hover["use"], 1.0 / p.thrust_to_weight) and np.allclose(hover["speed"], 0.0)
    assert np.allclose(hover["tilt"], 0.0)

    r, v = 8.0, 12.0
    phase = v / r * dt * np.arange(n + 1)
    circle = np.stack([r * np.cos(phase), r * np.sin(phase), np.full(n + 1, 2.5)], axis=1)
    tilt = np.radians(50.0)  # about the body x axis: the body z axis 50 degrees from vertical
    tilted = np.tile([np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0], (n + 1, 1))
    flown = thrust_use(circle, tilted, n, dt)
    drag = (p.drag_linear_nspm + p.drag_quadratic_ns2pm2 * v) * v / p.mass_kg
    want = np.sqrt((v * v / r) ** 2 + GRAVITY_MPS2**2 + drag**2) / (p.thrust_to_weight * GRAVITY_MPS2)
    # Finite differences of a sampled circle: the chord speed and curvature, to 1e-3 here.
    assert np.allclose(flown["use"], want, rtol=1e-3)
    assert np.allclose(flown["speed"], v, rtol=1e-3)
    assert np.allclose(flown["tilt"], 50.0)
    # Full thrust holds the circle at sqrt(a_max R), a_max = g sqrt(TW^2 - 1): the bound's v_max.
    assert circle_speed(1.0) == pytest.approx(track_alpha_lap_bound()["v_max_mps"], rel=1e-9)
    assert circle_speed(1.0 / p.thrust_to_weight) == 0.0  # hover thrust turns nothing


def test_thrust_margin_offsets_only_the_collective_action():
    import jax.numpy as jnp

    from bench.thrust_margin import CollectiveOffset

    def policy(params, obs):
        return jnp.asarray([0.5, -0.2, 0.3, 0.95]) * params

    raised = CollectiveOffset(policy, 0.3)
    assert np.allclose(raised(1.0, None), [0.8, -0.2, 0.3, 0.95])
    assert np.allclose(CollectiveOffset(policy, 0.7)(1.0, None), [1.0, -0.2, 0.3, 0.95])  # clipped
    assert raised == CollectiveOffset(policy, 0.3) and hash(raised) == hash(CollectiveOffset(policy, 0.3))
