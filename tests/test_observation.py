"""The 73-dim observation: its documented table, hand-built states, and bounds over rollouts."""

from __future__ import annotations

import math
import re

import jax.numpy as jnp
import numpy as np
import pytest

from icarus_jax.envs import observation
from icarus_jax.envs.course import Course
from icarus_jax.envs.drone import MAX_GATES
from icarus_jax.envs.observation import OBS_LAYOUT, OBS_SIZE, observe


def _table_rows() -> list[tuple[int, int, str, str]]:
    """(start, stop, content, frame) of each row of the module docstring's table."""
    rows = []
    for line in observation.__doc__.splitlines():
        m = re.match(r"\|\s*(\d+)(?:-(\d+))?\s*\|([^|]*)\|([^|]*)\|", line)
        if m:
            lo = int(m.group(1))
            hi = int(m.group(2)) if m.group(2) else lo
            rows.append((lo, hi + 1, m.group(3).strip(), m.group(4).strip()))
    return rows


# What each layout name's row must say (a word of its content, and its frame).
EXPECTED_ROWS = {
    "position": ("position relative to the course start", "world"),
    "velocity_body": ("velocity", "B"),
    "euler": ("roll, pitch, yaw", "-"),
    "body_rate": ("body rates", "B"),
    "gate1_rel": ("next gate (1) centre", "B"),
    "gate1_normal": ("gate 1 normal", "B"),
    "gate2_rel": ("gate 2 centre", "B"),
    "gate2_normal": ("gate 2 normal", "B"),
    "gate3_rel": ("gate 3 centre", "B"),
    "gate3_normal": ("gate 3 normal", "B"),
    "gate_size": ("aperture", "-"),
    "gate_rel_yaw": ("gate yaw minus drone yaw", "-"),
    "gate_dist": ("distance", "-"),
    "gate_valid": ("valid", "-"),
    "prev_raw_action": ("raw", "-"),
    "gravity_body": ("gravity", "B"),
    "velocity_world": ("velocity", "world"),
    "gate1_local_pos": ("position in gate 1", "gate1"),
    "gate1_local_vel": ("velocity in gate 1", "gate1"),
    "motor_thrust": ("motor thrust", "-"),
    "progress": ("fraction of the course's gates passed", "-"),
    "gates_remaining": ("gates remaining", "-"),
    "gate_timer": ("gate time budget left", "-"),
    "episode_timer": ("episode steps", "-"),
    "altitude": ("altitude", "world"),
    "prev_applied_action": ("applied", "-"),
    "speed": ("speed", "-"),
    "last_gate": ("last one", "-"),
}


def test_layout_covers_0_to_72_contiguously():
    spans = sorted(OBS_LAYOUT.values())
    assert spans[0][0] == 0 and spans[-1][1] == OBS_SIZE == 73
    for (_, stop), (start, _) in zip(spans, spans[1:]):
        assert stop == start  # no gap, no overlap
    assert sum(b - a for a, b in spans) == 73


def test_docstring_table_matches_layout():
    rows = _table_rows()
    assert [(a, b) for a, b, _, _ in rows] == sorted(OBS_LAYOUT.values())
    by_span = {(a, b): (content, frame) for a, b, content, frame in rows}
    assert set(EXPECTED_ROWS) == set(OBS_LAYOUT)
    for name, (words, frame) in EXPECTED_ROWS.items():
        content, row_frame = by_span[OBS_LAYOUT[name]]
        assert words in content, (name, content)
        assert row_frame == frame, (name, row_frame)


# -- hand-built states -----------------------------------------------------------------------

