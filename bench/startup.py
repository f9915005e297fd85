"""Launch to first training iteration of `python -m icarus_jax.train`, cold and warm cache.

    python -m bench.startup                       # smoke preset, CPU-sized
    python -m bench.startup --preset default --runs cold warm nocache

Each run is a fresh `python` process running the train CLI's own `main()` (after
`runtime.start_backend()`, which `main()` calls first, so the backend starts beside the imports
as in the CLI), with a few of its
functions wrapped to print a timestamp when they return: imports done, config resolved, env
built, chunk built (its compile starts on a thread here, beside the initial state's), state
initialized (the initial state ready), callbacks ready, first chunk compiled (the first `chunk(ts)`
call returned: compiled, dispatched) and first chunk done (its results ready). The process then
waits for the periodic evaluator's compile (evaluator compiled: a warm run finds it in the cache,
as a second launch of a run that trained does) and stops, unless `--full`. Runs share one fresh compilation
cache directory (`ICARUS_JAX_CACHE`): "cold" starts it empty, "warm" reuses what cold left,
"nocache" runs with `ICARUS_JAX_NO_COMPILE_CACHE=1`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import print_table, write_json

MARK = "@@startup "
EVENTS = ["python up", "imports done", "config resolved", "env built", "chunk built", "state initialized",
          "callbacks ready", "first chunk compiled", "first chunk done", "evaluator compiled", "exit"]

# Runs inside the child: the CLI's main() with timestamps at the stage boundaries.
CHILD = r'''
import json, os, sys, time
from collections import defaultdict
totals = defaultdict(float)  # JAX's own compile-pipeline timers and cache counters, cumulative
def mark(event):
    print("@@startup " + json.dumps({"event": event, "t": time.time(), "jax": dict(totals)}), flush=True)
mark("python up")
try:
    from icarus_jax.runtime import start_backend
except ImportError:  # an earlier commit's code (bench/gpu_session.sh's ab parts)
    start_backend = lambda: None
start_backend()  # as the CLI's main() does first: beside the imports below
from icarus_jax.runtime import configure
configure()
import jax
import jax.monitoring
def _duration(event, secs, **_):
    totals[event.rsplit("/", 1)[-1]] += secs
def _count(event, **_):
    totals[event.rsplit("/", 1)[-1]] += 1
jax.monitoring.register_event_duration_secs_listener(_duration)
jax.monitoring.register_event_listener(_count)
if os.environ.get("STARTUP_PROGRAMS") == "1":
    # JAX's compile log: when each program finished tracing or compiling, and how long it took.
    import logging, re
    done = re.compile(r"Finished (tracing|XLA compilation) (?:of )?(\S+) (?:for jit )?in ([0-9.]+) sec")
    class Programs(logging.Handler):
        def emit(self, record):
            m = done.search(record.getMessage())
            if m and float(m.group(3)) >= 0.1:
                print("@@program " + json.dumps({"t": time.time(), "what": m.group(1), "name": m.group(2),
                                                  "s": float(m.group(3))}), flush=True)
    jax.config.update("jax_log_compiles", True)
    for name in ("jax._src.interpreters.pxla", "jax._src.dispatch", "jax._src.pjit"):
        logger = logging.getLogger(name)
        logger.addHandler(Programs())
        logger.setLevel(logging.DEBUG)
        logger.propagate = False
from icarus_jax.train import cli, loop
mark("imports done")
TRACE = os.environ.get("STARTUP_TRACE")  # a folder: profile from the env's build to the first chunk (jax.profiler)
TRACED = [False]

def after(module, name, event, block=False):
    inner = getattr(module, name)
    def wrapped(*a, **k):
        out = inner(*a, **k)
        if block:
            jax.block_until_ready(out)
        mark(event)
        return out
    setattr(module, name, wrapped)

after(cli, "config_from_args", "config resolved")
if TRACE:  # the trace runs from here (the backend started) to the first chunk's results
    inner_env_for = loop.env_for
    def env_for(*a, **k):
        if not TRACED[0]:
            TRACED[0] = True
            jax.profiler.start_trace(TRACE, create_perfetto_trace=True)
            mark("trace started")
        return inner_env_for(*a, **k)
    loop.env_for = env_for
after(loop, "env_for", "env built")
after(loop, "unalias", "state initialized", block=True)  # the initial state, ready
after(loop, "standard_callbacks", "callbacks ready")
EVALUATORS = []  # compiled before a stopped run exits, so that a warm run finds them in the cache
inner_ahead = loop.compile_evaluator_ahead
def compile_evaluator_ahead(evaluator, *a, **k):
    EVALUATORS.append(evaluator)
    return inner_ahead(evaluator, *a, **k)
loop.compile_evaluator_ahead = compile_evaluator_ahead
make_chunk = loop.make_train_chunk
def make_train_chunk(*a, **k):
    chunk = make_chunk(*a, **k)
    mark("chunk built")
    calls = [0]
    def timed(ts):
        out = chunk(ts)
        if calls[0] == 0:
            mark("first chunk compiled")
            jax.block_until_ready(out)
            mark("first chunk done")
            if TRACE:
                jax.profiler.stop_trace()
            if not FULL:
                for evaluator in EVALUATORS:
                    getattr(evaluator, "wait", lambda: None)()
                mark("evaluator compiled")
                os._exit(0)
        calls[0] += 1
        return out
    for name in ("compile_ahead", "lowered_ahead"):  # what the loop reads of the chunk
        if hasattr(chunk, name):
            setattr(timed, name, getattr(chunk, name))
    return timed
loop.make_train_chunk = make_train_chunk
FULL = os.environ.get("STARTUP_FULL") == "1"
code = cli.main(sys.argv[1:])
mark("exit")
sys.exit(code)
'''


def run_once(label: str, cli_args: list[str], cache_dir: Path, full: bool, programs: bool = False,
             trace: str | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("ICARUS_JAX_NO_COMPILE_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    if trace:
        env["STARTUP_TRACE"] = trace
    env["ICARUS_JAX_CACHE"] = str(cache_dir)
    env["STARTUP_FULL"] = "1" if full else "0"
    env["STARTUP_PROGRAMS"] = "1" if programs else "0"
    if label == "nocache":
        env["ICARUS_JAX_NO_COMPILE_CACHE"] = "1"
    out_dir = tempfile.mkdtemp(prefix=f"startup-{label}-")
    launch = time.time()
    proc = subprocess.run([sys.executable, "-c", CHILD, *cli_args, "--out", os.path.join(out_dir, "run"), "--no-progress"],
                          env=env, capture_output=True, text=True, cwd=os.getcwd())
    end = time.time()
    times = {"launch": launch}
    jax_totals: dict[str, dict] = {}
    program_log = []
    for line in proc.stdout.splitlines():
        if line.startswith("@@program "):
            ev = json.loads(line[len("@@program "):])
            program_log.append({**ev, "t": ev["t"] - launch})
        if line.startswith(MARK):
            ev = json.loads(line[len(MARK):])
            times[ev["event"]] = ev["t"]
            jax_totals[ev["event"]] = ev.get("jax", {})
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-3000:] + proc.stderr[-3000:])
        raise SystemExit(f"{label} run failed (exit {proc.returncode})")
    times.setdefault("exit", end)
    return {"label": label, "since_launch_s": {k: v - launch for k, v in times.items() if k != "launch"},
            "jax": jax_totals, "programs": program_log, "wall_s": end - launch, "cache_files": sum(1 for _ in cache_dir.rglob("*") if _.is_file())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="smoke")
    p.add_argument("--runs", nargs="+", default=["cold", "warm"], choices=("cold", "warm", "nocache"))
    p.add_argument("--full", action="store_true", help="let each run train to the end")
    p.add_argument("--programs", action="store_true",
                   help="also list every program traced or compiled in 0.1 s or more: when it finished, how long it took")
    p.add_argument("--trace-first-call", metavar="DIR",
                   help="profile each warm run from the env's build to the first chunk's results (jax.profiler, "
                        "every thread) into DIR/<run> and summarize it: the device's kernels, the host's longest events")
    p.add_argument("--json", default=None)
    p.add_argument("extra", nargs="*", help="more train CLI flags (after --), e.g. -- --num-envs 128")
    args = p.parse_args()
    cli_args = ["--preset", args.preset, *args.extra]
    cache_dir = Path(tempfile.mkdtemp(prefix="startup-cache-"))
    results = []
    traces = {}  # run name -> (its result, its trace summary)
    for i, label in enumerate(args.runs):
        trace = os.path.join(args.trace_first_call, f"{label}{i}") if args.trace_first_call and label == "warm" else None
        r = run_once(label, cli_args, cache_dir, args.full, args.programs, trace)
        results.append(r)
        print(f"{label}: {r['wall_s']:.1f} s, cache holds {r['cache_files']} files", flush=True)
        if trace:
            from bench.profile_step import trace_summary
            traces[f"{label}{i}"] = (r, trace_summary(trace, top=80))
    rows = []
    for ev in EVENTS:
        row = {"stage done": ev}
        for r in results:
            t = r["since_launch_s"].get(ev)
            row[f"{r['label']} s"] = None if t is None else f"{t:.2f}"
        rows.append(row)
    # Stage durations: the time each stage itself took (from the previous mark).
    for r in results:
        prev = 0.0
        for row, ev in zip(rows, EVENTS):
            t = r["since_launch_s"].get(ev)
            row[f"{r['label']} +s"] = None if t is None else f"{t - prev:.2f}"
            prev = t if t is not None else prev
    print(f"\nlaunch to first training iteration: python -m icarus_jax.train {' '.join(cli_args)} "
          f"(seconds since launch, and +s for the stage itself)")
    cols = ["stage done"] + [f"{r['label']} s" for r in results] + [f"{r['label']} +s" for r in results]
    print_table(rows, cols)
    # Where each run's time went inside JAX, up to the first chunk's results: tracing to a jaxpr,
    # lowering to MLIR, XLA compilation (cache misses), reading compiled programs from the cache.
    jrows = []
    for r in results:
        t = r["jax"].get("first chunk done") or r["jax"].get("exit") or {}
        jrows.append({"run": r["label"], "trace s": f"{t.get('jaxpr_trace_duration', 0):.2f}",
                      "lower s": f"{t.get('jaxpr_to_mlir_module_duration', 0):.2f}",
                      "compile s": f"{t.get('backend_compile_duration', 0):.2f}",
                      "cache read s": f"{t.get('cache_retrieval_time_sec', 0):.2f}",
                      "cache hits": int(t.get("cache_hits", 0)), "cache misses": int(t.get("cache_misses", 0))})
    print("\ninside JAX, launch to the first chunk's results (summed over every program)")
    print_table(jrows, list(jrows[0]))
    for r in results if args.programs else []:
        print(f"\n{r['label']}: programs traced or XLA-compiled in 0.1 s or more (s since launch when done)")
        print_table([{"done at s": f"{e['t']:.2f}", "started at s": f"{e['t'] - e['s']:.2f}", "what": e["what"],
                      "program": e["name"], "took s": f"{e['s']:.2f}"} for e in r["programs"]],
                    ["done at s", "started at s", "what", "program", "took s"])
    from bench.profile_step import print_trace_summary
    for name, (r, summary) in traces.items():
        t = r["since_launch_s"]
        print(f"\n{name}: traced from {t.get('trace started', 0):.2f} s to "
              f"{t.get('first chunk done', 0):.2f} s since launch")
        print_trace_summary(summary, host=True)
    from bench.common import device_info
    write_json(args.json, {"bench": "startup", "info": device_info(), "args": vars(args), "runs": results,
                           "first_call_traces": {name: summary for name, (_, summary) in traces.items()}})


if __name__ == "__main__":
    main()
