"""Env throughput: control steps/s of the training batch (the vmapped racing env: physics,
rewards, observation, and pool auto-reset with one pool refresh per timed call, as one training
iteration has) against batch size, optionally with the 73->256->256->4 policy MLP in the loop.

    python -m bench.env_throughput --batch 1024 4096 16384 65536 --steps 100 --json out.json
    python -m bench.env_throughput --batch 1024 --steps 32 --pool 0.0625 0.25 1 --policy   # choose P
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
from icarus_jax.envs.wrappers import AutoResetWrapper, default_pool_size, pool_reuse
from icarus_jax.train.networks import make_networks, make_policy_fn


def measure(batch: int, steps: int, repeats: int, policy: bool, stage: int, render_model: bool = False,
            pool_fraction: float | None = None) -> dict:
    env = make_env()
    if render_model:
        # The physics stepped on the render model (the same drone plus ten mocap gates and ~50
        # geoms), i.e. what each substep would cost with the gates in the physics model.
        env.drone.model = mjx.put_model(mj_model(env.params, render=True))
        env._data0 = mjx.make_data(env.drone.model)
    pool = default_pool_size(batch) if pool_fraction is None else max(1, round(batch * pool_fraction))
    wrapper = AutoResetWrapper(env, pool)
    nets, params = make_networks(env.observation_size, env.action_size, (256, 256), jax.random.PRNGKey(1), -0.5)
    policy_fn = make_policy_fn(nets)
    step = wrapper.step

    def run(state, key):
        state = wrapper.refresh(state, stage, 0.0)  # once per call, as once per training iteration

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
    state = jax.jit(lambda k: wrapper.reset(k, stage))(jax.random.split(jax.random.PRNGKey(0), batch))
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
    resets, reused = (int(x) for x in pool_reuse(holder["s"]))  # of the last call
    return {"batch": batch, "policy": policy, "geoms": env.drone.model.ngeom, "pool": pool,
            "resets": resets, "reused": reused, "compile_s": compile_s, "steps_per_s": batch * steps / median,
            "ms_per_step": 1e3 * median / steps, "peak_mem_MiB": (peak_memory_bytes() or 0) / 2**20 or None}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--batch", type=int, nargs="+", default=[64, 256, 1024])
    p.add_argument("--steps", type=int, default=50, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--policy", action="store_true", help="MLP policy in the loop")
    p.add_argument("--stage", type=int, default=0)
    p.add_argument("--render-model", action="store_true",
                   help="step the render model (ten mocap gates and geoms in it, as the physics model had)")
    p.add_argument("--pool", type=float, nargs="+", default=[None],
                   help="reset-pool sizes as fractions of the batch (default: the trainer's)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    info = device_info()
    rows = [measure(b, args.steps, args.repeats, args.policy, args.stage, args.render_model, f)
            for b in args.batch for f in args.pool]
    print(f"env throughput on {info['device']} ({info['backend']}), jax {info['jax']}, mujoco {info['mujoco']}")
    print_table(rows, ["batch", "policy", "geoms", "pool", "resets", "reused", "compile_s", "steps_per_s",
                       "ms_per_step", "peak_mem_MiB"])
    write_json(args.json, {"bench": "env_throughput", "info": info, "args": vars(args), "rows": rows})


if __name__ == "__main__":
    main()
