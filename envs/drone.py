"""The racing quadrotor: every physical constant, the MJCF model, and one control step of physics.

The drone is one MuJoCo free body stepped by MJX with contacts and constraints off. Four motor
actuators on rotor sites carry thrust and rotor yaw torque; drag, wind and the mass randomization
act through `xfrc_applied`. Motor lag and the body-rate controller run in JAX at physics rate.
The physics model holds the drone alone; gates are arrays in the env's course, and bodies only in
the render model (`mj_model(render=True)`) that videos draw.
"""

from __future__ import annotations

import dataclasses
import enum
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

MAX_GATES = 10  # gate slots of the default curriculum's courses (its largest stage)
MAX_RACE_GATES = 32  # the most gates any env holds: a track's whole race, laps unrolled
GRAVITY_MPS2 = 9.81


class ActionMode(str, enum.Enum):
    """How the four action values in [-1, 1] drive the drone (chosen when the env is built)."""

    CTBR = "ctbr"  # collective thrust + body rates (roll, pitch, yaw), tracked by a rate controller
    MOTORS = "motors"  # direct normalized motor thrust commands


@dataclasses.dataclass(frozen=True)
class DroneParams:
    """Every physical constant of the drone and its simulation, in SI units.

    A 5-inch racing quad: 0.8 kg, thrust-to-weight 4, X layout with 0.12 m arms.
    """

    mass_kg: float = 0.8
    inertia_kgm2: tuple[float, float, float] = (3.0e-3, 3.0e-3, 5.5e-3)
    arm_length_m: float = 0.12  # centre to rotor
    thrust_to_weight: float = 4.0
    motor_tau_s: float = 0.03  # first-order motor lag time constant
    yaw_torque_per_thrust_m: float = 0.016  # rotor reaction torque = this * thrust
    drag_linear_nspm: float = 0.05  # N per (m/s) of air-relative speed, per axis
    drag_quadratic_ns2pm2: float = 0.01  # N per (m/s)^2, along the air-relative velocity
    radius_m: float = 0.18  # collision sphere (gates, floor): rotor-tip reach, arm 0.12 + build_mjcf's 0.06 m props
    # control
    physics_dt_s: float = 0.005  # 200 Hz physics and inner rate loop
    substeps: int = 4  # physics steps per control step: 50 Hz control
    max_rate_rp_radps: float = 8.0  # roll/pitch rate at action +-1
    max_rate_yaw_radps: float = 3.0
    rate_gain_rp_per_s: float = 20.0  # proportional rate-loop bandwidth
    rate_gain_yaw_per_s: float = 8.0

    @property
    def control_dt_s(self) -> float:
        return self.physics_dt_s * self.substeps

    @property
    def max_motor_thrust_n(self) -> float:
        return self.thrust_to_weight * self.mass_kg * GRAVITY_MPS2 / 4.0

    @property
    def hover_motor_thrust_n(self) -> float:
        return self.mass_kg * GRAVITY_MPS2 / 4.0

    def drag_per_speed(self, speed):
        """Drag force per unit of air-relative velocity (N per m/s) at `speed` m/s: the drag
        force is minus this times the air-relative velocity (NumPy or JAX arrays alike)."""
        return self.drag_linear_nspm + self.drag_quadratic_ns2pm2 * speed

    @property
    def max_accel_mps2(self) -> float:
        """Largest horizontal acceleration holding altitude: g * sqrt(TW^2 - 1)."""
        return GRAVITY_MPS2 * float(np.sqrt(self.thrust_to_weight**2 - 1.0))

    def rotor_layout(self) -> tuple[np.ndarray, np.ndarray]:
        """Rotor positions (4, 2) in the body x-y plane and their yaw-torque signs (4,).

        Order: front-left, back-left, back-right, front-right; diagonal pairs spin alike.
        """
        a = self.arm_length_m / np.sqrt(2.0)
        xy = np.array([[a, a], [-a, a], [-a, -a], [a, -a]])
        yaw_sign = np.array([1.0, -1.0, 1.0, -1.0])
        return xy, yaw_sign

    def allocation(self) -> np.ndarray:
        """Matrix (4, 4) mapping motor thrusts to [collective N, torque x, y, z N m]."""
        xy, sign = self.rotor_layout()
        return np.stack(
            [np.ones(4), xy[:, 1], -xy[:, 0], sign * self.yaw_torque_per_thrust_m]
        )


