"""Each reward term against values worked by hand from the seed's formulas.

The numbers in comments are the hand calculation; the seed post's edge cases are here too:
proximity only on the approach side, nothing for crawling under `min_speed`, the crash after 8 of
10 gates (8.74) and the minimum penalty fraction.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icarus_jax.envs.rewards import (
    REWARD_TERMS, RewardParams, ScheduledParams, gate_passage_reward, gate_proximity_bonus,
    heading_alignment, progress_reward, progressive_speed_reward, scaled_crash_penalty,
    shape_reward, smoothness_penalty, velocity_alignment_reward)


def v(*xs) -> jnp.ndarray:
    """A float32 vector, or a scalar when given one number."""
    return jnp.asarray(xs[0] if len(xs) == 1 else xs, jnp.float32)


def approx(x, rel=1e-5, abs=1e-6):
    return pytest.approx(x, rel=rel, abs=abs)


# -- 1. gate passage -------------------------------------------------------------------------

def test_gate_passage_bonus_and_lap_bonus():
    assert float(gate_passage_reward(v(1.0), v(0.0), 10.0, 20.0)) == approx(10.0)
    assert float(gate_passage_reward(v(1.0), v(1.0), 10.0, 20.0)) == approx(30.0)  # last gate
    assert float(gate_passage_reward(v(0.0), v(1.0), 10.0, 20.0)) == approx(0.0)  # no passage


# -- 2. progress -----------------------------------------------------------------------------

def test_progress_is_reduction_of_distance():
    assert float(progress_reward(v(5.0), v(4.6), 1.0)) == approx(0.4, rel=1e-4)
    assert float(progress_reward(v(4.0), v(4.5), 1.0)) == approx(-0.5)  # moving away costs
    assert float(progress_reward(v(5.0), v(4.6), 2.5)) == approx(1.0, rel=1e-4)


# -- 3. gate proximity -----------------------------------------------------------------------

# A gate at (1, 2, 3) facing +y (yaw pi/2): its local x is world +y, local y (left) is world -x.
GATE, GATE_YAW = v(1.0, 2.0, 3.0), jnp.float32(math.pi / 2)


def _at_local(x: float, y: float, z: float) -> jnp.ndarray:
    return GATE + v(-y, x, z)


def test_proximity_gaussian_on_the_approach_side():
    # local (-2, 0.3, 0.4), gate 1.2 m: sigma 0.6, lateral^2 0.25,
    # exp(-0.25 / 0.72) = 0.706648, approach weight 1 - 2/5 = 0.6 -> 0.423989.
    got = gate_proximity_bonus(_at_local(-2.0, 0.3, 0.4), GATE, GATE_YAW, v(1.2), 1.0, 5.0)
    assert float(got) == approx(math.exp(-0.25 / 0.72) * 0.6, rel=1e-4)
    assert float(got) == approx(0.423989, rel=1e-4)
    # On the centre line 1 m out: no lateral falloff, weight 0.8; w_proximity scales it.
    got = gate_proximity_bonus(_at_local(-1.0, 0.0, 0.0), GATE, GATE_YAW, v(1.2), 2.0, 5.0)
    assert float(got) == approx(1.6, rel=1e-5)


def test_proximity_is_zero_past_the_gate_and_beyond_range():
    for x in (0.0, 0.5, 3.0, -5.5, -20.0):  # exit side (and the plane itself), or too far out
        got = gate_proximity_bonus(_at_local(x, 0.0, 0.0), GATE, GATE_YAW, v(1.2), 1.0, 5.0)
        assert float(got) == 0.0, x


def test_proximity_sigma_has_a_floor():
    # A 0.1 m gate would give sigma 0.05; the floor keeps it at 0.1:
    # exp(-0.01 / 0.02) * (1 - 1/5) = 0.485225.
    got = gate_proximity_bonus(_at_local(-1.0, 0.1, 0.0), GATE, GATE_YAW, v(0.1), 1.0, 5.0)
    assert float(got) == approx(math.exp(-0.5) * 0.8, rel=1e-5)


# -- 4. heading ------------------------------------------------------------------------------

def test_heading_alignment_is_cosine_to_the_gate():
    # Body x along world x, gate at (3, 4, 0): cos = 3/5.
    assert float(heading_alignment(v(1, 0, 0), v(0, 0, 0), v(3, 4, 0), 0.2)) == approx(0.12, rel=1e-4)
    assert float(heading_alignment(v(0, 1, 0), v(0, 0, 0), v(3, 4, 0), 1.0)) == approx(0.8, rel=1e-4)
    assert float(heading_alignment(v(-1, 0, 0), v(0, 0, 0), v(5, 0, 0), 1.0)) == approx(-1.0, rel=1e-4)


# -- 5. velocity alignment -------------------------------------------------------------------

def test_velocity_alignment_speed_weighted_cosine():
    # 3 m/s along x, gate direction (4, 3)/5: cos 0.8, speed weight 3/10 -> 0.5 * 0.8 * 0.3.
    got = velocity_alignment_reward(v(3, 0, 0), v(0, 0, 0), v(4, 3, 0), 0.5, 0.5, 10.0)
    assert float(got) == approx(0.12, rel=1e-4)
    # Speed weight saturates at speed_scale_max.
    got = velocity_alignment_reward(v(20, 0, 0), v(0, 0, 0), v(5, 0, 0), 0.5, 0.5, 10.0)
    assert float(got) == approx(0.5, rel=1e-5)


def test_velocity_alignment_pays_nothing_for_crawling_or_moving_away():
    # Under min_speed: zero even when perfectly aligned (the seed's anti-crawl rule).
    got = velocity_alignment_reward(v(0.4, 0, 0), v(0, 0, 0), v(5, 0, 0), 0.5, 0.5, 10.0)
    assert float(got) == 0.0
    # At exactly min_speed it pays: 0.5 * 1 * 0.05.
    got = velocity_alignment_reward(v(0.5, 0, 0), v(0, 0, 0), v(5, 0, 0), 0.5, 0.5, 10.0)
    assert float(got) == approx(0.025, rel=1e-5)
    # Away from the gate (cos < 0) or across it (cos = 0): zero, never negative.
    for vel in (v(-3, 0, 0), v(0, 3, 0)):
        assert float(velocity_alignment_reward(vel, v(0, 0, 0), v(5, 0, 0), 0.5, 0.5, 10.0)) == 0.0


# -- 6. progressive speed --------------------------------------------------------------------

def test_forward_speed_bonus_is_tanh_and_drift_is_quadratic():
    # Stage-1 numbers (w 0.5, target 7.5, drift 0.3, min 0.8); 5 m/s straight at the gate:
    # 0.5 * tanh(5 / 7.5) = 0.291390.
    args = (v(0, 0, 0), v(10, 0, 0), 0.5, 7.5, 0.3, 0.8)
    assert float(progressive_speed_reward(v(5, 0, 0), *args)) == approx(0.5 * math.tanh(5 / 7.5), rel=1e-5)
    # Add 2 m/s sideways: minus 0.3 * (2 / 7.5)^2 = 0.021333.
    got = progressive_speed_reward(v(5, 2, 0), *args)
    assert float(got) == approx(0.5 * math.tanh(5 / 7.5) - 0.3 * (2 / 7.5) ** 2, rel=1e-5)
    # Doubling the drift quadruples the penalty.
    p2 = float(progressive_speed_reward(v(0.0, 2, 0), *args))
    p4 = float(progressive_speed_reward(v(0.0, 4, 0), *args))
    assert p4 == approx(4 * p2, rel=1e-5) and p2 < 0


def test_no_forward_bonus_below_min_forward_speed_or_backwards():
    args = (v(0, 0, 0), v(10, 0, 0), 0.5, 7.5, 0.3, 0.8)
    assert float(progressive_speed_reward(v(0.5, 0, 0), *args)) == 0.0
    assert float(progressive_speed_reward(v(-3.0, 0, 0), *args)) == 0.0


# -- 7. smoothness ---------------------------------------------------------------------------

def test_smoothness_penalises_change_and_jerk():
    # a = (1, 0, 0, 0), prev (0.5, ...), prev_prev 0: change 0.25, jerk (1 - 1 + 0)^2 = 0.
    got = smoothness_penalty(v(1, 0, 0, 0), v(0.5, 0, 0, 0), v(0, 0, 0, 0), 0.5, 0.25)
    assert float(got) == approx(-0.125)
    # a = (1, -1, 0, 0), prev 0, prev_prev (1, 1, 0, 0): change 2, jerk 2^2 + 0^2 = 4.
    got = smoothness_penalty(v(1, -1, 0, 0), v(0, 0, 0, 0), v(1, 1, 0, 0), 0.5, 0.25)
    assert float(got) == approx(-(0.5 * 2 + 0.25 * 4))
    # A constant action costs nothing.
    assert float(smoothness_penalty(v(0.3, 0.3, 0.3, 0.3), v(0.3, 0.3, 0.3, 0.3),
                                    v(0.3, 0.3, 0.3, 0.3), 0.5, 0.25)) == 0.0


# -- 8. scaled crash penalty -----------------------------------------------------------------

def _crash(base, passed, total, speed, scale=0.3, discount=0.3, floor=0.2):
    return float(scaled_crash_penalty(base, jnp.int32(passed), jnp.int32(total), jnp.float32(speed),
                                      scale, discount, floor))


def test_crash_after_8_of_10_gates_is_the_seeds_example():
    # progress 0.8 -> discount 0.24; speed 5 -> 1 + 0.3 * 0.5 = 1.15; 10 * 0.76 * 1.15 = 8.74.
    assert _crash(10.0, 8, 10, 5.0) == approx(8.74, rel=1e-5)


def test_crash_penalty_speed_amplifier_and_its_cap():
    assert _crash(10.0, 0, 10, 0.0) == approx(10.0)  # at rest, no progress: the base
    assert _crash(10.0, 0, 3, 10.0) == approx(13.0)  # 1 + 0.3 * 1
    # speed_norm is capped at 2: 50 m/s hurts like 20 m/s: 1 + 0.3 * 2.
    assert _crash(10.0, 0, 3, 50.0) == approx(16.0)
    assert _crash(10.0, 0, 3, 20.0) == approx(16.0)


def test_crash_penalty_minimum_fraction_floor():
    # Full progress with a discount of 1 would forgive the crash entirely; the floor keeps 20%.
    assert _crash(10.0, 10, 10, 0.0, discount=1.0) == approx(2.0)
    # Just above the floor it is not applied: (1 - 0.7) * 1 = 0.3.
    assert _crash(10.0, 7, 10, 0.0, discount=1.0) == approx(3.0, rel=1e-5)


# -- the shaper ------------------------------------------------------------------------------

SCHED = ScheduledParams(
    gate_time_budget=jnp.float32(200.0), w_vel_align=jnp.float32(0.4),
    w_forward_speed=jnp.float32(0.25), target_speed=jnp.float32(5.0),
    w_lateral_drift=jnp.float32(0.15), min_forward_speed=jnp.float32(0.5))


# The seed's weights, spelled out so that tuning RewardParams' defaults does not move the hand values.
PARAMS = RewardParams(
    w_gate=10.0, lap_bonus=20.0, w_progress=1.0, w_proximity=1.0, approach_range=5.0,
    w_heading=0.2, min_speed=0.5, speed_scale_max=10.0, w_action_change=0.5, w_jerk=0.25,
    base_crash_penalty=10.0, crash_speed_scale=0.3, crash_progress_discount=0.3,
    min_penalty_fraction=0.2, stall_penalty=1.0)


def _shape(crashed=0.0, dt_s=0.02, params=PARAMS, **over):
    # Drone at (0, 0, 2) flying 3 m/s straight at a 1 m gate 4 m ahead, level, steady actions.
    kw = dict(passed=v(0.0), is_last=v(0.0), crashed=v(crashed), stalled=v(0.0), terminal=v(crashed),
              gates_passed_before=jnp.int32(1),
              n_gates=jnp.int32(3), prev_dist=v(4.1), dist=v(4.0), prev_drone_pos=v(-0.06, 0, 2),
              drone_pos=v(0, 0, 2), velocity=v(3, 0, 0), prev_body_x_world=v(1, 0, 0),
              body_x_world=v(1, 0, 0), gate_pos=v(4, 0, 2), gate_yaw=jnp.float32(0.0), gate_size=v(1.0),
              next_gate_pos=v(4, 0, 2), next_gate_yaw=jnp.float32(0.0), next_gate_size=v(1.0),
              action=jnp.zeros(4), prev_action=jnp.zeros(4), prev_prev_action=jnp.zeros(4))
    kw.update(over)
    return shape_reward(params, SCHED, dt_s=dt_s, **kw)


def test_shaper_returns_every_term_by_name_and_their_sum():
    total, terms = _shape()
    assert tuple(terms) == REWARD_TERMS and len(REWARD_TERMS) == 9  # the seed's eight and stall
    hand = {
        "gate_pass": 0.0,
        "progress": 0.1,  # 4.1 - 4.0
        "proximity": 0.02 * 1.0 * (1 - 4 / 5),  # on the centre line, 4 m out
        "heading": 0.02 * 0.2 * 1.0,
        "vel_align": 0.02 * 0.4 * 1.0 * 0.3,
        "speed": 0.02 * 0.25 * math.tanh(3 / 5),
        "smoothness": 0.0,
        "crash": 0.0,
        "stall": 0.0,
    }
    for name, want in hand.items():
        assert float(terms[name]) == approx(want, rel=1e-4), name
    assert float(total) == approx(sum(hand.values()), rel=1e-4)


def test_shaper_scales_dense_terms_by_control_period_only():
    _, at_50hz = _shape(dt_s=0.02, passed=v(1.0))
    _, at_25hz = _shape(dt_s=0.04, passed=v(1.0))
    for name in ("proximity", "heading", "vel_align", "speed"):
        assert float(at_25hz[name]) == approx(2 * float(at_50hz[name]), rel=1e-5), name
    for name in ("gate_pass", "progress"):  # per event / per metre: independent of the rate
        assert float(at_25hz[name]) == approx(float(at_50hz[name])), name
    assert float(at_50hz["gate_pass"]) == approx(10.0)


def test_a_crash_pays_only_the_crash_penalty():
    total, terms = _shape(crashed=1.0, passed=v(1.0))
    # 1 of 3 gates before the crash at 3 m/s: 10 * (1 - 0.3 / 3) * (1 + 0.3 * 0.3) = 9.81.
    want = 10 * (1 - 0.3 / 3) * (1 + 0.3 * 0.3)
    assert float(terms["crash"]) == approx(-want, rel=1e-5)
    assert float(total) == approx(-want, rel=1e-5)
    for name in REWARD_TERMS:
        if name != "crash":
            assert float(terms[name]) == 0.0, name


def test_an_expired_gate_budget_costs_a_zero_speed_crash():
    _, terms = _shape(stalled=v(1.0))
    # 1 of 3 gates passed, no speed amplification: 10 * (1 - 0.3 / 3) = 9.0, whatever the speed.
    assert float(terms["stall"]) == approx(-9.0, rel=1e-5)
    assert float(terms["crash"]) == 0.0
    _, early = _shape(stalled=v(1.0), gates_passed_before=jnp.int32(0))
    assert float(early["stall"]) == approx(-10.0, rel=1e-5)
    _, free = _shape(stalled=v(1.0), params=PARAMS.replace(stall_penalty=0.0))
    assert float(free["stall"]) == 0.0


def test_terms_vmap_over_a_batch():
    positions = jnp.stack([_at_local(x, 0.2, 0.0) for x in (-4.0, -1.0, 1.0)])
    batched = jax.jit(jax.vmap(gate_proximity_bonus, in_axes=(0, None, None, None, None, None)))(
        positions, GATE, GATE_YAW, v(1.2), 1.0, 5.0)
    single = [float(gate_proximity_bonus(p, GATE, GATE_YAW, v(1.2), 1.0, 5.0)) for p in positions]
    np.testing.assert_allclose(np.asarray(batched), single, rtol=1e-5)
    assert single[2] == 0.0 and single[1] > single[0] > 0.0


# -- the potential form of the proximity and heading bonuses ---------------------------------

POTENTIAL = PARAMS.replace(bonus_form="potential")


def _phi_by_hand(pos, body_x, gate, yaw, size, w_prox=1.0, approach=5.0, w_head=0.2):
    """The seed's proximity Gaussian and heading cosine at one state, written out in NumPy."""
    rel = np.asarray(pos, float) - np.asarray(gate, float)
    c, s = math.cos(yaw), math.sin(yaw)
    lx, ly, lz = c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]
    sigma = max(size / 2, 0.1)
    prox = w_prox * math.exp(-(ly ** 2 + lz ** 2) / (2 * sigma ** 2)) * (1 - abs(lx) / approach) if -approach <= lx < 0 else 0.0
    to_gate = -rel / np.linalg.norm(rel)
    return prox, w_head * float(np.dot(body_x, to_gate))


