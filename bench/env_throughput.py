"""Env throughput: control steps/s of the training batch (the vmapped racing env: physics,
rewards, observation, and pool auto-reset with one pool refresh per timed call, as one training
iteration has) against batch size, optionally with the 73->256->256->4 policy MLP in the loop.

    python -m bench.env_throughput --batch 1024 4096 16384 65536 --steps 100 --json out.json
    python -m bench.env_throughput --batch 1024 --steps 32 --pool 0.0625 0.25 1 --policy   # choose P
    python -m bench.env_throughput --batch 256 1024 --reference      # env / bare-MJX ratio

`--reference` also steps, in the same process and at each batch size, (a) a minimal free-body
quad (one body, four site motors, the same 0.005 s timestep and 4 substeps per control step,
contacts and constraints off) with bare `mjx.step` and no racing logic, and (b) our drone's
`Drone.control_step` alone (its physics substeps, no racing logic), and prints env / reference.
`--substep mjx` runs the env with the full `mjx.step` as its physics substep (the before of the
lean substep in envs/drone.py).
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import mujoco

from bench.common import add_threefry_flag, apply_threefry, device_info, peak_memory_bytes, print_table, write_json
from mujoco import mjx

from icarus_jax.config import TrainConfig
from icarus_jax.envs import make_env
from icarus_jax.envs.drone import Drone, DroneParams, DynamicsScale, build_mjcf, mj_model
from icarus_jax.envs.wrappers import AutoResetWrapper, default_pool_size, pool_reuse
from icarus_jax.train.networks import DeterministicPolicy
from icarus_jax.train.policy import networks_for


def reference_mjcf(params: DroneParams = DroneParams()) -> str:
    """The reference quad: one free body with the drone's mass and inertia, four site motors."""
    xy, sign = params.rotor_layout()
    ixx, iyy, izz = params.inertia_kgm2
    sites = "".join(f'<site name="r{i}" pos="{x:.5f} {y:.5f} 0"/>' for i, (x, y) in enumerate(xy))
    motors = "".join(f'<motor site="r{i}" gear="0 0 1 0 0 {s * params.yaw_torque_per_thrust_m:.5f}" '
                     f'ctrllimited="true" ctrlrange="0 {2 * params.max_motor_thrust_n:.4f}"/>'
                     for i, s in enumerate(sign))
    return f"""<mujoco model="reference_quad">
  <option timestep="{params.physics_dt_s}" integrator="Euler" jacobian="sparse">
    <flag contact="disable" constraint="disable"/>
  </option>
  <worldbody><body pos="0 0 1"><freejoint/>
    <inertial pos="0 0 0" mass="{params.mass_kg}" diaginertia="{ixx} {iyy} {izz}"/>{sites}
  </body></worldbody>
  <actuator>{motors}</actuator>
</mujoco>"""


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


class Timed:
    """One compiled `run(carry) -> carry` (fed its own output) and its timings."""

    def __init__(self, row: dict, run, carry, steps: int, batch: int):
        t0 = time.perf_counter()
        carry = run(carry)
        jax.block_until_ready(carry)
        row["compile_s"] = time.perf_counter() - t0
        # A second warm-up call: MJX's output data may differ from a fresh `make_data` in weak
        # types, which makes the call fed its own output trace and compile once more.
        self.carry = jax.block_until_ready(run(carry))
        self.row, self.run, self.work, self.times = row, run, batch * steps, []

    def once(self, clock) -> None:
        t0 = clock()
        self.carry = jax.block_until_ready(self.run(self.carry))
        self.times.append(clock() - t0)

    def finish(self) -> dict:
        self.row["steps_per_s"] = self.work / statistics.median(self.times)
        self.row["best_steps_per_s"] = self.work / min(self.times)
        self.row["ms_per_step"] = 1e3 * self.row["batch"] / self.row["steps_per_s"]
        return self.row


def time_round_robin(variants: list[Timed], repeats: int, clock) -> list[dict]:
    """Time the variants in turns, `repeats` rounds: load from other work hits them alike."""
    for _ in range(repeats):
        for v in variants:
            v.once(clock)
    return [v.finish() for v in variants]