# Gate frame geometry (the aperture size varies per gate and lives in the course).
GATE_FRAME_WIDTH_M = 0.08
GATE_DEPTH_M = 0.05
FLOOR_CLEARANCE_M = 0.05


def build_mjcf(params: DroneParams = DroneParams(), render: bool = False,
               render_gate_size_m: float = 1.2, render_gates: int = MAX_GATES) -> str:
    """The MJCF text of the physics model, or with `render=True` of the render model.

    The physics model is the drone alone: one free body with its mass and inertia, four rotor
    sites and four motors; no geoms, no mocap bodies, no floor. Gates and floor are decided
    geometrically from the course arrays (contacts are off), so MJX has nothing else to pose at
    each substep (ten mocap gate bodies made bare `mjx.step` ~2.2x slower on a CPU). The render
    model adds what videos draw: the drone's geoms, `render_gates` mocap gates (a course's slots),
    a floor, a light and cameras. Both share the drone body, so a physics qpos renders unchanged."""
    xy, sign = params.rotor_layout()
    ixx, iyy, izz = params.inertia_kgm2
    km = params.yaw_torque_per_thrust_m
    fmax = params.max_motor_thrust_n
    sites = "\n".join(
        f'      <site name="rotor{i}" pos="{x:.5f} {y:.5f} 0.01" size="0.03"/>'
        for i, (x, y) in enumerate(xy)
    )
    motors = "\n".join(
        f'    <motor name="motor{i}" site="rotor{i}" gear="0 0 1 0 0 {s * km:.5f}" '
        f'ctrllimited="true" ctrlrange="0 {fmax * 2:.4f}"/>'
        for i, s in enumerate(sign)
    )
    drone_geoms = world = scene = ""
    if render:
        drone_geoms = "\n".join([
            '      <geom type="box" size="0.05 0.05 0.02" rgba="0.1 0.4 0.9 1" mass="0"/>',
            f'      <geom type="capsule" fromto="{xy[0, 0]} {xy[0, 1]} 0 {xy[2, 0]} {xy[2, 1]} 0" '
            'size="0.008" rgba="0.1 0.1 0.1 1" mass="0"/>',
            f'      <geom type="capsule" fromto="{xy[1, 0]} {xy[1, 1]} 0 {xy[3, 0]} {xy[3, 1]} 0" '
            'size="0.008" rgba="0.1 0.1 0.1 1" mass="0"/>',
            *(f'      <geom type="cylinder" pos="{x:.5f} {y:.5f} 0.015" size="0.06 0.004" '
              'rgba="0.2 0.2 0.2 0.6" mass="0"/>' for x, y in xy),
            '      <camera name="chase" mode="trackcom" pos="-3 0 1.2" xyaxes="0 -1 0 0.35 0 1"/>',
        ])
        world = "\n".join([
            '    <light pos="0 0 30" dir="0 0 -1" directional="true"/>',
            '    <geom name="floor" type="plane" size="60 60 0.1" material="grid"/>',
            *_render_gates(render_gate_size_m, render_gates),
            '    <camera name="top" pos="0 0 28" xyaxes="1 0 0 0 1 0"/>',
        ])
        scene = """  <default><geom contype="0" conaffinity="0"/></default>
  <visual><global offwidth="640" offheight="480"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="512" height="512" rgb1="0.25 0.3 0.35" rgb2="0.3 0.35 0.4"/>
    <material name="grid" texture="grid" texrepeat="40 40"/>
  </asset>"""
    lines = f"""<mujoco model="icarus_racing_quad">
  <option timestep="{params.physics_dt_s}" integrator="Euler" jacobian="sparse" gravity="0 0 -{GRAVITY_MPS2}">
    <flag contact="disable" constraint="disable" eulerdamp="disable"/>
  </option>
{scene}
  <worldbody>
    <body name="drone" pos="0 0 1">
      <freejoint name="drone"/>
      <inertial pos="0 0 0" mass="{params.mass_kg}" diaginertia="{ixx} {iyy} {izz}"/>
{drone_geoms}
{sites}
    </body>
{world}
  </worldbody>
  <actuator>
{motors}
  </actuator>
</mujoco>""".splitlines()
    return "\n".join(line for line in lines if line.strip())