def _step_terms(params, p0, p1, x0, x1, gate, next_gate, terminal=0.0, crashed=0.0):
    (g_pos, g_yaw, g_size), (n_pos, n_yaw, n_size) = gate, next_gate
    _, terms = _shape(params=params, crashed=crashed, terminal=v(terminal), prev_drone_pos=v(*p0),
                      drone_pos=v(*p1), prev_body_x_world=v(*x0), body_x_world=v(*x1), gate_pos=v(*g_pos),
                      gate_yaw=jnp.float32(g_yaw), gate_size=v(g_size), next_gate_pos=v(*n_pos),
                      next_gate_yaw=jnp.float32(n_yaw), next_gate_size=v(n_size))
    return float(terms["proximity"]), float(terms["heading"])


def test_a_hovering_drone_earns_nothing_from_the_potential_bonuses():
    gate = ((4.0, 0.0, 2.0), 0.0, 1.0)
    here, facing = (2.0, 0.3, 2.0), (1.0, 0.0, 0.0)
    prox, head = _step_terms(POTENTIAL, here, here, facing, facing, gate, gate)
    assert prox == 0.0 and head == 0.0
    # The seed's rate form pays the same hover at every step: 0.02 s x exp(-0.09 / 0.5) x (1 - 2/5).
    prox_rate, head_rate = _step_terms(PARAMS, here, here, facing, facing, gate, gate)
    assert prox_rate == approx(0.02 * math.exp(-0.18) * 0.6, rel=1e-5)
    assert head_rate > 0.0


