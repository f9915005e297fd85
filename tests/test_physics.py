"""Physics of the MJX quadrotor against textbook expectations, not the code's own numbers.

Free fall at g, hover holding altitude, thrust-to-weight 4, first-order motor lag, the rate
controller tracking a commanded roll rate, and yaw turning the right way. Each scenario set is one
jitted, vmapped `lax.scan` of `Drone.control_step`, compiled once per module.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from icarus_jax.envs.drone import (
    ActionMode, Drone, DroneParams, DynamicsScale, euler_from_mat, mj_model, quat_to_mat)

G = 9.81  # m/s^2, standard gravity: the expectation, not read from the code
DT_CONTROL = 0.02  # 50 Hz control, as the issue specifies
N_STEPS = 250  # 5 s of control
Z0 = 10.0  # start high: contacts are off, but keep clear of the floor anyway


def _simulate(drone: Drone, actions: jax.Array, thrust0: jax.Array):
    """One drone from rest at (0, 0, Z0), level, through `actions` (T, 4) of control steps.

    Returns per-step qpos (T, 7), qvel (T, 6) and motor thrust (T, 4), after each step.
    """
    data = mjx.make_data(drone.model)
    data = data.replace(qpos=data.qpos.at[:3].set(jnp.array([0.0, 0.0, Z0])),
                        qvel=jnp.zeros_like(data.qvel))

    def body(carry, action):
        d, thrust = carry
        d, thrust = drone.control_step(d, thrust, action, jnp.zeros(3), DynamicsScale.nominal())
        return (d, thrust), (d.qpos, d.qvel, thrust)

    _, out = jax.lax.scan(body, (data, thrust0), actions)
    return out


def _constant(action: list[float]) -> jnp.ndarray:
    return jnp.tile(jnp.asarray(action, jnp.float32), (N_STEPS, 1))


NO_DRAG = DroneParams(drag_linear_nspm=0.0, drag_quadratic_ns2pm2=0.0)

# Direct motor commands, drag off: (actions, initial motor thrust N) per scenario.
MOTOR_SCENARIOS = {
    "off": ([-1.0] * 4, 0.0),  # motors off from the start: free fall
    "hover": ([0.0] * 4, NO_DRAG.mass_kg * G / 4),  # zero action is hover thrust
    "spin_up": ([0.0] * 4, 0.0),  # hover command from stopped motors: the lag
    "full": ([1.0] * 4, NO_DRAG.thrust_to_weight * NO_DRAG.mass_kg * G / 4),  # full thrust
}

# Collective thrust + body rates, default drag, starting at hover thrust.
CTBR_SCENARIOS = {
    "hover": [0.0, 0.0, 0.0, 0.0],
    "roll": [0.0, 0.25, 0.0, 0.0],
    "yaw_left": [0.0, 0.0, 0.0, 0.5],
    "yaw_right": [0.0, 0.0, 0.0, -0.5],
}


@pytest.fixture(scope="module")
def motors():
    drone = Drone(NO_DRAG, ActionMode.MOTORS)
    actions = jnp.stack([_constant(a) for a, _ in MOTOR_SCENARIOS.values()])
    thrust0 = jnp.stack([jnp.full(4, t, jnp.float32) for _, t in MOTOR_SCENARIOS.values()])
    qpos, qvel, thrust = jax.jit(jax.vmap(lambda a, t: _simulate(drone, a, t)))(actions, thrust0)
    return {name: (np.asarray(qpos[i]), np.asarray(qvel[i]), np.asarray(thrust[i]))
            for i, name in enumerate(MOTOR_SCENARIOS)}


@pytest.fixture(scope="module")
def ctbr():
    params = DroneParams()
    drone = Drone(params, ActionMode.CTBR)
    actions = jnp.stack([_constant(a) for a in CTBR_SCENARIOS.values()])
    thrust0 = jnp.full(4, params.mass_kg * G / 4, jnp.float32)
    qpos, qvel, _ = jax.jit(jax.vmap(lambda a: _simulate(drone, a, thrust0)))(actions)
    euler = jax.vmap(jax.vmap(lambda q: euler_from_mat(quat_to_mat(q))))(qpos[:, :, 3:7])
    return {name: (np.asarray(qpos[i]), np.asarray(qvel[i]), np.asarray(euler[i]))
            for i, name in enumerate(CTBR_SCENARIOS)}


def _time(step_index: int) -> float:
    """Simulated time (s) after control step `step_index` (0-based)."""
    return (step_index + 1) * DT_CONTROL


# -- the model -----------------------------------------------------------------------------

def test_model_is_a_racing_quad_with_sparse_jacobian():
    model = mj_model(DroneParams())
    # ~0.8 kg (issue 2), gravity straight down at g, Euler integration, contacts off.
    assert model.body_subtreemass[1] == pytest.approx(0.8, rel=0.1)
    np.testing.assert_allclose(model.opt.gravity, [0.0, 0.0, -G], rtol=1e-6)
    assert model.nu == 4
    assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    # Dense Jacobians deadlock LAPACK on large CPU batches (see tests/test_env.py's stress test).
    assert model.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE


# -- free fall -----------------------------------------------------------------------------

def test_motors_off_falls_at_g(motors):
    _, qvel, thrust = motors["off"]
    assert np.all(thrust == 0.0)
    i_1s = 49  # after 50 control steps = 1 s
    assert _time(i_1s) == pytest.approx(1.0)
    assert qvel[i_1s, 2] == pytest.approx(-G, rel=0.02)
    # v = -g t at every step, not just on average; and nothing sideways.
    t = np.array([_time(i) for i in range(N_STEPS)])
    np.testing.assert_allclose(qvel[:, 2], -G * t, rtol=0.02)
    np.testing.assert_allclose(qvel[:, :2], 0.0, atol=1e-4)
    np.testing.assert_allclose(qvel[:, 3:], 0.0, atol=1e-4)


def test_free_fall_height_drop_is_half_g_t_squared(motors):
    qpos, _, _ = motors["off"]
    physics_dt = NO_DRAG.physics_dt_s
    for i in (24, 49, 249):  # 0.5 s, 1 s, 5 s
        t = _time(i)
        drop = Z0 - qpos[i, 2]
        # Semi-implicit Euler over steps of dt overshoots the exact 0.5 g t^2 by 0.5 g t dt.
        tolerance = 0.5 * G * t * physics_dt + 1e-3 * (1 + t * t)
        assert abs(drop - 0.5 * G * t * t) <= tolerance, (t, drop, 0.5 * G * t * t)


# -- thrust ----------------------------------------------------------------------------------

def test_zero_motor_action_hovers(motors):
    qpos, _, _ = motors["hover"]
    assert np.max(np.abs(qpos[:, 2] - Z0)) < 0.03
    assert np.max(np.abs(qpos[:, :2])) < 0.03


def test_full_thrust_accelerates_up_at_thrust_to_weight_minus_one_g(motors):
    _, qvel, _ = motors["full"]
    i = 24  # 0.5 s
    # Thrust-to-weight 4 (issue 2): net upward acceleration (4 - 1) g.
    assert qvel[i, 2] / _time(i) == pytest.approx(3.0 * G, rel=0.02)


def test_motor_lag_is_first_order_with_its_time_constant(motors):
    _, _, thrust = motors["spin_up"]
    hover = NO_DRAG.mass_kg * G / 4
    tau = NO_DRAG.motor_tau_s
    for i in (0, 1, 4):  # 20, 40, 100 ms
        expected = 1.0 - math.exp(-_time(i) / tau)
        assert thrust[i, 0] / hover == pytest.approx(expected, abs=0.05), i


# -- the rate controller ---------------------------------------------------------------------

def test_zero_ctbr_action_holds_altitude_for_5_s(ctbr):
    qpos, qvel, euler = ctbr["hover"]
    assert _time(N_STEPS - 1) == pytest.approx(5.0)
    assert np.max(np.abs(qpos[:, 2] - Z0)) < 0.03
    assert np.max(np.abs(qpos[:, :2])) < 0.03
    assert np.max(np.abs(euler)) < 1e-3


def test_rate_controller_tracks_commanded_roll_rate(ctbr):
    _, qvel, euler = ctbr["roll"]
    target = 0.25 * DroneParams().max_rate_rp_radps  # 2 rad/s
    steady = slice(15, 50)  # 0.3-1.0 s, after the ~0.1 s rise of the loop and the motors
    np.testing.assert_allclose(qvel[steady, 3], target, rtol=0.05)
    np.testing.assert_allclose(qvel[steady, 4:6], 0.0, atol=0.05 * target)
    # The attitude integrates the rate: roll grows by target * 0.2 s between 0.3 s and 0.5 s.
    assert euler[24, 0] - euler[14, 0] == pytest.approx(target * 0.2, rel=0.05)


def test_positive_yaw_command_turns_counter_clockwise(ctbr):
    for name, sign in (("yaw_left", 1.0), ("yaw_right", -1.0)):
        _, qvel, euler = ctbr[name]
        target = sign * 0.5 * DroneParams().max_rate_yaw_radps  # +-1.5 rad/s
        yaw = np.unwrap(euler[:, 2])
        # Yaw angle about world +z increases for a positive command (counter-clockwise seen
        # from above), decreases for a negative one, monotonically.
        assert sign * yaw[10] > 0.0
        assert np.all(sign * np.diff(yaw[:100]) > 0.0)
        steady = slice(50, 100)  # 1-2 s
        np.testing.assert_allclose(qvel[steady, 5], target, rtol=0.05)
        assert (yaw[99] - yaw[49]) / 1.0 == pytest.approx(target, rel=0.05)
        # Yawing level does not tilt the drone.
        assert np.max(np.abs(euler[:100, :2])) < 0.01


def test_the_constant_mass_matrix_is_the_drones_mass_and_inertia():
    """The factorization the control step puts into the data (computed once, by MuJoCo): for a
    free body with its centre of mass on the joint the joint-space mass matrix is
    diag(m, m, m, Ixx, Iyy, Izz), in every pose, and MJX's own mass stage agrees at a tilted pose."""
    params = DroneParams()
    drone = Drone(params)
    assert drone._mass_patch is not None  # the default model takes the constant path
    diag = np.array([params.mass_kg] * 3 + list(params.inertia_kgm2), np.float32)
    patch = dict(zip(drone._mass_patch[0], drone._mass_patch[1]))
    leaves = jax.tree_util.tree_flatten_with_path(mjx.make_data(drone.model))[0]
    by_name = {jax.tree_util.keystr(leaves[i][0]).rsplit(".", 1)[-1]: np.asarray(v) for i, v in patch.items()}
    m_diag = by_name.get("M", by_name.get("qM"))
    np.testing.assert_allclose(m_diag, diag, rtol=1e-6)
    np.testing.assert_allclose(by_name["qLDiagInv"], 1.0 / diag, rtol=1e-6)
    # MJX's own stages at a tilted, displaced pose give the same values to float rounding.
    quat = np.array([0.9, 0.3, -0.2, 0.25]) / np.linalg.norm([0.9, 0.3, -0.2, 0.25])
    data = mjx.make_data(drone.model)
    data = data.replace(qpos=jnp.asarray(np.concatenate([[3.0, -2.0, 5.0], quat]), jnp.float32))
    mjx_own = jax.tree_util.tree_leaves(jax.jit(lambda d: drone._mass_stage(drone._position_stage(d)))(data))
    for i, value in patch.items():
        if jax.tree_util.keystr(leaves[i][0]).endswith("crb"):
            continue  # composite inertias are in the world frame: they turn with the body
        np.testing.assert_allclose(np.asarray(mjx_own[i]), np.asarray(value), rtol=1e-5, atol=1e-7)
