"""Where one training iteration's time goes: each part of the fused train step timed on its own.

    python -m bench.profile_step                                # default GPU preset sizes
    python -m bench.profile_step --envs 64 --unroll 8 --hidden 64 64   # a CPU smoke run
    python -m bench.profile_step --trace /tmp/trace --xla-dump /tmp/xla

Every part is its own jitted function at the iteration's batch size, timed as the median of
repeated calls after a warm-up call (compile excluded; all parts timed in turns, so load from
other work hits them alike), and compared with the whole fused iteration (train/step.py's chunk). The parts:

  physics        `Drone.control_step` (its 4 physics substeps) vmapped over the envs, x unroll
  env logic      the training batch's step (envs/wrappers.py AutoResetWrapper) with the physics
                 replaced by a no-op: motor/wind bookkeeping, gate events, rewards, observation
                 and the pool auto-reset, x unroll (plus the iteration's one pool refresh)
  env step       (with --env-step) the whole batch step, x unroll: a check on the two above
  pool refresh   the once-per-iteration draw of the reset pool (num_envs / 4 new starts)
  reset          one `env.reset` of every env (new course, wind, dynamics, observation): what
                 the old env built at every step for every env; shown for comparison
  policy         policy MLP forward + Gaussian sampling + log-prob, x unroll
  value          value MLP forward on unroll x envs observations; the step does it twice
                 (rollout values and the bootstrap values of the final observations)
  gae            advantages and targets over (unroll, envs)
  ppo update     all epochs x minibatches of the PPO update on a fixed batch
  curriculum     the curriculum scan over the iteration's (unroll, envs) episode outcomes

With --trace the fused chunk's profile is written for TensorBoard/Perfetto and summarized here:
per device stream, the kernels' busy share of the traced span, the gaps between kernels, and the
kernels that took the most time (on a GPU, whether the iteration waits on kernels or on launches).

"share" is each part's time per iteration over the fused iteration's. `--clock cpu` times by
this process's CPU time instead of wall time: steadier on a CPU shared with other work (on a
GPU keep wall time). Compiled programs go to the persistent compilation cache
(icarus_jax.runtime), so a second run starts much faster. The parts run apart lose
the fusion and overlap the fused program has, so they need not add up to exactly 100%.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from typing import Any, Callable

from bench.common import add_optimizer_flag, add_threefry_flag, apply_optimizer, apply_threefry, device_info, print_table, write_json


def _args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="default", help="the config these sizes override")
    p.add_argument("--envs", type=int, default=None, help="num_envs (default: the preset's)")
    p.add_argument("--unroll", type=int, default=None, help="unroll_length (default: the preset's)")
    p.add_argument("--minibatches", type=int, default=None, help="num_minibatches (default: the preset's)")
    p.add_argument("--epochs", type=int, default=None, help="update_epochs (default: the preset's)")
    p.add_argument("--hidden", type=int, nargs="+", default=None, help="hidden widths (default: the preset's)")
    p.add_argument("--chunk", type=int, default=2, help="iterations per fused call timed")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per part (median)")
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                   help="wall time, or this process's CPU time (steadier on a shared CPU)")
    p.add_argument("--env-step", action="store_true", help="also time the whole env.step (one more env compile)")
    p.add_argument("--trace", metavar="DIR", help="write a jax.profiler trace of one fused chunk (TensorBoard)")
    p.add_argument("--xla-dump", metavar="DIR", help="dump the fused chunk's HLO (XLA_FLAGS=--xla_dump_to)")
    add_threefry_flag(p)
    add_optimizer_flag(p)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    apply_threefry(args)
    apply_optimizer(args)
    return args


CLOCK: Callable[[], float] = time.perf_counter


def _first_call_s(fn: Callable[[], Any]) -> float:
    """Wall time of the first call (trace, compile, run). `fn` blocks."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _round_robin_ms(fns: list[Callable[[], Any]], repeats: int) -> list[float]:
    """Median ms per call of each fn, timed in turns (`repeats` rounds): other load hits all alike."""
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, ts in zip(fns, times):
            t0 = CLOCK()
            fn()
            ts.append(CLOCK() - t0)
    return [1e3 * statistics.median(ts) for ts in times]


