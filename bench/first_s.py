"""Launch to the first grade S of `python -m icarus_jax.train`, with the periodic evaluator's compile
started as the run starts it now or as it did before, each from an empty cache.

    python -m bench.first_s --modes early loop --repeats 1

Each run is a fresh `python` process running the train CLI's own `main()` on its own empty
compilation cache, stopped at the first evaluation that grades Track Alpha S (or at
`--limit-s`). It records every evaluation: when it returned (seconds since launch), how long it
waited for the evaluator's compile, and its grade.

- "early": the code as it is. On a host with cores to spare (`train.loop.spare_cores`) the
  evaluator compiles once the training chunk's tracing is done, its two rollouts side by side;
  on a smaller host, after the first chunk is dispatched, one after the other.
- "loop": the evaluator as it was started before: with the training loop, its rollouts one after
  the other (on a small host the same as "early").

The modes alternate. A run trains the same seed either way, so the first S comes at the same
evaluation unless the backend's float results differ between processes.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

from bench.common import alternating, child_json, print_table, write_json

MARK = "@@first_s "

CHILD = r'''
import json, os, sys, time
launch = float(sys.argv[1]); mode = sys.argv[2]; limit = float(sys.argv[3])
from icarus_jax.runtime import configure
configure()
from icarus_jax.train import cli, loop
from icarus_jax.train.evaluator import PeriodicEvaluator
if mode == "loop":  # started with the loop, one rollout after the other
    in_loop = [False]
    run_chunks = loop.run_chunks
    def run_chunks_marked(*a, **k):
        in_loop[0] = True
        return run_chunks(*a, **k)
    loop.run_chunks = run_chunks_marked
    def at_loop_start(evaluator, params_like, after=None):
        if not in_loop[0]:
            return False
        evaluator.compile_async(params_like)
        return True
    loop.compile_evaluator_ahead = at_loop_start
evaluations = []
def report(reason):
    print("@@first_s " + json.dumps({"reason": reason, "evaluations": evaluations}), flush=True)
    os._exit(0)
call, wait = PeriodicEvaluator.__call__, PeriodicEvaluator.wait
waited = [0.0]
def timed_wait(self):
    t = time.time()
    wait(self)
    waited[0] += time.time() - t
PeriodicEvaluator.wait = timed_wait
def scored(self, params):
    waited[0] = 0.0
    doc = call(self, params)
    evaluations.append({"t": time.time() - launch, "waited_s": waited[0], "grade": doc["kpis"]["grade"][:1],
                        "compile_s": doc["timing"]["compile_s"]})
    if evaluations[-1]["grade"] == "S":
        report("S")
    if time.time() - launch > limit:
        report("limit")
    return doc
PeriodicEvaluator.__call__ = scored
cli.main(sys.argv[4:])
report("finished")
'''


def run_once(mode: str, limit_s: float, cli_args: list[str]) -> dict:
    with tempfile.TemporaryDirectory(prefix="first_s_") as tmp:
        env = {k: v for k, v in os.environ.items() if k not in ("ICARUS_JAX_NO_COMPILE_CACHE", "JAX_COMPILATION_CACHE_DIR")}
        env["ICARUS_JAX_CACHE"] = os.path.join(tmp, "cache")
        launch = time.time()
        out = child_json(CHILD, [str(launch), mode, str(limit_s), *cli_args, "--out", os.path.join(tmp, "run"),
                                 "--no-progress"], MARK, env)
    evals = out["evaluations"]
    first_s = next((i for i, e in enumerate(evals) if e["grade"] == "S"), None)
    return {**out, "first_s_at": None if first_s is None else evals[first_s]["t"],
            "first_s_evaluation": None if first_s is None else first_s + 1,
            "first_evaluation_at": evals[0]["t"] if evals else None,
            "first_wait_s": evals[0]["waited_s"] if evals else None,
            "evaluator_compile_s": evals[0]["compile_s"] if evals else None}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--modes", nargs="+", default=["early", "loop"], choices=("early", "loop"))
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--limit-s", type=float, default=150.0, help="stop a run at its first evaluation after this")
    p.add_argument("--json", default=None)
    p.add_argument("extra", nargs="*", help="train CLI flags (after --), e.g. -- --preset smoke")
    args = p.parse_args()
    runs = alternating(lambda mode: run_once(mode, args.limit_s, args.extra), args.modes, args.repeats)
    for r in runs:
        print(f"{r['mode']}: " + ", ".join(f"{e['t']:.1f} s {e['grade']}" + (f" (waited {e['waited_s']:.1f} s)"
                                                                           if e["waited_s"] >= 0.05 else "")
                                          for e in r["evaluations"]), flush=True)
    rows = []
    for mode in args.modes:
        mine = [r for r in runs if r["mode"] == mode]
        at = [r["first_s_at"] for r in mine if r["first_s_at"] is not None]

        def each(key, fmt="{:.1f}"):
            return " ".join("-" if r[key] is None else fmt.format(r[key]) for r in mine)
        rows.append({"evaluator compile": mode, "runs": len(mine),
                     "first S since launch s (median)": f"{statistics.median(at):.1f}" if at else "-",
                     "each run": each("first_s_at"), "at evaluation": each("first_s_evaluation", "{}"),
                     "1st evaluation at s": each("first_evaluation_at"), "its wait s": each("first_wait_s"),
                     "evaluator compile s": each("evaluator_compile_s")})
    print(f"\nlaunch to the first grade S: python -m icarus_jax.train {' '.join(args.extra)} (empty cache each run)")
    print_table(rows, list(rows[0]))
    from bench.common import device_info
    write_json(args.json, {"bench": "first_s", "info": device_info(), "args": vars(args), "runs": runs,
                           "python": sys.version})


if __name__ == "__main__":
    main()