def measure_reference(batch: int, steps: int) -> Timed:
    """Bare `mjx.step` of the reference quad, `substeps` per control step, near hover."""
    params = DroneParams()
    model = mjx.put_model(mujoco.MjModel.from_xml_string(reference_mjcf(params)))
    ctrl = params.hover_motor_thrust_n * (1.0 + 0.05 * jax.random.normal(jax.random.PRNGKey(0), (batch, 4)))
    data = jax.vmap(lambda c: mjx.make_data(model).replace(ctrl=c))(ctrl)
    step = jax.vmap(lambda d: mjx.step(model, d))

    def run(data):
        return jax.lax.scan(lambda d, _: (step(d), None), data, None, length=steps * params.substeps)[0]

    return Timed({"batch": batch, "what": "reference quad, bare mjx.step"}, jax.jit(run, donate_argnums=0), data,
                 steps, batch)


def measure_drone(batch: int, steps: int, substep: str = "lean") -> Timed:
    """Our drone's `control_step` alone (its physics substeps), random actions, no racing logic."""
    drone = Drone(DroneParams())
    if substep == "mjx":
        full_mjx_substep(drone)
    d0 = mjx.make_data(drone.model)
    d0 = d0.replace(qpos=d0.qpos.at[2].set(50.0))
    data = jax.vmap(lambda _: d0)(jnp.arange(batch))
    thrust = jnp.full((batch, 4), drone.params.hover_motor_thrust_n, jnp.float32)
    step = jax.vmap(lambda d, t, a: drone.control_step(d, t, a, jnp.zeros(3), DynamicsScale.nominal()))

    def run(carry):
        def body(c, _):
            d, t, k = c
            k, k_a = jax.random.split(k)
            d, t = step(d, t, 0.2 * jax.random.uniform(k_a, (batch, 4), minval=-1.0, maxval=1.0))
            return (d, t, k), None
        return jax.lax.scan(body, carry, None, length=steps)[0]

    return Timed({"batch": batch, "what": f"Drone.control_step alone ({substep} substep)"},
                 jax.jit(run, donate_argnums=0), (data, thrust, jax.random.PRNGKey(1)), steps, batch)


def full_mjx_substep(drone: Drone) -> None:
    """Make the drone step its physics with the whole `mjx.step` (the before)."""
    spec = mujoco.MjSpec.from_string(build_mjcf(drone.params))
    spec.option.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    full = mjx.put_model(spec.compile())
    # The rotors arrive as a body wrench in xfrc_applied: zero controls keep the motors (whose
    # transmission and actuation mjx.step still computes) from adding a second thrust.
    drone.physics_step = lambda d: mjx.step(full, d.replace(ctrl=jnp.zeros_like(d.ctrl)))