def main() -> None:
    global CLOCK
    args = _args()
    if args.clock == "cpu":
        CLOCK = time.process_time
    if args.xla_dump:
        # Before the backend starts; only the fused chunk's module ("jit_chunk").
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_dump_to={args.xla_dump} --xla_dump_hlo_module_re=.*jit_chunk.*").strip()
    from icarus_jax.runtime import configure
    configure()
    import jax
    import jax.numpy as jnp

    from icarus_jax.config import PRESETS
    from icarus_jax.envs.curriculum import update_curriculum
    from icarus_jax.envs.drone import DynamicsScale
    from icarus_jax.train.gae import compute_gae
    from icarus_jax.train.loop import env_for
    from icarus_jax.train.losses import Batch
    from icarus_jax.train.networks import sample_action
    from icarus_jax.train.step import batch_env, build, init_train_state, make_ppo_update, make_train_chunk, unalias

    base = PRESETS[args.preset]
    overrides = {k: v for k, v in dict(num_envs=args.envs, unroll_length=args.unroll,
                                       num_minibatches=args.minibatches, update_epochs=args.epochs,
                                       hidden=tuple(args.hidden) if args.hidden else None).items() if v is not None}
    cfg = dataclasses.replace(base, iterations_per_chunk=args.chunk, **overrides).validate()
    B, U, n = cfg.num_envs, cfg.unroll_length, cfg.steps_per_iteration
    env = env_for(cfg)
    ts = init_train_state(cfg, env)
    nets, optimizer = build(cfg, env)
    params = ts.params
    key = jax.random.PRNGKey(1)
    state0 = ts.env_state
    rows: list[dict] = []
    calls_of: list[Callable[[], Any]] = []

    def add(part: str, calls: int, fn: Callable[[], Any]) -> None:
        first = _first_call_s(fn)
        rows.append({"part": part, "calls_per_iter": calls, "first_call_s": first})
        calls_of.append(fn)
        print(f"  compiled {part:<12} (first call {first:.1f} s)", flush=True)

    def blocking(jitted, *xs):
        return lambda: jax.block_until_ready(jitted(*xs))

    def random_actions(k):
        return jax.random.uniform(k, (B, env.action_size), minval=-1.0, maxval=1.0)

    print(f"profiling {B} envs x {U} steps, {cfg.num_minibatches} minibatches x {cfg.update_epochs} epochs, "
          f"hidden {cfg.hidden} on {jax.default_backend()}", flush=True)

    # -- physics alone -------------------------------------------------------------------
    control = jax.vmap(env.drone.control_step)

    @jax.jit
    def physics(data, thrust, key):
        def body(c, k):
            d, t = c
            d, t = control(d, t, random_actions(k), jnp.zeros((B, 3)), DynamicsScale(
                mass=jnp.ones(B), thrust=jnp.ones(B), drag=jnp.ones(B)))
            return (d, t), None
        return jax.lax.scan(body, (data, thrust), jax.random.split(key, U))[0]

    race = state0.info["race"]
    add("physics", 1, blocking(physics, state0.pipeline_state, race.motor_thrust, key))

    # -- env logic without physics, and the whole env step ------------------------------------
    def rollout_fn(e):
        # The training batch: the pool auto-reset, its pool redrawn once per iteration.
        batch = batch_env(cfg, e)

        @jax.jit
        def run(s, key):
            s = batch.refresh(s, 0, 0.0)
            return jax.lax.scan(lambda s, k: (batch.step(s, random_actions(k)), None), s, jax.random.split(key, U))[0]
        return run

    bare = env_for(cfg)
    bare.drone.control_step = lambda data, thrust, action, wind, scale: (data, thrust)
    add("env logic", 1, blocking(rollout_fn(bare), state0, key))
    if args.env_step:
        add("env step", 1, blocking(rollout_fn(env), state0, key))
    train_batch = batch_env(cfg, env)
    add("pool refresh", 1, blocking(jax.jit(lambda s: train_batch.refresh(s, 0, 0.0)), state0))
    add("reset", 1, blocking(jax.jit(jax.vmap(env.reset)), jax.random.split(key, B)))

    # -- networks, GAE, update, curriculum on stand-in data of the iteration's shapes -----------
    k_obs, k_r, k_d, k_u = jax.random.split(key, 4)
    obs = jax.random.normal(k_obs, (U, B, env.observation_size))

    @jax.jit
    def policy(params, obs, key):
        return jax.lax.scan(lambda c, xs: (c, sample_action(nets, params, xs[0], xs[1])), 0,
                            (obs, jax.random.split(key, U)))[1]

    add("policy", 1, blocking(policy, params, obs, key))
    add("value", 2, blocking(jax.jit(nets.value_fn), params, obs))

    reward = jax.random.normal(k_r, (U, B))
    value = jax.random.normal(k_r, (U, B))
    done = (jax.random.uniform(k_d, (U, B)) < 0.01).astype(jnp.float32)
    truncation = done * (jax.random.uniform(k_u, (U, B)) < 0.2)
    add("gae", 1, blocking(jax.jit(lambda *xs: compute_gae(*xs, cfg.gamma, cfg.gae_lambda)),
                           reward, value, value, done, truncation))

    # The update as train/step.py runs it (its own function): per epoch a permutation, then a
    # scan of minibatch gradient steps.
    ppo_update = make_ppo_update(cfg, nets, optimizer)

    @jax.jit
    def update(params, opt_state, key, batch):
        return ppo_update(params, opt_state, key, batch)[:2]

    flat = obs.reshape(n, -1)
    batch = Batch(obs=flat, u=jax.random.normal(k_u, (n, env.action_size)), log_prob=jax.random.normal(k_r, (n,)),
                  advantage=reward.reshape(n), target=value.reshape(n))
    add("ppo update", 1, blocking(update, params, ts.opt_state, key, batch))

    table = env.table
    success = done > 0
    stage = jnp.zeros((U, B), jnp.int32)

    @jax.jit
    def curriculum(cur, done, success, stage):
        return jax.lax.scan(lambda c, xs: (update_curriculum(c, table, xs[0] > 0, xs[1], episode_stage=xs[2]), None),
                            cur, (done, success, stage))[0]

    add("curriculum", 1, blocking(curriculum, ts.curriculum, done, success, stage))

    # -- the whole fused iteration ------------------------------------------------------------
    chunk = make_train_chunk(cfg, env, iterations=args.chunk)
    holder = {"ts": unalias(ts)}  # its own buffers: the chunk donates them, the parts keep theirs

    def fused():
        holder["ts"], metrics = chunk(holder["ts"])
        jax.block_until_ready(metrics)

    first = _first_call_s(fused)
    print(f"  compiled {'fused':<12} (first call {first:.1f} s); timing all in turns", flush=True)
    *per_call, fused_ms = _round_robin_ms([*calls_of, fused], args.repeats)
    for r, ms in zip(rows, per_call):
        r["ms_per_call"], r["ms_per_iter"] = ms, ms * r["calls_per_iter"]
    whole = fused_ms / args.chunk
    if args.trace:
        summary = profile_call(args.trace, fused)
        print(f"trace of one {args.chunk}-iteration chunk in {args.trace} (tensorboard --logdir {args.trace})")
        print_trace_summary(summary)

    for r in rows:
        r["share"] = f"{100 * r['ms_per_iter'] / whole:.1f}%"
    parts = ("physics", "env logic", "policy", "value", "gae", "ppo update", "curriculum")
    summed = sum(r["ms_per_iter"] for r in rows if r["part"] in parts)
    rows.append({"part": "sum of parts", "ms_per_iter": summed, "share": f"{100 * summed / whole:.1f}%",
                 "calls_per_iter": None, "ms_per_call": None, "first_call_s": None})
    rows.append({"part": "fused iteration", "calls_per_iter": 1, "ms_per_call": whole, "ms_per_iter": whole,
                 "share": "100%", "first_call_s": first})
    info = device_info()
    print(f"\none training iteration = {B:,} envs x {U} steps = {n:,} env steps, then "
          f"{cfg.update_epochs} epochs x {cfg.num_minibatches} minibatches of {cfg.minibatch_size:,}; "
          f"hidden {cfg.hidden}")
    print(f"{info['device']} ({info['backend']}), jax {info['jax']}, mujoco {info['mujoco']}; "
          f"median of {args.repeats} calls, {args.clock} clock; fused: {n / (whole / 1e3):,.0f} env steps/s")
    _print(rows)
    print("sum of parts = physics + env logic + policy + 2 x value + gae + ppo update + curriculum "
          "(reset is a check, inside env logic today; with --env-step, env step ~ physics + env logic)")
    write_json(args.json, {"bench": "profile_step", "info": info, "args": vars(args),
                           "config": cfg.to_json(), "rows": rows})