def _render_gates(gate_size_m: float, n_gates: int = MAX_GATES) -> list[str]:
    """`n_gates` mocap gate bodies (four frame bars each), parked under the floor until posed."""
    half, w = gate_size_m / 2.0, GATE_FRAME_WIDTH_M / 2.0
    bars = [
        (0, 0, half + w, GATE_DEPTH_M / 2, half + 2 * w, w),
        (0, 0, -half - w, GATE_DEPTH_M / 2, half + 2 * w, w),
        (0, half + w, 0, GATE_DEPTH_M / 2, w, half),
        (0, -half - w, 0, GATE_DEPTH_M / 2, w, half),
    ]
    geoms = "".join(f'<geom type="box" pos="{x} {y} {z}" size="{sx} {sy} {sz}" rgba="1 0.45 0 1"/>'
                    for x, y, z, sx, sy, sz in bars)
    return [f'    <body name="gate{g}" mocap="true" pos="0 0 -10">{geoms}</body>' for g in range(n_gates)]


@functools.lru_cache(maxsize=8)
def mj_model(params: DroneParams = DroneParams(), render: bool = False,
             render_gates: int = MAX_GATES) -> mujoco.MjModel:
    """The compiled MuJoCo model (host side): the physics model, or the render model for videos
    (with `render_gates` mocap gates: a course's slots)."""
    return mujoco.MjModel.from_xml_string(build_mjcf(params, render=render, render_gates=render_gates))


def mjx_model(params: DroneParams = DroneParams()) -> mjx.Model:
    """The physics model on the default device (`mjx.put_model`), built once per env."""
    return mjx.put_model(mj_model(params))


