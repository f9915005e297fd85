"""Env throughput: control steps/s of the vmapped racing env (physics, rewards, observation,
auto-reset) against batch size, optionally with the 73->256->256->4 policy MLP in the loop.

    python -m bench.env_throughput --batch 1024 4096 16384 65536 --steps 100 --json out.json
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from bench.common import device_info, peak_memory_bytes, print_table, time_call, write_json
from mujoco import mjx

from icarus_jax.envs import make_env
from icarus_jax.envs.drone import mj_model
from icarus_jax.train.networks import make_networks, make_policy_fn


def measure(batch: int, steps: int, repeats: int, policy: bool, stage: int, render_geoms: bool = False) -> dict:
    env = make_env()
    if render_geoms:
        # The physics model before it dropped the ~50 render-only geoms: same bodies, joint,
        # mocap slots and actuators, so the drone runs unchanged on it (for the before/after).
        env.drone.model = mjx.put_model(mj_model(env.params, visual=True))
        env._data0 = mjx.make_data(env.drone.model)
    nets, params = make_networks(env.observation_size, env.action_size, (256, 256), jax.random.PRNGKey(1), -0.5)
    policy_fn = make_policy_fn(nets)
    step = jax.vmap(env.step)

    def run(state, key):
        def body(carry, _):
            s, k = carry
            k, k_a = jax.random.split(k)
            if policy:
                a = policy_fn(params, s.obs) + 0.3 * jax.random.normal(k_a, (batch, 4))
            else:
                a = jax.random.uniform(k_a, (batch, 4), minval=-1.0, maxval=1.0)
            return (step(s, a), k), None
        (state, key), _ = jax.lax.scan(body, (state, key), None, length=steps)
        return state, key

    run = jax.jit(run, donate_argnums=0)
    state = jax.jit(jax.vmap(lambda k: env.reset(k, stage)))(jax.random.split(jax.random.PRNGKey(0), batch))
    state = jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), state)
    key = jax.random.PRNGKey(2)
    t0 = time.perf_counter()
    state, key = run(state, key)
    jax.block_until_ready(state.obs)
    compile_s = time.perf_counter() - t0
    holder = {"s": state, "k": key}

    def once():
        holder["s"], holder["k"] = run(holder["s"], holder["k"])
        jax.block_until_ready(holder["s"].obs)

    median, _ = time_call(once, repeats)
    return {"batch": batch, "policy": policy, "geoms": env.drone.model.ngeom, "compile_s": compile_s, "steps_per_s": batch * steps / median,
            "ms_per_step": 1e3 * median / steps, "peak_mem_MiB": (peak_memory_bytes() or 0) / 2**20 or None}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--batch", type=int, nargs="+", default=[64, 256, 1024])
    p.add_argument("--steps", type=int, default=50, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--policy", action="store_true", help="MLP policy in the loop")
    p.add_argument("--stage", type=int, default=0)
    p.add_argument("--render-geoms", action="store_true", help="step the model with its render geoms (the old physics model)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    info = device_info()
    rows = [measure(b, args.steps, args.repeats, args.policy, args.stage, args.render_geoms) for b in args.batch]
    print(f"env throughput on {info['device']} ({info['backend']}), jax {info['jax']}, mujoco {info['mujoco']}")
    print_table(rows, ["batch", "policy", "geoms", "compile_s", "steps_per_s", "ms_per_step", "peak_mem_MiB"])
    write_json(args.json, {"bench": "env_throughput", "info": info, "args": vars(args), "rows": rows})


if __name__ == "__main__":
    main()
