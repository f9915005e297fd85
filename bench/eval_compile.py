"""The periodic evaluator's compile: its two rollouts (Track Alpha's course, the random courses) one
after the other, as `PeriodicEvaluator` compiles them, or at once on two threads; and, with
`--warm`, a second start's compile with their traced programs read back or traced again.

    python -m bench.eval_compile --repeats 3
    python -m bench.eval_compile --warm --repeats 3

Each run is a fresh `python` process: the default preset's evaluator (resolved for this backend)
compiled from the parameters' shapes alone, timed to the last rollout's end; the two-thread runs
also time each rollout. Without `--warm` the compilation cache is off. With it, every run shares
one compilation cache that a first run fills: "kept" is the evaluator's own compile (its traced
rollouts read back from disk, `icarus_jax.program_cache`), "retraced" traces the same rollouts
again with `jax.jit` before the compilation cache serves them (the evaluator before the traced
rollouts were kept). The modes alternate; medians are printed. On one GPU host the two rollouts
took 36.9 s one after the other and the default command's first evaluation waited 12 s for them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile

from bench.common import alternating, child_json, print_table, write_json

CHILD = r'''
import json, sys, time
from icarus_jax.runtime import configure
configure(compile_cache=sys.argv[2] == "warm", gl=False)
import jax
from icarus_jax.config import PRESETS
from icarus_jax.train.cli import resolve_for_backend
from icarus_jax.train.loop import default_evaluator
from icarus_jax.train.policy import networks_for
config = resolve_for_backend(PRESETS["default"], "default", jax.default_backend(), set())
evaluator = default_evaluator(config)
params = networks_for(config, jax.random.PRNGKey(0))[1]  # the shapes a run's parameters have
like = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)
import threading
each = {}
def compile_one(name):  # one rollout as the evaluator's own compile does it
    t = time.perf_counter()
    evaluator._rollouts[name].compiled(like, evaluator.seeds)
    each[name] = time.perf_counter() - t
t0 = time.perf_counter()
if sys.argv[1] == "retraced":  # traced again, then compiled (or served by the compilation cache)
    for program in evaluator._rollouts.values():
        jax.jit(program.fn).lower(like, evaluator.seeds).compile()
elif sys.argv[1] == "parallel":
    threads = [threading.Thread(target=compile_one, args=(name,)) for name in evaluator._rollouts]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
else:  # the evaluator's own compile, one thread
    evaluator.compile_async(like)
    evaluator.wait()
print("@@evalcompile " + json.dumps({"compile_s": time.perf_counter() - t0, "each_s": each,
                                     "programs": len(evaluator._rollouts), "backend": jax.default_backend()}))
'''


def run_once(mode: str, cache: str | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("ICARUS_JAX_NO_COMPILE_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    if cache is None:
        env["ICARUS_JAX_NO_COMPILE_CACHE"] = "1"
    else:
        env["ICARUS_JAX_CACHE"] = cache
    return child_json(CHILD, [mode, "cold" if cache is None else "warm"], "@@evalcompile ", env)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--warm", action="store_true", help="a second start: traced rollouts kept or traced again")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    if args.warm:
        with tempfile.TemporaryDirectory(prefix="eval_compile_") as cache:
            # First starts: each way's programs compiled into the cache (jax.jit's XLA program is
            # not the exported one's, so each way has its own entries).
            for mode in ("sequential", "retraced"):
                print(f"first start, {mode}: {run_once(mode, cache)['compile_s']:.2f} s")
            modes = ("kept", "retraced")
            runs = alternating(lambda mode: run_once("sequential" if mode == "kept" else mode, cache),
                               modes, args.repeats)
    else:
        modes = ("sequential", "parallel")
        runs = alternating(run_once, modes, args.repeats)
    rows = []
    for mode in modes:
        mine = [r["compile_s"] for r in runs if r["mode"] == mode]
        per = [r["each_s"] for r in runs if r["mode"] == mode and r["each_s"]]  # the parallel runs
        rows.append({"rollouts compiled": mode, "runs": len(mine), "median s": f"{statistics.median(mine):.2f}",
                     "each run s": " ".join(f"{t:.2f}" for t in mine),
                     "per rollout s (median)": " ".join(f"{n} {statistics.median(e[n] for e in per):.2f}"
                                                        for n in (per[0] if per else {}))})
    print(f"the periodic evaluator's compile ({runs[0]['programs']} rollouts, the default preset on "
          f"{runs[0]['backend']}), launch of the compile to its end")
    print_table(rows, list(rows[0]))
    from bench.common import device_info
    write_json(args.json, {"bench": "eval_compile", "info": device_info(), "args": vars(args), "runs": runs})


if __name__ == "__main__":
    main()