@struct.dataclass
class DynamicsScale:
    """Per-episode physical randomization (1.0 = nominal)."""

    mass: jax.Array  # () mass multiplier
    thrust: jax.Array  # () thrust-coefficient multiplier
    drag: jax.Array  # () drag multiplier

    @classmethod
    def nominal(cls) -> "DynamicsScale":
        one = jnp.ones((), jnp.float32)
        return cls(mass=one, thrust=one, drag=one)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Rotation matrix (3, 3), body to world, from a MuJoCo quaternion (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_to_quat(yaw: jax.Array, xp=jnp) -> jax.Array:
    """Quaternion (w, x, y, z) of a rotation by `yaw` rad about world z; `xp=np` on the host
    (the video's gate poses), jax.numpy by default."""
    return xp.stack([xp.cos(yaw / 2), xp.zeros_like(yaw), xp.zeros_like(yaw), xp.sin(yaw / 2)], -1)


def euler_from_mat(r: jax.Array) -> jax.Array:
    """Roll, pitch, yaw (rad), ZYX convention, from a body-to-world rotation matrix."""
    roll = jnp.arctan2(r[2, 1], r[2, 2])
    pitch = jnp.arcsin(jnp.clip(-r[2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(r[1, 0], r[0, 0])
    return jnp.stack([roll, pitch, yaw])


def _thrust_from_action(a: jax.Array, hover: float, fmax: float) -> jax.Array:
    """Piecewise-linear map: -1 -> 0, 0 -> hover, +1 -> max, so a zero action hovers."""
    return jnp.where(a >= 0, hover + a * (fmax - hover), hover * (1.0 + a))


class Drone:
    """Physics of one drone: turns a 4-value action into one 50 Hz control step of MJX physics."""

    def __init__(self, params: DroneParams = DroneParams(), action_mode: ActionMode = ActionMode.CTBR):
        self.params = params
        self.action_mode = ActionMode(action_mode)
        self.model = mjx_model(params)
        self._allocation = jax.device_put(np.asarray(params.allocation(), np.float32))
        self._mixer = jax.device_put(np.asarray(np.linalg.inv(params.allocation()), np.float32))
        self._inertia = jax.device_put(np.asarray(params.inertia_kgm2, np.float32))
        self._rate_gain = jax.device_put(np.asarray(
            [params.rate_gain_rp_per_s, params.rate_gain_rp_per_s, params.rate_gain_yaw_per_s], np.float32))
        self._max_rate = jax.device_put(np.asarray(
            [params.max_rate_rp_radps, params.max_rate_rp_radps, params.max_rate_yaw_radps], np.float32))
        # The drone body's index: the first body after the world.
        self._body = 1
        host = mj_model(params)
        # The lean substep below leaves out every stage this model has nothing for; check once
        # that this is still that model (a free body, no contacts, constraints, springs,
        # dampers, tendons or sensors, Euler without implicit damping).
        off = mujoco.mjtDisableBit
        needed_off = off.mjDSBL_CONTACT | off.mjDSBL_CONSTRAINT | off.mjDSBL_EULERDAMP
        if not ((host.opt.disableflags & needed_off) == needed_off and host.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
                and host.njnt == 1 and host.ntendon == 0 and host.nsensor == 0 and not host.dof_damping.any()
                and not host.jnt_stiffness.any() and not host.body_gravcomp.any()):
            raise ValueError("Drone's lean substep needs the free-body model of build_mjcf")
        # With the centre of mass on the free joint, the joint-space mass matrix is constant
        # (diag(m, m, m) and the body-frame inertia), so it is factored once, here, instead of at
        # every substep.
        self._mass_matrix_constant = bool(np.allclose(host.body_ipos[self._body], 0.0))
        # Constant, it is computed once here (where MJX's data lines up with MuJoCo's) and put
        # into the data at every control step; else factored at each control step.
        self._mass_patch = self._constant_mass_stage(host) if self._mass_matrix_constant else None

    def motor_commands(self, action: jax.Array, body_rate: jax.Array) -> jax.Array:
        """Commanded motor thrusts (4,) N, saturated, from the action and body rates (rad/s)."""
        p = self.params
        fmax, hover = p.max_motor_thrust_n, p.hover_motor_thrust_n
        if self.action_mode is ActionMode.MOTORS:
            return _thrust_from_action(jnp.clip(action, -1.0, 1.0), hover, fmax)
        collective = _thrust_from_action(jnp.clip(action[0], -1.0, 1.0), 4 * hover, 4 * fmax)
        rate_cmd = jnp.clip(action[1:], -1.0, 1.0) * self._max_rate
        # Proportional rate loop with gyroscopic feed-forward: torque = I k (w_cmd - w) + w x I w.
        torque = self._inertia * self._rate_gain * (rate_cmd - body_rate)
        torque = torque + jnp.cross(body_rate, self._inertia * body_rate)
        wrench = jnp.concatenate([collective[None], torque])
        return jnp.clip(self._mixer @ wrench, 0.0, fmax)

    def _constant_mass_stage(self, host: mujoco.MjModel) -> tuple[tuple[int, ...], tuple[jax.Array, ...]] | None:
        """What the mass stage writes into `mjx.Data` (the mass matrix, its factorization and the
        composite inertias it is built from) at the rest pose, as (leaf indices, values), or None
        where MJX's data does not line up with MuJoCo's. Computed by MuJoCo itself, without
        compiling anything: its position stage, then its mass stage, each converted by
        `mjx.put_data`; the leaves that the mass stage changed are the patch, in MJX's own layout."""
        d = mujoco.MjData(host)
        mujoco.mj_kinematics(host, d)
        mujoco.mj_comPos(host, d)
        before = jax.tree_util.tree_flatten(mjx.put_data(host, d))
        mujoco.mj_crb(host, d)
        mujoco.mj_factorM(host, d)
        after = jax.tree_util.tree_flatten(mjx.put_data(host, d))
        # MJX's own data, its shapes and dtypes only (building it would compile a program for
        # each of its initial values).
        fresh = jax.tree_util.tree_flatten(jax.eval_shape(lambda: mjx.make_data(self.model)))
        if not (before[1] == after[1] == fresh[1]):
            return None
        changed = tuple(i for i, (b, a, f) in enumerate(zip(before[0], after[0], fresh[0]))
                        if not np.array_equal(np.asarray(b), np.asarray(a)) and np.shape(a) == f.shape
                        and np.asarray(a).dtype == f.dtype)
        return (changed, tuple(jnp.asarray(after[0][i]) for i in changed)) if changed else None

    def _with_constant_mass(self, data: mjx.Data) -> mjx.Data:
        leaves, treedef = jax.tree_util.tree_flatten(data)
        for i, value in zip(*self._mass_patch):
            leaves[i] = value
        return jax.tree_util.tree_unflatten(treedef, leaves)

    def _position_stage(self, data: mjx.Data) -> mjx.Data:
        """Poses of bodies and sites and the centre-of-mass frame quantities, from qpos."""
        return mjx.com_pos(self.model, mjx.kinematics(self.model, data))

    def _mass_stage(self, data: mjx.Data) -> mjx.Data:
        """The joint-space mass matrix and its factorization (needs `_position_stage` first)."""
        return mjx.factor_m(self.model, mjx.crb(self.model, data))

    def physics_step(self, data: mjx.Data) -> mjx.Data:
        """One physics step of the free body under the wrench in `data.xfrc_applied`.

        `mjx.step` runs, in order: position (kinematics, com_pos, camlight, tendon, crb,
        factor_m, collision, constraints, transmission), velocity (com_vel, passive, rne),
        actuation, acceleration, the constraint solver, sensors and the Euler integrator. A
        free body without contacts, constraints, tendons, springs, dampers or sensors, whose
        rotor forces arrive as one body wrench (see `control_step`), needs only kinematics,
        com_pos, crb, factor_m, com_vel, rne, acceleration and Euler. `data.ctrl` is a record
        of the motor thrusts and is not read here (no actuator stage). When the mass matrix is
        constant (see `__init__`), `data` must hold its factorization already: `control_step`
        puts the one computed at construction there at every control step."""
        m = self.model
        d = self._position_stage(data)
        if not self._mass_matrix_constant:
            d = self._mass_stage(d)
        d = mjx.rne(m, mjx.com_vel(m, d))
        # Passive and actuator forces are zero (no springs or dampers; rotors act via xfrc).
        d = d.replace(qfrc_passive=jnp.zeros_like(d.qfrc_passive), qfrc_actuator=jnp.zeros_like(d.qfrc_actuator))
        d = mjx.fwd_acceleration(m, d)
        # No constraints: the smooth acceleration is the acceleration (as mjx.forward does).
        d = d.replace(qacc=d.qacc_smooth)
        return mjx.euler(m, d)

    def control_step(
        self,
        data: mjx.Data,
        motor_thrust: jax.Array,
        action: jax.Array,
        wind_mps: jax.Array,
        scale: DynamicsScale,
    ) -> tuple[mjx.Data, jax.Array]:
        """Advance one control step (`substeps` physics steps); returns new data and motor thrusts."""
        p = self.params
        lag = p.physics_dt_s / (p.motor_tau_s + p.physics_dt_s)  # exact for the implicit filter
        if self._mass_patch is not None:
            # Any pose gives the same matrix (to float rounding): the rest pose's, computed once.
            data = self._with_constant_mass(data)
        elif self._mass_matrix_constant:
            # Factored once per control step; a fresh `mjx.make_data` holds none yet.
            data = self._mass_stage(self._position_stage(data))

        def substep(carry, _):
            data, thrust = carry
            rot = quat_to_mat(data.qpos[3:7])
            body_rate = data.qvel[3:6]  # free-joint angular velocity is in the body frame
            cmd = self.motor_commands(action, body_rate)
            thrust = thrust + lag * (cmd - thrust)
            actual = thrust * scale.thrust
            v_air = data.qvel[:3] - wind_mps
            speed = jnp.sqrt(jnp.sum(v_air**2) + 1e-12)
            drag = -scale.drag * p.drag_per_speed(speed) * v_air
            # The four rotors as one body wrench: what the site motors of the MJCF would apply
            # (thrust along body z at each rotor, reaction torque about it), without MJX's
            # per-actuator transmission Jacobians. A heavier drone accelerates less under the
            # same forces: every non-gravity force is scaled by 1/mass_scale.
            wrench = self._allocation @ actual  # collective N, body torque N m
            force = (rot[:, 2] * wrench[0] + drag) / scale.mass
            xfrc = data.xfrc_applied.at[self._body].set(jnp.concatenate([force, rot @ wrench[1:]]))
            data = data.replace(ctrl=actual, xfrc_applied=xfrc)
            data = self.physics_step(data)
            return (data, thrust), None

        (data, motor_thrust), _ = jax.lax.scan(substep, (data, motor_thrust), None, length=p.substeps)
        return data, motor_thrust