def measure(batch: int, steps: int, policy: bool, stage: int, render_model: bool = False,
            substep: str = "lean", pool_fraction: float | None = None) -> Timed:
    env = make_env()
    if render_model:
        # The physics stepped on the render model (the same drone plus ten mocap gates and ~50
        # geoms), i.e. what each substep would cost with the gates in the physics model.
        env.drone.model = mjx.put_model(mj_model(env.params, render=True))
        env._data0 = mjx.make_data(env.drone.model)
    if substep == "mjx":
        full_mjx_substep(env.drone)
    pool = default_pool_size(batch, steps) if pool_fraction is None else max(1, round(batch * pool_fraction))
    wrapper = AutoResetWrapper(env, pool)
    nets, params = networks_for(TrainConfig(), jax.random.PRNGKey(1))  # the default preset's [256, 256]
    policy_fn = DeterministicPolicy(nets)

    def run(carry):
        carry = (wrapper.refresh(carry[0], stage, 0.0), carry[1])  # once per call, as per iteration

        def body(carry, _):
            s, k = carry
            k, k_a = jax.random.split(k)
            if policy:
                a = policy_fn(params, s.obs) + 0.3 * jax.random.normal(k_a, (batch, 4))
            else:
                a = jax.random.uniform(k_a, (batch, 4), minval=-1.0, maxval=1.0)
            return (wrapper.step(s, a), k), None
        return jax.lax.scan(body, carry, None, length=steps)[0]

    state = jax.jit(lambda k: wrapper.reset(k, stage))(jax.random.split(jax.random.PRNGKey(0), batch))
    state = jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), state)
    run = jax.jit(run, donate_argnums=0)
    probe = jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), state)  # `state` is donated
    row = {"batch": batch, "what": f"env ({substep} substep{', policy' if policy else ''})", "policy": policy,
           "geoms": env.drone.model.ngeom, "pool": pool}
    timed = Timed(row, run, (state, jax.random.PRNGKey(2)), steps, batch)
    row["resets"], row["reused"] = (int(x) for x in pool_reuse(run((probe, jax.random.PRNGKey(3)))[0]))
    row["peak_mem_MiB"] = (peak_memory_bytes() or 0) / 2**20 or None
    return timed


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, nargs="+", default=[64, 256, 1024])
    p.add_argument("--steps", type=int, default=50, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--policy", action="store_true", help="MLP policy in the loop")
    p.add_argument("--stage", type=int, default=0)
    p.add_argument("--render-model", action="store_true",
                   help="step the render model (ten mocap gates and geoms in it, as the physics model had)")
    p.add_argument("--pool", type=float, nargs="+", default=[None],
                   help="reset-pool sizes as fractions of the batch, each measured (default: the trainer's)")
    p.add_argument("--substep", choices=("lean", "mjx"), nargs="+", default=["lean"],
                   help="the env's physics substep(s), each measured: the lean one of envs/drone.py, "
                        "or the full mjx.step")
    p.add_argument("--clock", choices=tuple(CLOCKS), default="wall",
                   help="wall time, or this process's CPU time (steadier on a shared CPU)")
    p.add_argument("--reference", action="store_true",
                   help="also time the bare-mjx.step reference quad and Drone.control_step alone; print ratios")
    add_threefry_flag(p)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    apply_threefry(args)
    info = device_info()
    rows, ratios = [], []
    for b in args.batch:
        envs = {(sub, f): measure(b, args.steps, args.policy, args.stage, args.render_model, sub, f)
                for sub in args.substep for f in args.pool}
        drones = {sub: measure_drone(b, args.steps, sub) for sub in args.substep} if args.reference else {}
        ref = [measure_reference(b, args.steps)] if args.reference else []
        rows += time_round_robin([*envs.values(), *drones.values(), *ref], args.repeats, CLOCKS[args.clock])
        for sub in drones:
            env_sps = envs[sub, args.pool[0]].row["steps_per_s"]
            phys_sps, ref_sps = drones[sub].row["steps_per_s"], ref[0].row["steps_per_s"]
            ratios.append({"batch": b, "substep": sub, "env_per_s": env_sps, "physics_per_s": phys_sps,
                           "reference_per_s": ref_sps, "env/ref": env_sps / ref_sps, "physics/ref": phys_sps / ref_sps})
    print(f"env throughput on {info['device']} ({info['backend']}), jax {info['jax']}, mujoco {info['mujoco']}")
    print(f"steps_per_s: control steps (50 Hz, 4 physics substeps each) per second over the whole batch "
          f"({args.clock} clock; median and best of {args.repeats} calls, the variants of a batch timed in turns)")
    print_table(rows, ["batch", "what", "geoms", "pool", "resets", "reused", "compile_s", "steps_per_s",
                       "best_steps_per_s", "ms_per_step", "peak_mem_MiB"])
    if ratios:
        print("\nenv / reference (control steps/s; reference = minimal free-body quad, bare mjx.step x4, "
              "no racing logic; physics = Drone.control_step alone):")
        print_table(ratios, ["batch", "substep", "env_per_s", "physics_per_s", "reference_per_s", "env/ref",
                             "physics/ref"])
    write_json(args.json, {"bench": "env_throughput", "info": info, "args": vars(args), "rows": rows,
                           "ratios": ratios})


if __name__ == "__main__":
    main()