def _course() -> Course:
    """Three gates: (5, 0, 2) facing +x, 1.0 m; (10, 2, 2.5) yaw 0.3, 1.2 m; (15, 0, 2), 0.8 m."""
    pos = np.zeros((MAX_GATES, 3), np.float32)
    pos[3:, 2] = -10.0
    pos[:3] = [[5.0, 0.0, 2.0], [10.0, 2.0, 2.5], [15.0, 0.0, 2.0]]
    yaw = np.zeros(MAX_GATES, np.float32)
    yaw[1] = 0.3
    size = np.ones(MAX_GATES, np.float32)
    size[1:3] = [1.2, 0.8]
    return Course(pos=jnp.asarray(pos), yaw=jnp.asarray(yaw), size=jnp.asarray(size),
                  n_gates=jnp.int32(3), start_pos=jnp.asarray([0.0, 0.0, 2.0]),
                  start_yaw=jnp.float32(0.0), bounds_lo=jnp.full(3, -50.0), bounds_hi=jnp.full(3, 50.0))


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(roll: float) -> np.ndarray:
    c, s = math.cos(roll), math.sin(roll)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _obs(pos, vel, rot, next_gate=0, rate=(0.0, 0.0, 0.0), thrust_frac=0.25, steps_since_gate=50,
         budget=200.0, steps=100, raw=(0.1, -0.2, 0.3, -0.4), applied=(0.5, 0.6, -0.7, 0.8)):
    obs = observe(pos=jnp.asarray(pos, jnp.float32), vel=jnp.asarray(vel, jnp.float32),
                  rot=jnp.asarray(rot, jnp.float32), body_rate=jnp.asarray(rate, jnp.float32),
                  course=_course(), next_gate=jnp.int32(next_gate),
                  prev_raw_action=jnp.asarray(raw, jnp.float32),
                  prev_applied_action=jnp.asarray(applied, jnp.float32),
                  motor_thrust_frac=jnp.full(4, thrust_frac, jnp.float32),
                  steps_since_gate=jnp.int32(steps_since_gate), gate_time_budget=jnp.float32(budget),
                  steps=jnp.int32(steps))
    assert obs.shape == (OBS_SIZE,)
    o = np.asarray(obs)
    return {name: o[a:b] for name, (a, b) in OBS_LAYOUT.items()}


def _close(got, want, atol=1e-5):
    np.testing.assert_allclose(got, want, atol=atol)


def test_at_the_start_facing_gate_1():
    o = _obs(pos=(0.0, 0.0, 2.0), vel=(2.0, 0.0, 0.0), rot=np.eye(3), rate=(1.0, -2.0, 0.5))
    _close(o["position"], [0, 0, 0])
    _close(o["velocity_body"], [0.2, 0, 0])
    _close(o["euler"], [0, 0, 0])
    _close(o["body_rate"], [0.1, -0.2, 0.05])
    _close(o["gate1_rel"], [0.5, 0, 0])  # 5 m straight ahead, /10
    _close(o["gate1_normal"], [1, 0, 0])
    _close(o["gate2_rel"], [1.0, 0.2, 0.05])
    _close(o["gate2_normal"], [math.cos(0.3), math.sin(0.3), 0])
    _close(o["gate3_rel"], [1.5, 0, 0])
    _close(o["gate_size"], [1.0, 1.2, 0.8])
    _close(o["gate_rel_yaw"], [0.0, 0.3 / math.pi, 0.0])
    _close(o["gate_dist"], [0.5, math.sqrt(100 + 4 + 0.25) / 10, 1.5])
    _close(o["gate_valid"], [1, 1, 1])
    _close(o["prev_raw_action"], [0.1, -0.2, 0.3, -0.4])
    _close(o["gravity_body"], [0, 0, -1])
    _close(o["velocity_world"], [0.2, 0, 0])
    _close(o["gate1_local_pos"], [-1.0, 0, 0])  # 5 m before gate 1, /5
    _close(o["gate1_local_vel"], [0.2, 0, 0])
    _close(o["motor_thrust"], [-0.5] * 4)  # a quarter of max thrust on -1..1
    _close(o["progress"], [0.0])
    _close(o["gates_remaining"], [0.3])
    _close(o["gate_timer"], [0.5])  # 150 of a 200-step budget left, /300
    _close(o["episode_timer"], [0.1])  # 100 steps, /1000
    _close(o["altitude"], [0.4])
    _close(o["prev_applied_action"], [0.5, 0.6, -0.7, 0.8])
    _close(o["speed"], [0.2])
    _close(o["last_gate"], [0.0])


