"""Training throughput: end-to-end env steps/s of the fused training step (rollout, curriculum,
GAE, PPO epochs) against env count, with compile time.

    python -m bench.train_throughput --envs 1024 4096 16384 --unroll 32 --json out.json

Programs compile as the commands compile them (threefry's straight-line CPU form,
`icarus_jax.runtime`); `--threefry looped` keeps JAX's own lowering, for comparison.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax

from bench.common import add_optimizer_flag, add_threefry_flag, apply_optimizer, apply_threefry, device_info, peak_memory_bytes, print_table, time_call, write_json
from icarus_jax.config import PRESETS
from icarus_jax.train.loop import env_for
from icarus_jax.train.step import init_train_state, make_train_chunk


def measure(num_envs: int, args) -> dict:
    cfg = dataclasses.replace(PRESETS["default"], num_envs=num_envs, unroll_length=args.unroll,
                              num_minibatches=args.minibatches, update_epochs=args.epochs,
                              hidden=tuple(args.hidden), iterations_per_chunk=args.chunk).validate()
    env = env_for(cfg)
    ts = init_train_state(cfg, env)
    chunk = make_train_chunk(cfg, env)
    t0 = time.perf_counter()
    ts, m = chunk(ts)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    holder = {"ts": ts}

    def once():
        holder["ts"], metrics = chunk(holder["ts"])
        jax.block_until_ready(metrics)

    median, _ = time_call(once, args.repeats)
    steps = cfg.steps_per_iteration * cfg.iterations_per_chunk
    trace = None
    if args.trace:  # one more call, profiled: what the device ran, kernel by kernel
        from bench.profile_step import print_trace_summary, profile_call
        folder = f"{args.trace}/envs{num_envs}"
        trace = profile_call(folder, once)
        print(f"{num_envs} envs: one {cfg.iterations_per_chunk}-iteration call traced in {folder}")
        print_trace_summary(trace)
    return {"trace": trace, "num_envs": num_envs, "unroll": cfg.unroll_length, "minibatch": cfg.minibatch_size,
            "epochs": cfg.update_epochs, "compile_s": compile_s, "steps_per_s": steps / median,
            "s_per_iteration": median / cfg.iterations_per_chunk,
            "peak_mem_MiB": (peak_memory_bytes() or 0) / 2**20 or None}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--envs", type=int, nargs="+", default=[64, 256])
    p.add_argument("--unroll", type=int, default=32)
    p.add_argument("--minibatches", type=int, default=8)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--chunk", type=int, default=2, help="iterations per compiled call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--trace", metavar="DIR", help="also profile one call per env count (jax.profiler) and "
                   "summarize its kernels: count, busy share, gaps, the longest")
    add_threefry_flag(p)
    add_optimizer_flag(p)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    apply_threefry(args)
    apply_optimizer(args)
    info = device_info()
    rows = [measure(n, args) for n in args.envs]
    print(f"training throughput on {info['device']} ({info['backend']}), jax {info['jax']}")
    print_table(rows, ["num_envs", "unroll", "minibatch", "epochs", "compile_s", "steps_per_s",
                       "s_per_iteration", "peak_mem_MiB"])
    write_json(args.json, {"bench": "train_throughput", "info": info, "args": vars(args), "rows": rows})


if __name__ == "__main__":
    main()
