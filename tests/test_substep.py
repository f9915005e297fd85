"""The drone's lean physics substep against MuJoCo's own full step.

`Drone.control_step` applies the rotors as one body wrench and runs only the MJX stages a free
body without contacts needs (envs/drone.py). The reference here is the model as MuJoCo defines
it: the four site motors driven through `data.ctrl` and the whole `mjx.step` (transmission,
actuation, passive forces, sensors, the implicit-damping refactorization), on the same model
with Euler damping left on. Both see the same random actions, wind and randomized dynamics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from icarus_jax.envs.drone import ActionMode, Drone, DroneParams, DynamicsScale, build_mjcf, quat_to_mat

N_ENVS, N_STEPS = 8, 200
WIND = jnp.array([1.0, -0.5, 0.2])
SCALE = DynamicsScale(mass=jnp.float32(1.1), thrust=jnp.float32(0.95), drag=jnp.float32(1.2))


def _reference_model(params: DroneParams) -> mjx.Model:
    spec = mujoco.MjSpec.from_string(build_mjcf(params))
    spec.option.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    return mjx.put_model(spec.compile())


def _reference_control_step(drone: Drone, model: mjx.Model, data, thrust, action, wind, scale):
    """One control step the way MuJoCo models the rotors: actuator controls and `mjx.step`."""
    p = drone.params
    lag = p.physics_dt_s / (p.motor_tau_s + p.physics_dt_s)
    def substep(carry, _):
        data, thrust = carry
        rot = quat_to_mat(data.qpos[3:7])
        thrust = thrust + lag * (drone.motor_commands(action, data.qvel[3:6]) - thrust)
        actual = thrust * scale.thrust
        v_air = data.qvel[:3] - wind
        drag = -scale.drag * (p.drag_linear_nspm + p.drag_quadratic_ns2pm2 * jnp.sqrt(jnp.sum(v_air**2) + 1e-12)) * v_air
        # Motors carry the thrust; xfrc carries drag and the mass-randomization correction.
        force = drag / scale.mass + rot[:, 2] * jnp.sum(actual) * (1.0 / scale.mass - 1.0)
        data = data.replace(ctrl=actual, xfrc_applied=data.xfrc_applied.at[1, :3].set(force))
        return (mjx.step(model, data), thrust), None
    return jax.lax.scan(substep, (data, thrust), None, length=p.substeps)[0]


def _start(model, qvel):
    d = mjx.make_data(model)
    return d.replace(qpos=d.qpos.at[:3].set(jnp.array([0.0, 0.0, 20.0])), qvel=qvel)


@pytest.fixture(scope="module")
def runs():
    # CTBR exercises every force the substep applies (rate loop torques, collective thrust);
    # the motor mode differs only in `motor_commands`, which both sides share.
    drone = Drone(DroneParams(), ActionMode.CTBR)
    ref_model = _reference_model(drone.params)
    k_v, k_a = jax.random.split(jax.random.PRNGKey(3))
    qvel0 = jax.random.uniform(k_v, (N_ENVS, 6), minval=-2.0, maxval=2.0)
    actions = jax.random.uniform(k_a, (N_ENVS, N_STEPS, 4), minval=-1.0, maxval=1.0)
    thrust0 = jnp.full((4,), drone.params.hover_motor_thrust_n, jnp.float32)

    def trajectory(step, model, qvel, acts):
        def body(carry, a):
            d, th = carry
            d, th = step(d, th, a)
            return (d, th), (d.qpos, d.qvel, th)
        return jax.lax.scan(body, (_start(model, qvel), thrust0), acts)[1]

    ref_step = lambda d, th, a: _reference_control_step(drone, ref_model, d, th, a, WIND, SCALE)  # noqa: E731
    new_step = lambda d, th, a: drone.control_step(d, th, a, WIND, SCALE)  # noqa: E731
    ref = jax.jit(jax.vmap(lambda v, a: trajectory(ref_step, ref_model, v, a)))(qvel0, actions)
    free = jax.jit(jax.vmap(lambda v, a: trajectory(new_step, drone.model, v, a)))(qvel0, actions)

    # One lean control step from every reference state (fresh data each: no error carried over).
    def one(qpos, qvel, th, a):
        d = mjx.make_data(drone.model).replace(qpos=qpos, qvel=qvel)
        d, th = new_step(d, th, a)
        return d.qpos, d.qvel
    qpos, qvel, thrust = ref
    prev = (jnp.concatenate([jnp.broadcast_to(_start(ref_model, qvel0[:, None]).qpos, (N_ENVS, 1, 7)), qpos[:, :-1]], 1),
            jnp.concatenate([qvel0[:, None], qvel[:, :-1]], 1),
            jnp.concatenate([jnp.broadcast_to(thrust0, (N_ENVS, 1, 4)), thrust[:, :-1]], 1))
    forced = jax.jit(jax.vmap(jax.vmap(one)))(*prev, actions)
    return {k: jax.tree_util.tree_map(np.asarray, v) for k, v in
            {"ref": ref, "free": free, "forced": forced}.items()}


def test_each_control_step_matches_mujocos_full_step(runs):
    qpos, qvel, _ = runs["ref"]
    f_qpos, f_qvel = runs["forced"]
    # float32 rounding only: ~1e-6 relative (positions of 20 m carry ~2e-6 m of resolution).
    assert np.max(np.abs(f_qpos - qpos)) <= 1e-5 * max(1.0, np.max(np.abs(qpos)))
    assert np.max(np.abs(f_qvel - qvel)) <= 1e-5 * max(1.0, np.max(np.abs(qvel)))


def test_free_running_trajectories_stay_together(runs):
    qpos, qvel, thrust = runs["ref"]
    n_qpos, n_qvel, n_thrust = runs["free"]
    # The drones went somewhere (the comparison is not of two drones at rest) ...
    assert np.max(np.linalg.norm(qpos[:, -1, :3] - qpos[:, 0, :3], axis=-1)) > 5.0
    # ... and 200 steps of random rate commands amplify rounding only to sub-millimetre.
    np.testing.assert_allclose(n_qpos, qpos, rtol=0, atol=2e-3)
    np.testing.assert_allclose(n_thrust, thrust, rtol=0, atol=1e-3)