def profile_call(trace_dir: str, fn: Callable[[], Any], top: int = 25) -> dict:
    """`fn()` once under JAX's profiler (a Perfetto trace in `trace_dir`), and its `trace_summary`."""
    import jax
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        fn()
    return trace_summary(trace_dir, top)


def trace_summary(trace_dir: str, top: int = 25) -> dict:
    """The newest Perfetto trace under `trace_dir`, summarized: for each device stream (processes
    named for a GPU/TPU device), its kernel count, traced span, busy time, gap quantiles and the
    `top` kernels by total time; and the host's `top` events by total time."""
    import collections
    import glob
    import gzip
    import json

    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True), key=os.path.getmtime)
    if not paths:
        raise FileNotFoundError(f"{trace_dir}: no *.trace.json.gz (written by create_perfetto_trace)")
    with gzip.open(paths[-1], "rt") as f:
        doc = json.load(f)
    events = doc["traceEvents"] if isinstance(doc, dict) else doc
    process = {e["pid"]: e.get("args", {}).get("name", "") for e in events
               if e.get("ph") == "M" and e.get("name") == "process_name"}
    thread = {(e["pid"], e.get("tid")): e.get("args", {}).get("name", "") for e in events
              if e.get("ph") == "M" and e.get("name") == "thread_name"}
    is_device = lambda pid: any(k in process.get(pid, "").lower() for k in ("gpu", "tpu", "/device:"))  # noqa: E731

    def totals(es):
        t = collections.defaultdict(lambda: [0, 0.0])
        for e in es:
            t[e["name"]][0] += 1
            t[e["name"]][1] += e.get("dur", 0.0)
        return [{"name": n, "count": c, "ms": us / 1e3} for n, (c, us) in sorted(t.items(), key=lambda kv: -kv[1][1])[:top]]

    spans = [e for e in events if e.get("ph") == "X"]
    streams = collections.defaultdict(list)
    for e in spans:
        if is_device(e["pid"]):
            streams[(e["pid"], e.get("tid"))].append(e)
    out = {"file": paths[-1], "streams": [], "host_top": totals([e for e in spans if not is_device(e["pid"])])}
    for key, es in sorted(streams.items(), key=lambda kv: -len(kv[1])):
        es.sort(key=lambda e: e["ts"])
        span = es[-1]["ts"] + es[-1].get("dur", 0.0) - es[0]["ts"]
        busy = sum(e.get("dur", 0.0) for e in es)
        gaps = sorted(max(0.0, b["ts"] - (a["ts"] + a.get("dur", 0.0))) for a, b in zip(es, es[1:]))
        q = lambda x: gaps[min(len(gaps) - 1, int(x * len(gaps)))] if gaps else 0.0  # noqa: E731
        out["streams"].append({"process": process.get(key[0], ""), "thread": thread.get(key, ""), "kernels": len(es),
                               "span_ms": span / 1e3, "busy_ms": busy / 1e3, "busy_share": busy / span if span else 0.0,
                               "gap_median_us": q(0.5), "gap_p90_us": q(0.9), "top": totals(es)})
    return out