def test_potential_bonuses_sum_to_phi_end_minus_phi_start_over_an_episode():
    # Gate A at x = 4 facing +x, gate B 5 m on and 1 m to the left, facing along that leg. The
    # drone flies in 0.25 m steps along y = 0.2 through A, turning its nose toward B after it.
    gate_a = ((4.0, 0.0, 2.0), 0.0, 1.0)
    yaw_b = math.atan2(1.0, 5.0)
    gate_b = ((9.0, 1.0, 2.0), yaw_b, 1.2)
    xs = np.arange(0.5, 8.01, 0.25)
    path = [(x, 0.2 + 0.15 * max(0.0, x - 4.0), 2.0) for x in xs]
    noses = [(math.cos(0.1 * max(0.0, x - 4.0)), math.sin(0.1 * max(0.0, x - 4.0)), 0.0) for x in xs]
    total_prox = total_head = 0.0
    for i in range(len(path) - 1):
        before = gate_a if path[i][0] < 4.0 else gate_b  # next gate at the start of the step ...
        after = gate_a if path[i + 1][0] < 4.0 else gate_b  # ... and after it (A passed at x = 4)
        prox, head = _step_terms(POTENTIAL, path[i], path[i + 1], noses[i], noses[i + 1], before, after)
        total_prox, total_head = total_prox + prox, total_head + head
    start = _phi_by_hand(path[0], noses[0], *gate_a)
    end = _phi_by_hand(path[-1], noses[-1], *gate_b)
    assert start[0] > 0.2 and end[0] > 0.5  # neither potential is near zero
    assert total_prox == approx(end[0] - start[0], rel=1e-4, abs=1e-5)
    assert total_head == approx(end[1] - start[1], rel=1e-4, abs=1e-5)
    # Ending the same flight with a terminal step (a crash, a lap, a budget expiry): Phi(end) = 0.
    prox, head = _step_terms(POTENTIAL, path[-2], path[-1], noses[-2], noses[-1], gate_b, gate_b, terminal=1.0)
    last = _phi_by_hand(path[-2], noses[-2], *gate_b)
    assert prox == approx(-last[0], rel=1e-5) and head == approx(-last[1], rel=1e-5)


def test_a_crash_under_the_potential_form_gives_the_potential_back():
    gate = ((4.0, 0.0, 2.0), 0.0, 1.0)
    p0, p1, nose = (3.0, 0.1, 2.0), (3.1, 0.1, 2.0), (1.0, 0.0, 0.0)
    prox, head = _step_terms(POTENTIAL, p0, p1, nose, nose, gate, gate, terminal=1.0, crashed=1.0)
    phi = _phi_by_hand(p0, nose, *gate)
    assert prox == approx(-phi[0], rel=1e-5) and head == approx(-phi[1], rel=1e-5)
    # The rate form keeps the seed's rule: after a crash only the penalty counts.
    prox_rate, head_rate = _step_terms(PARAMS, p0, p1, nose, nose, gate, gate, terminal=1.0, crashed=1.0)
    assert prox_rate == 0.0 and head_rate == 0.0
