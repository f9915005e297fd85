"""icarus_obs.py: the icarus_jax policy's observation builder and action smoothing in NumPy alone.

Written by `python -m icarus_jax.export` with the constants of the policy's training code filled
in; needs only NumPy (no JAX, nothing of icarus_jax). An onboard loop at CONTROL_RATE_HZ:

    episode = Episode()                        # at take-off: timers and previous actions zero
    while flying:
        obs = observe(pos=p, vel=v, rot=quat_to_rot(q_wxyz), body_rate=gyro,
                      motor_thrust_frac=motor_n / MAX_MOTOR_THRUST_N, gate_pos=gates_xyz,
                      gate_yaw=gates_yaw, gate_size=gates_size, n_gates=len(gates_yaw),
                      start_pos=start_xyz, **episode.inputs())  # (73,) float32
        raw = icarus_policy(obs)               # ONNX or C: 4 values in [-1, 1]
        applied = episode.smooth(raw)          # EMA; send `applied` to the drone
        ... one control period later ...
        episode.advance(passed_gate)           # whether the drone went through the next gate

Frames: world is z up; the body frame is x forward, y left, z up. `vel` is the world-frame
velocity (m/s), `body_rate` the body-frame angular rate (rad/s, a gyro), `rot` the body-to-world
rotation matrix. A gate's yaw is its direction of travel (its normal) about world z.
"""

import numpy as np

# --- constants: begin ---
# In the checkout this block reads the live values; the export writes them in as literals.
from icarus_jax.export.interface import reference_constants as _constants  # noqa: E402

globals().update(_constants())
del _constants
# --- constants: end ---