def print_trace_summary(summary: dict, host: bool = False) -> None:
    """The summary's device streams; the host's events too with `host` (or when it has no device)."""
    print(f"\ntrace summary ({summary['file']})")
    if not summary["streams"]:
        print("no device streams in the trace (a CPU run): the host's events")
    for s in summary["streams"]:
        print(f"{s['process']} / {s['thread']}: {s['kernels']} kernels, span {s['span_ms']:.2f} ms, busy "
              f"{s['busy_ms']:.2f} ms ({100 * s['busy_share']:.0f}%), gaps median {s['gap_median_us']:.1f} us, "
              f"p90 {s['gap_p90_us']:.1f} us")
        print_table([{"ms": f"{k['ms']:.3f}", "count": k["count"], "kernel": k["name"][:100]} for k in s["top"]],
                    ["ms", "count", "kernel"])
    if host or not summary["streams"]:
        print("the host's events by total time (nested events count in each)")
        print_table([{"ms": f"{k['ms']:.3f}", "count": k["count"], "event": k["name"][:100]} for k in summary["host_top"]],
                    ["ms", "count", "event"])


def _print(rows: list[dict]) -> None:
    shown = [{"part": r["part"], "x per iter": r["calls_per_iter"],
              "ms per call": None if r["ms_per_call"] is None else f"{r['ms_per_call']:.3f}",
              "ms per iter": f"{r['ms_per_iter']:.3f}", "share": r["share"]} for r in rows]
    print_table(shown, ["part", "x per iter", "ms per call", "ms per iter", "share"])


if __name__ == "__main__":
    main()
