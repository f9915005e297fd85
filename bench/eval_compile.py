"""The periodic evaluator's compile: its two rollouts (Track Alpha's course, the random courses) one
after the other, as `PeriodicEvaluator` compiles them, or at once on two threads.

    python -m bench.eval_compile --repeats 3

Each run is a fresh `python` process with the compilation cache off: the default preset's
evaluator (resolved for this backend) compiled from the parameters' shapes alone, timed to the
last rollout's end; the two-thread runs also time each rollout. The two modes alternate; medians
are printed. On one GPU host the two took 36.9 s one after the other and the default command's
first evaluation waited 12 s for them; a gain here is what would give the evaluator two threads.
"""

from __future__ import annotations

import argparse
import os
import statistics

from bench.common import alternating, child_json, print_table, write_json

CHILD = r'''
import json, sys, time
from icarus_jax.runtime import configure
configure(compile_cache=False, gl=False)
import jax
from icarus_jax.config import PRESETS
from icarus_jax.train.cli import resolve_for_backend
from icarus_jax.train.loop import default_evaluator, env_for
from icarus_jax.train.step import init_train_state
config = resolve_for_backend(PRESETS["default"], "default", jax.default_backend(), set())
evaluator = default_evaluator(config)
params = init_train_state(config, env_for(config)).params
like = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)
import threading
each = {}
def compile_one(name):  # one rollout as the evaluator's own compile does it
    t = time.perf_counter()
    jax.jit(evaluator._rollouts[name]).lower(like, evaluator.seeds).compile()
    each[name] = time.perf_counter() - t
t0 = time.perf_counter()
if sys.argv[1] == "parallel":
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


def run_once(mode: str) -> dict:
    return child_json(CHILD, [mode], "@@evalcompile ", dict(os.environ, ICARUS_JAX_NO_COMPILE_CACHE="1"))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    runs = alternating(run_once, ("sequential", "parallel"), args.repeats)
    rows = []
    for mode in ("sequential", "parallel"):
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