def quat_to_rot(quat_wxyz) -> np.ndarray:
    """Body-to-world rotation matrix (3, 3) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def euler_from_rot(rot) -> np.ndarray:
    """Roll, pitch, yaw (rad), ZYX convention, of a body-to-world rotation matrix."""
    r = np.asarray(rot, np.float64)
    return np.array([np.arctan2(r[2, 1], r[2, 2]), np.arcsin(np.clip(-r[2, 0], -1.0, 1.0)),
                     np.arctan2(r[1, 0], r[0, 0])])


def _wrap(angle):
    return np.arctan2(np.sin(angle), np.cos(angle))


def _to_gate_axes(vec, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * vec[0] + s * vec[1], -s * vec[0] + c * vec[1], vec[2]])


def observe(*, pos, vel, rot, body_rate, gate_pos, gate_yaw, gate_size, n_gates, start_pos,
            next_gate, prev_raw_action, prev_applied_action, motor_thrust_frac, steps_since_gate,
            steps, gate_time_budget=None) -> np.ndarray:
    """The 73-value observation (float32) of one drone.

    gate_pos (G, 3) m, gate_yaw (G,) rad, gate_size (G,) m (aperture side): the course's gates in
    order, G >= n_gates; start_pos (3,) where the course starts; next_gate: gates passed so far;
    motor_thrust_frac (4,): each motor's thrust / MAX_MOTOR_THRUST_N (0..1); steps and
    steps_since_gate: control steps of the episode and since the last gate (or the start);
    gate_time_budget: steps allowed between gates (default GATE_TIME_BUDGET_STEPS).
    """
    f = lambda v: np.asarray(v, np.float64)  # noqa: E731
    pos, vel, rot, body_rate, start_pos = f(pos), f(vel), f(rot), f(body_rate), f(start_pos)
    gate_pos, gate_yaw, gate_size = f(gate_pos).reshape(-1, 3), f(gate_yaw).reshape(-1), f(gate_size).reshape(-1)
    n_gates, next_gate = int(n_gates), int(next_gate)
    budget = GATE_TIME_BUDGET_STEPS if gate_time_budget is None else float(gate_time_budget)
    euler = euler_from_rot(rot)
    rel, normal, size, rel_yaw, dist, valid = (np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3),
                                               np.zeros(3), np.zeros(3), np.zeros(3))
    for k in range(3):
        g = next_gate + k
        if g >= n_gates:
            continue  # past the course's end: zeros, valid flag 0
        valid[k] = 1.0
        rel_world = gate_pos[g] - pos
        rel[k] = rot.T @ rel_world
        normal[k] = rot.T @ np.array([np.cos(gate_yaw[g]), np.sin(gate_yaw[g]), 0.0])
        size[k] = gate_size[g]
        rel_yaw[k] = _wrap(gate_yaw[g] - euler[2])
        dist[k] = np.linalg.norm(rel_world)
    if next_gate < n_gates:
        local_pos = _to_gate_axes(pos - gate_pos[next_gate], gate_yaw[next_gate])
        local_vel = _to_gate_axes(vel, gate_yaw[next_gate])
    else:
        local_pos = local_vel = np.zeros(3)
    gate_block = np.concatenate([rel / POS_SCALE_M, normal], axis=1).reshape(-1)
    n = float(n_gates)
    obs = np.concatenate([
        (pos - start_pos) / POS_SCALE_M,
        rot.T @ vel / VEL_SCALE_MPS,
        euler / np.pi,
        body_rate / RATE_SCALE_RADPS,
        gate_block,
        size,
        rel_yaw / np.pi,
        dist / POS_SCALE_M,
        valid,
        f(prev_raw_action),
        rot.T @ np.array([0.0, 0.0, -1.0]),
        vel / VEL_SCALE_MPS,
        local_pos / LOCAL_POS_SCALE_M,
        local_vel / VEL_SCALE_MPS,
        f(motor_thrust_frac) * 2.0 - 1.0,
        [next_gate / n, (n - next_gate) / MAX_GATES,
         (budget - float(steps_since_gate)) / GATE_TIMER_SCALE_STEPS,
         float(steps) / EPISODE_TIMER_SCALE_STEPS, pos[2] / ALT_SCALE_M],
        f(prev_applied_action),
        [np.linalg.norm(vel) / VEL_SCALE_MPS, float(next_gate == n_gates - 1)],
    ])
    assert obs.shape == (OBS_SIZE,)
    return np.clip(obs, -OBS_CLIP, OBS_CLIP).astype(np.float32)


def ema(raw, prev_applied, first_step: bool, alpha: float = None):
    """(raw, applied): the raw action clipped to [-1, 1] (NaN -> 0) and its EMA-smoothed value;
    the first action of an episode passes through unsmoothed."""
    alpha = EMA_ALPHA if alpha is None else float(alpha)
    raw = np.clip(np.nan_to_num(np.asarray(raw, np.float64), nan=0.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
    applied = raw if first_step else alpha * raw + (1.0 - alpha) * np.asarray(prev_applied, np.float64)
    return raw.astype(np.float32), applied.astype(np.float32)


def thrust_from_action(value, hover_n: float, max_n: float):
    """Piecewise-linear thrust map: -1 -> 0 N, 0 -> hover_n, +1 -> max_n."""
    a = np.clip(np.asarray(value, np.float64), -1.0, 1.0)
    return np.where(a >= 0, hover_n + a * (max_n - hover_n), hover_n * (1.0 + a))


def ctbr_command(applied):
    """(collective thrust N, body-rate command (3,) rad/s) of a smoothed action in "ctbr" mode."""
    a = np.clip(np.asarray(applied, np.float64), -1.0, 1.0)
    thrust = thrust_from_action(a[0], 4 * HOVER_MOTOR_THRUST_N, 4 * MAX_MOTOR_THRUST_N)
    return float(thrust), a[1:] * np.asarray(MAX_BODY_RATE_RADPS)


def motor_command(applied):
    """Motor thrusts (4,) N of a smoothed action in "motors" mode (FL, BL, BR, FR)."""
    return thrust_from_action(applied, HOVER_MOTOR_THRUST_N, MAX_MOTOR_THRUST_N)


class Episode:
    """What the observation needs besides the drone and the course: the previous raw and applied
    actions, the step counters and the next gate. `smooth` at each control step, `advance` after."""

    def __init__(self, alpha: float = None):
        self.alpha = EMA_ALPHA if alpha is None else float(alpha)
        self.reset()

    def reset(self) -> None:
        self.prev_raw = np.zeros(ACTION_SIZE, np.float32)
        self.prev_applied = np.zeros(ACTION_SIZE, np.float32)
        self.steps = 0
        self.steps_since_gate = 0
        self.next_gate = 0

    def smooth(self, raw) -> np.ndarray:
        """The applied (smoothed) action for the policy's raw action; remembers both."""
        self.prev_raw, self.prev_applied = ema(raw, self.prev_applied, self.steps == 0, self.alpha)
        return self.prev_applied

    def advance(self, passed_gate: bool = False) -> None:
        """One control step has elapsed; `passed_gate`: the drone went through the next gate."""
        self.steps += 1
        self.steps_since_gate = 0 if passed_gate else self.steps_since_gate + 1
        self.next_gate += int(bool(passed_gate))

    def inputs(self) -> dict:
        """The keyword arguments of `observe` this object keeps."""
        return {"next_gate": self.next_gate, "prev_raw_action": self.prev_raw,
                "prev_applied_action": self.prev_applied, "steps_since_gate": self.steps_since_gate,
                "steps": self.steps}
