"""XLA compile time of the training chunk and of its parts, each compiled alone.

    python -m bench.compile_parts                          # the default preset's form on this backend
    python -m bench.compile_parts --parts refresh chunk --json out.json
    python -m bench.compile_parts --in-process           # all in one process, in turn
    python -m bench.compile_parts --parts chunk --runs 5 # and the compiled chunk's run time
    XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python -m bench.compile_parts --parts chunk --runs 5

The chunk (`make_train_chunk`) is the critical path of a cold start (bench.startup). Here each
part is traced for the initial state (built first, not timed), lowered and compiled without the
persistent cache, each in a fresh process of its own (compiled one after the other in one process,
a part's time moved by 3 s with its place in the order): the pool refresh (the course
generator for a pool of starts), one step of the batched training env (physics, rewards,
auto-reset), one training iteration (refresh, rollout, curriculum, GAE, PPO epochs, metrics), the
iteration without its metrics (what XLA keeps of them), and the chunk (a scan of iterations).
Parts overlap: the iteration holds the others, so their times do not add up to it.
`--runs N` also runs each compiled part N times on the initial state and reports the median,
so a compiler setting's effect on compile time is read beside its effect on run time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from bench.common import add_threefry_flag, apply_threefry, device_info, print_table, time_call, write_json

PARTS = ("refresh", "env_step", "iteration", "iteration_no_metrics", "chunk")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--preset", default="default")
    p.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    add_threefry_flag(p)
    p.add_argument("--in-process", action="store_true", help="compile the parts one after the other in this process")
    p.add_argument("--runs", type=int, default=0, help="also run each compiled part this many times (median reported)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    rows = compile_here(args) if args.in_process or len(args.parts) == 1 else [
        row for part in args.parts for row in _in_child(part, args)]
    info = device_info()
    print(f"\ncompile time by part on {info['device']} ({info['backend']}), jax {info['jax']}, "
          f"the {args.preset} preset's form")
    print_table(rows, ["part", "trace_lower_s", "compile_s"] + (["run_s"] if args.runs else []))
    write_json(args.json, {"bench": "compile_parts", "info": info, "args": vars(args), "rows": rows})


def _in_child(part: str, args) -> list[dict]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "part.json"
        child = subprocess.run([sys.executable, "-m", "bench.compile_parts", "--preset", args.preset, "--parts", part,
                                "--threefry", args.threefry, "--runs", str(args.runs), "--json", str(out)],
                               check=True, stdout=subprocess.PIPE, text=True)
        print(next(line for line in child.stdout.splitlines() if "compiled in" in line), flush=True)
        return json.loads(out.read_text())["rows"]


def compile_here(args) -> list[dict]:
    """Each of `args.parts` traced, lowered and compiled in this process, in turn."""
    apply_threefry(args)

    from icarus_jax.config import PRESETS, resolve_for_backend
    from icarus_jax.envs.curriculum import difficulty
    from icarus_jax.train.loop import env_for
    from icarus_jax.train.step import batch_env, init_train_state, make_train_step, scan_iterations

    backend = jax.default_backend()
    config = resolve_for_backend(PRESETS[args.preset], args.preset, backend, set()).validate()
    env = env_for(config)
    # Built for real (its compile is not timed): the parts are then lowered for its arrays.
    ts = jax.block_until_ready(init_train_state(config, env))
    train_env, step = batch_env(config, env), make_train_step(config, env)

    def refresh(env_state, cur):
        return train_env.refresh(env_state, cur.stage, cur.speed_progress, difficulty(cur, config.ramp_rungs))

    actions = jax.ShapeDtypeStruct((config.num_envs, env.action_size), jnp.float32)
    programs = {
        "refresh": (refresh, (ts.env_state, ts.curriculum)),
        "env_step": (train_env.step, (ts.env_state, actions)),
        "iteration": (step, (ts,)),
        "iteration_no_metrics": (lambda t: step(t)[0], (ts,)),
        "chunk": (scan_iterations(step, config.iterations_per_chunk), (ts,)),
    }
    rows = []
    for name in args.parts:
        fn, fn_args = programs[name]
        t0 = time.perf_counter()
        lowered = jax.jit(fn).lower(*fn_args)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        row = {"part": name, "trace_lower_s": t1 - t0, "compile_s": t2 - t1}
        if args.runs:
            row["run_s"] = _median_run_s(compiled, fn_args, args.runs)
        rows.append(row)
        print(f"{name} ({config.num_envs} envs x {config.unroll_length} steps, {config.iterations_per_chunk} "
              f"iterations per chunk): compiled in {t2 - t1:.2f} s", flush=True)
    return rows


def _median_run_s(compiled, fn_args: tuple, runs: int) -> float:
    """Median wall time of `runs` calls, after one untimed call (ShapeDtypeStruct inputs become zeros)."""
    real = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype) if isinstance(a, jax.ShapeDtypeStruct) else a, fn_args)
    jax.block_until_ready(compiled(*real))
    return time_call(lambda: jax.block_until_ready(compiled(*real)), runs)[0]


if __name__ == "__main__":
    main()