def test_gate_quantities_are_in_the_body_frame():
    # Yawed 90 degrees left, 5 m south of gate 1: the gate is straight ahead in the body frame
    # and its normal (world +x) points to the body's right (-y).
    o = _obs(pos=(5.0, -5.0, 2.0), vel=(0.0, 3.0, 0.0), rot=_rot_z(math.pi / 2))
    _close(o["gate1_rel"], [0.5, 0, 0])
    _close(o["gate1_normal"], [0, -1, 0])
    _close(o["velocity_body"], [0.3, 0, 0])
    _close(o["velocity_world"], [0, 0.3, 0])
    _close(o["euler"], [0, 0, 0.5])
    _close(o["gate_rel_yaw"][0], -0.5)
    # In gate 1's own frame the drone is 5 m to its right (-y), flying left across it.
    _close(o["gate1_local_pos"], [0, -1.0, 0])
    _close(o["gate1_local_vel"], [0, 0.3, 0])
    # Gate 1 off to the left of a drone facing +x: positive body y.
    o = _obs(pos=(5.0, -5.0, 2.0), vel=(0.0, 0.0, 0.0), rot=np.eye(3))
    _close(o["gate1_rel"], [0, 0.5, 0])


def test_rolled_drone_sees_gravity_sideways():
    # Rolled +90 degrees about its forward axis: its left side (+y) points up, gravity along -y.
    o = _obs(pos=(0.0, 0.0, 2.0), vel=(0.0, 0.0, 0.0), rot=_rot_x(math.pi / 2))
    _close(o["gravity_body"], [0, -1, 0])
    _close(o["euler"], [0.5, 0, 0])
    _close(o["gate1_rel"], [0.5, 0, 0])  # still straight ahead along the body x axis


def test_gates_past_the_course_end_read_zero_with_valid_flag_0():
    o = _obs(pos=(12.0, 0.0, 2.0), vel=(1.0, 0.0, 0.0), rot=np.eye(3), next_gate=2)
    _close(o["gate_valid"], [1, 0, 0])
    _close(o["gate1_rel"], [0.3, 0, 0])  # gate 3 (index 2) is the next one, 3 m ahead
    for name in ("gate2_rel", "gate2_normal", "gate3_rel", "gate3_normal"):
        _close(o[name], [0, 0, 0])
    _close(o["gate_size"], [0.8, 0, 0])
    _close(o["gate_dist"], [0.3, 0, 0])
    _close(o["progress"], [2 / 3])
    _close(o["gates_remaining"], [0.1])
    _close(o["last_gate"], [1.0])


# -- over rollouts ---------------------------------------------------------------------------

def test_random_rollouts_stay_finite_and_mostly_within_5(random_rollout_256):
    r = random_rollout_256
    n = r["n_envs"] * r["n_steps"]
    assert np.all(r["obs_finite"] == n)
    within = r["obs_within_5"] / n
    names = {i: name for name, (a, b) in OBS_LAYOUT.items() for i in range(a, b)}
    bad = {names[i]: float(within[i]) for i in range(OBS_SIZE) if within[i] < 0.95}
    assert not bad, bad


def test_training_and_evaluation_observe_the_same_state_alike(env, scripted):
    # The training env (1000-step episodes, scheduled budgets) and the Track Alpha harness's env
    # (2000 steps, a fixed 300-step budget) must turn one state into one observation: the timers
    # use fixed scales, not each env's own limits.
    import jax
    from icarus_jax.eval.harness import make_eval_env

    eval_env = make_eval_env()
    assert eval_env.max_episode_steps != env.max_episode_steps
    first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)  # noqa: E731
    data, race = first(scripted["final"].pipeline_state), first(scripted["final"].info["race"])
    race = race.replace(steps=jnp.int32(137), steps_since_gate=jnp.int32(41))
    budget = jnp.float32(180.0)
    got_train = np.asarray(env._observe(data, race, budget))
    got_eval = np.asarray(eval_env._observe(data, race, budget))
    np.testing.assert_array_equal(got_train, got_eval)
    a, _ = OBS_LAYOUT["gate_timer"]
    assert got_train[a] == pytest.approx((180 - 41) / 300)
    a, _ = OBS_LAYOUT["episode_timer"]
    assert got_train[a] == pytest.approx(137 / 1000)
