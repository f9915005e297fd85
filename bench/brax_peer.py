"""Peer benchmark: the same racing env trained by Brax's PPO and by icarus_jax, matched settings,
same env steps, one process; reports env steps/s, start-up and wall-clock to a stage-0 success rate.

    python bench/brax_peer.py --num-envs 8192 --steps 40000000 --json peer.json      # a GPU
    python bench/brax_peer.py --num-envs 64 --unroll 16 --steps 16384 --hidden 64 --chunks 4   # CPU smoke

How each side is timed. Both runs are split into `--chunks` equal parts (icarus: one compiled chunk
of iterations per part; Brax: one `training_epoch` per part, through `num_evals = chunks + 1`).
Steady-state steps/s is (steps of parts 2..N) / (their wall time), so compiling and the first part
are left out; start-up is launch -> end of part 1 less one steady part, i.e. the time spent before
training proper (Brax: env wrap, reset, network init, the pmapped epoch's compile; icarus: state init
and the chunk's compile, which is also timed on its own). Brax's timestamps come from its
`progress_fn` (called at each epoch's end, after brax blocks on the epoch's metrics). Wall-clock
to target counts from launch (compile included) to the first point where the rolling success rate
over the last 100 finished training episodes reaches `--target-success` (icarus: its curriculum
window, computed inside the compiled step, iterations placed evenly within their chunk; Brax: its
training-metrics logger, whose buffer also holds the last 100 episodes). That logger is a host
callback every iteration and slows Brax several-fold, so by default (`--brax-curve separate`) Brax
runs twice with the same seed: a timed run without it, and a logged run whose success-against-
env-steps curve is placed on the timed run's clock (the callback does not change the arithmetic).

What is matched: num_envs, unroll_length, minibatches (Brax's batch_size = num_envs/minibatches
trajectories of unroll_length, so a minibatch holds the same number of transitions), epochs, lr,
gamma, lambda, clip, entropy, value coefficient, grad-norm clip, advantage normalization, the MLP
widths with tanh, tanh-squashed Gaussian actions, no observation normalization (ours is fixed
inside the env), seed. What is not (each trainer's own design): Brax's squashed policy has a
state-dependent std (softplus of half the last layer) and lecun_uniform init, ours a
state-independent log-std from exp(init_log_std) and orthogonal init with a 0.01 mean layer (it
starts near hover); Brax computes GAE per minibatch with the current value net and zeroes the
advantage at truncations, icarus computes GAE once per iteration and bootstraps truncations from
the pre-reset observation; Brax's minibatches are whole trajectories, ours shuffled transitions;
Brax's entropy is a sampled tanh-corrected estimate, ours the pre-squash Gaussian's.

The env is not told Brax's progress: its speed scheduler (`info["speed_progress"]`) and stage
stay at 0 under Brax, while icarus's curriculum moves them. `--scheduler frozen` (the default)
sets each stage's scheduler targets to its entry values so both trainers face the same MDP.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import platform
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from icarus_jax.envs import make_env
from icarus_jax.envs.stages import STAGE_SETS, StageConfig

from icarus_jax.config import TrainConfig

TRAINERS = ("icarus", "brax")


# -- setup ---------------------------------------------------------------------------------------
def ensure_device_put_replicated() -> bool:
    """Brax 0.14.2 calls `jax.device_put_replicated`, which current jax removed (google/brax#671).
    Install a stand-in (a stacked copy per device, sharded over a leading axis) only if it is
    missing; returns whether one was installed."""
    if hasattr(jax, "device_put_replicated"):
        return False

    def device_put_replicated(x, devices):
        devices = list(devices)
        # The axis is named as Brax's pmap axis ("i"): jax's pmap keys its cache on the input's
        # mesh, and a differently named one makes the second training epoch compile again.
        mesh = jax.sharding.Mesh(np.array(devices), ("i",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("i"))

        def put(leaf):
            leaf = np.asarray(leaf)
            return jax.device_put(np.stack([leaf] * len(devices)), sharding)

        return jax.tree_util.tree_map(put, x)

    jax.device_put_replicated = device_put_replicated
    return True


def parse_hidden(text: str) -> tuple[int, ...]:
    """'256' -> (256, 256); '128,128,64' -> (128, 128, 64)."""
    widths = tuple(int(w) for w in text.split(",") if w.strip())
    if not widths or any(w < 1 for w in widths):
        raise argparse.ArgumentTypeError(f"--hidden {text!r}: one width or a comma list of widths")
    return widths * 2 if len(widths) == 1 else widths


def frozen_scheduler(stages: tuple[StageConfig, ...]) -> tuple[StageConfig, ...]:
    """Each stage with its speed scheduler pinned at the entry values (a no-op scheduler)."""
    return tuple(dataclasses.replace(
        s, gate_time_budget_target=s.gate_time_budget_entry, w_vel_align_target=s.w_vel_align_entry,
        speed_entry_fraction=1.0) for s in stages)


def build_plan(args) -> tuple[TrainConfig, int, int]:
    """The matched TrainConfig, the number of parts and iterations per part (equal for both)."""
    steps_per_iteration = args.num_envs * args.unroll
    iterations = max(1, math.ceil(args.steps / steps_per_iteration))
    chunks = max(1, min(args.chunks, iterations))
    per_chunk = math.ceil(iterations / chunks)
    config = TrainConfig(
        total_steps=chunks * per_chunk * steps_per_iteration, seed=args.seed, num_envs=args.num_envs,
        stages=args.stages, max_episode_steps=args.max_episode_steps, unroll_length=args.unroll,
        num_minibatches=args.minibatches, update_epochs=args.epochs, learning_rate=args.lr,
        lr_schedule="constant", gamma=args.gamma, gae_lambda=args.gae_lambda, clip_eps=args.clip,
        ent_coef=args.ent, vf_coef=args.vf_coef, max_grad_norm=args.max_grad_norm,
        hidden=args.hidden, init_log_std=args.init_log_std, reward_scale=1.0,
        normalize_advantage=True, iterations_per_chunk=per_chunk, eval_every_chunks=0)
    config.validate()
    if args.num_envs % args.minibatches:
        raise SystemExit(f"--num-envs {args.num_envs} must be a multiple of --minibatches "
                         f"{args.minibatches} (Brax's minibatches are whole trajectories)")
    return config, chunks, per_chunk


# -- timing summaries ----------------------------------------------------------------------------
def summarize(points: list[tuple[float, float]], t_launch: float) -> dict[str, Any]:
    """Throughput and start-up from (time, env_steps) at the end of each part."""
    times = np.array([t - t_launch for t, _ in points])
    steps = np.array([s for _, s in points], dtype=np.float64)
    out: dict[str, Any] = {"parts": len(points), "env_steps": float(steps[-1]),
                           "total_wall_s": float(times[-1]), "first_part_done_s": float(times[0])}
    if len(points) >= 2:
        durations = np.diff(times)
        part_steps = np.diff(steps)
        out["steady_env_steps_per_s"] = float(part_steps.sum() / durations.sum())
        out["median_part_env_steps_per_s"] = float(np.median(part_steps / durations))
        out["startup_s"] = float(times[0] - np.median(durations))
    else:
        out["steady_env_steps_per_s"] = None
        out["median_part_env_steps_per_s"] = None
        out["startup_s"] = None
    return out


def first_reaching(curve: list[dict], key: str, target: float | None) -> dict | None:
    if target is None:
        return None
    for point in curve:
        if point.get(key) is not None and point[key] >= target:
            return {"wall_s": point["wall_s"], "env_steps": point["env_steps"], key: point[key]}
    return None


def finish(result: dict, curve: list[dict], args) -> dict:
    result["curve"] = curve
    result["to_target_success"] = first_reaching(curve, "success_rate", args.target_success)
    result["to_target_gates"] = first_reaching(curve, "gates_passed", args.target_gates)
    rates = [p["success_rate"] for p in curve if p.get("success_rate") is not None]
    gates = [p["gates_passed"] for p in curve if p.get("gates_passed") is not None]
    result["final_success_rate"] = rates[-1] if rates else None
    result["best_success_rate"] = max(rates) if rates else None
    result["final_gates_passed"] = gates[-1] if gates else None
    return result


# -- icarus_jax ----------------------------------------------------------------------------------
def run_icarus(config: TrainConfig, env, chunks: int, per_chunk: int, args) -> dict:
    from icarus_jax.train.step import init_train_state, make_train_chunk

    t_launch = time.perf_counter()
    ts = init_train_state(config, env)
    jax.block_until_ready(ts)
    init_s = time.perf_counter() - t_launch
    chunk = make_train_chunk(config, env, iterations=per_chunk)
    t0 = time.perf_counter()
    # The chunk's own function, compiled ahead of time so that compiling is timed apart from
    # training (the train CLI's program object compiles on its first call).
    compiled = jax.jit(chunk.fn, donate_argnums=0).lower(ts).compile()
    compile_s = time.perf_counter() - t0

    points, curve = [], []
    spi = config.steps_per_iteration
    for c in range(chunks):
        t_start = time.perf_counter()
        ts, metrics = compiled(ts)
        metrics = jax.device_get(metrics)  # blocks until the chunk is done
        t_end = time.perf_counter()
        points.append((t_end, float((c + 1) * per_chunk * spi)))
        episodes = np.asarray(metrics["episodes"])
        for i in range(per_chunk):
            # Iterations inside a chunk are not timed one by one: spread the chunk's time evenly.
            t_i = t_start + (t_end - t_start) * (i + 1) / per_chunk
            curve.append({
                "wall_s": t_i - t_launch, "env_steps": float((c * per_chunk + i + 1) * spi),
                "success_rate": float(metrics["curriculum/success_rate"][i]),
                "gates_passed": float(metrics["episode/gates_passed"][i]) if episodes[i] > 0 else None,
                "episodes": float(episodes[i])})
        if not np.all(np.asarray(metrics["health/finite"]) > 0):
            print("icarus: non-finite loss or parameters; stopping", file=sys.stderr)
            break
        if args.verbose:
            print(f"[icarus] part {c + 1}/{chunks}: {points[-1][1]:.0f} steps at "
                  f"{t_end - t_launch:.1f}s, success {curve[-1]['success_rate']:.3f}", flush=True)
    result = {"init_s": init_s, "compile_s": compile_s, **summarize(points, t_launch)}
    result["stage"] = int(ts.curriculum.stage)
    return finish(result, curve, args)


# -- Brax PPO ------------------------------------------------------------------------------------
def brax_env(env, episode_log: bool, num_envs: int, refresh_every: int):
    """Our env as Brax sees it (`wrap_env=False`): the batched `AutoResetWrapper` that icarus
    trains, so finished episodes restart from a pool of fresh starts (Brax's own AutoResetWrapper
    would replay one cached first state). Brax's trainer knows nothing of the pool, so
    `PeriodicRefresh` redraws it every `refresh_every` env steps (one Brax iteration: batch_size x
    minibatches = num_envs trajectories of one unroll) at the pool's stage and scheduler
    progress 0. Brax's rollout reads `info["truncation"]`, `info["episode_done"]` and
    `info["episode_metrics"]`, which the env provides; with `episode_log`, each episode's success
    and gates passed join `episode_metrics`, which Brax's training logger averages over the last
    100 finished episodes."""
    from brax.envs.base import Wrapper

    from icarus_jax.envs.wrappers import AutoResetWrapper, PeriodicRefresh, default_pool_size

    class EpisodeLog(Wrapper):
        def reset(self, rng):
            return self._add(self.env.reset(rng))

        def step(self, state, action):
            return self._add(self.env.step(state, action))

        @staticmethod
        def _add(state):
            info = dict(state.info)
            metrics = dict(info["episode_metrics"])
            metrics["success"] = info["outcome"].success.astype(jnp.float32)
            metrics["gates_passed"] = info["outcome"].gates_passed.astype(jnp.float32)
            info["episode_metrics"] = metrics
            return state.replace(info=info)

    batched = PeriodicRefresh(AutoResetWrapper(env, default_pool_size(num_envs, refresh_every)), refresh_every)
    return EpisodeLog(batched) if episode_log else batched


def brax_network_factory(config: TrainConfig):
    """Brax's PPO networks with our widths and activation. Brax's tanh-squashed policy (its default,
    and the squash we use) is one MLP whose last layer gives both the mean and a state-dependent
    std (softplus + 0.001); its std and init options apply only to the unsquashed 'normal'
    policy, so Brax keeps its own init (lecun_uniform) here."""
    import flax.linen as nn
    from brax.training.agents.ppo import networks as ppo_networks

    return functools.partial(
        ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=tuple(config.hidden),
        value_hidden_layer_sizes=tuple(config.hidden), activation=nn.tanh,
        distribution_type="tanh_normal")


def run_brax(config: TrainConfig, env, chunks: int, per_chunk: int, args, episode_log: bool) -> dict:
    """One `brax.training.agents.ppo.train` run; with `episode_log`, Brax's training-metrics logger
    (a host callback every iteration) records the rolling success rate against env steps."""
    from brax.training.agents.ppo import train as ppo

    wrapped = brax_env(env, episode_log, config.num_envs, config.unroll_length)
    points, curve, epoch_sps = [], [], []
    tag = "brax+log" if episode_log else "brax"
    t_launch = time.perf_counter()

    def progress_fn(step: int, metrics: dict) -> None:
        now = time.perf_counter()
        if "training/sps" in metrics:  # the end of a training epoch (one part)
            points.append((now, float(step)))
            epoch_sps.append(float(metrics["training/sps"]))
            if args.verbose:
                print(f"[{tag}] part {len(points)}/{chunks}: {step} steps at {now - t_launch:.1f}s",
                      flush=True)
        elif "episode/success" in metrics:  # the training-metrics logger, once per iteration
            curve.append({"wall_s": now - t_launch, "env_steps": float(step),
                          "success_rate": float(metrics["episode/success"]),
                          "gates_passed": float(metrics["episode/gates_passed"])})

    ppo.train(
        # One device, as icarus runs here (its config's devices="1").
        environment=wrapped, num_timesteps=config.total_steps, max_devices_per_host=1, wrap_env=False,
        num_envs=config.num_envs, episode_length=config.max_episode_steps,
        learning_rate=config.learning_rate, entropy_cost=config.ent_coef,
        discounting=config.gamma, unroll_length=config.unroll_length,
        batch_size=config.num_envs // config.num_minibatches,
        num_minibatches=config.num_minibatches, num_updates_per_batch=config.update_epochs,
        normalize_observations=False, reward_scaling=config.reward_scale,
        clipping_epsilon=config.clip_eps, gae_lambda=config.gae_lambda,
        max_grad_norm=config.max_grad_norm, normalize_advantage=config.normalize_advantage,
        vf_loss_coefficient=config.vf_coef, network_factory=brax_network_factory(config),
        seed=config.seed, num_evals=chunks + 1, run_evals=False, eval_env=wrapped,
        log_training_metrics=episode_log,
        training_metrics_steps=config.steps_per_iteration if episode_log else None,
        progress_fn=progress_fn)
    t_end = time.perf_counter()
    if not points:
        raise RuntimeError("brax ran no training epoch (no progress_fn call with training/sps)")
    return {**summarize(points, t_launch), "return_s": t_end - t_launch, "brax_epoch_sps": epoch_sps,
            "episode_log": episode_log, "part_ends": [(t - t_launch, n) for t, n in points],
            "curve": curve}


def wall_at(timing: dict, env_steps: float) -> float:
    """Wall-clock from launch at which a timed run had done `env_steps`: linear between part ends,
    training starting at the end of start-up."""
    t0 = timing["startup_s"] if timing["startup_s"] is not None else 0.0
    times = [t0] + [t for t, _ in timing["part_ends"]]
    steps = [0.0] + [n for _, n in timing["part_ends"]]
    return float(np.interp(env_steps, steps, times))


def run_brax_peer(config: TrainConfig, env, chunks: int, per_chunk: int, args) -> dict:
    """Brax as `--brax-curve` says: `separate` times a run without the logger and takes the success
    curve (success against env steps) from a second, logged run of the same seed, placing it on the
    timed run's clock; `inline` uses one logged run for both; `off` one run and no curve."""
    mode = args.brax_curve
    timed = run_brax(config, env, chunks, per_chunk, args, episode_log=(mode == "inline"))
    if mode == "separate":
        print("running brax again with its training-metrics logger, for the success curve ...",
              flush=True)
        logged = run_brax(config, env, chunks, per_chunk, args, episode_log=True)
        timed["curve"] = [{**p, "logged_run_wall_s": p["wall_s"], "wall_s": wall_at(timed, p["env_steps"])}
                          for p in logged.pop("curve")]
        logged.pop("part_ends")
        timed["logged_run"] = logged
    timed["curve_mode"] = mode
    return finish(timed, timed.pop("curve"), args)


# -- report --------------------------------------------------------------------------------------
def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def table(report: dict) -> str:
    gates = report["target_gates"] is not None
    rows = [("trainer", "steps/s", "median part", "start-up s", "compile s", "total s", "env steps",
             "final succ", "best succ", "to success") + (("to gates",) if gates else ())]

    def reached(hit: dict | None) -> str:
        return f"{hit['wall_s']:.1f}s @ {hit['env_steps']:.3g}" if hit else "not reached"

    for name in TRAINERS:
        r = report["results"].get(name)
        if r is None:
            continue
        rows.append((name, _fmt(r["steady_env_steps_per_s"], ",.0f"),
                     _fmt(r["median_part_env_steps_per_s"], ",.0f"), _fmt(r["startup_s"], ".1f"),
                     _fmt(r.get("compile_s"), ".1f"), _fmt(r["total_wall_s"], ".1f"),
                     _fmt(r["env_steps"], ",.0f"), _fmt(r["final_success_rate"], ".3f"),
                     _fmt(r["best_success_rate"], ".3f"), reached(r.get("to_target_success")))
                    + ((reached(r.get("to_target_gates")),) if gates else ()))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.rjust(w) for cell, w in zip(row, widths)) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    res = report["results"]
    logged = res.get("brax", {}).get("logged_run")
    if logged:
        lines.append(f"brax with its training-metrics logger (the curve run): "
                     f"{_fmt(logged['steady_env_steps_per_s'], ',.0f')} steps/s, start-up "
                     f"{_fmt(logged['startup_s'], '.1f')} s")
    if "icarus" in res and "brax" in res and res["brax"]["steady_env_steps_per_s"]:
        ratio = (res["icarus"]["steady_env_steps_per_s"] or 0) / res["brax"]["steady_env_steps_per_s"]
        lines.append(f"icarus / brax steady steps/s: {ratio:.2f}x")
    s = report["settings"]
    lines.insert(0, f"peer benchmark on {report['device']} ({s['num_envs']} envs x {s['unroll_length']} "
                    f"unroll, {s['num_minibatches']} minibatches, {s['update_epochs']} epochs, hidden "
                    f"{list(s['hidden'])}, {report['chunks']} parts of {report['iterations_per_part']} "
                    f"iterations; target success {report['target_success']}"
                    + (f", gates {report['target_gates']}" if gates else "") + ")")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    d = TrainConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--num-envs", type=int, default=d.num_envs)
    p.add_argument("--steps", type=int, default=20_000_000, help="env steps per trainer (rounded up)")
    p.add_argument("--unroll", type=int, default=d.unroll_length)
    p.add_argument("--hidden", type=parse_hidden, default=d.hidden, help="a width (two layers) or a list")
    p.add_argument("--minibatches", type=int, default=d.num_minibatches)
    p.add_argument("--epochs", type=int, default=d.update_epochs)
    p.add_argument("--lr", type=float, default=d.learning_rate)
    p.add_argument("--gamma", type=float, default=d.gamma)
    p.add_argument("--gae-lambda", type=float, default=d.gae_lambda)
    p.add_argument("--clip", type=float, default=d.clip_eps)
    p.add_argument("--ent", type=float, default=d.ent_coef)
    p.add_argument("--vf-coef", type=float, default=d.vf_coef)
    p.add_argument("--max-grad-norm", type=float, default=d.max_grad_norm)
    p.add_argument("--init-log-std", type=float, default=d.init_log_std)
    p.add_argument("--max-episode-steps", type=int, default=d.max_episode_steps)
    p.add_argument("--stages", choices=sorted(STAGE_SETS), default="stage0")
    p.add_argument("--scheduler", choices=("frozen", "live"), default="frozen",
                   help="frozen: speed scheduler pinned at entry values, the same MDP for both")
    p.add_argument("--chunks", type=int, default=10, help="timed parts per trainer (>= 2 for steady)")
    p.add_argument("--target-success", type=float, default=0.8,
                   help="rolling success over the last 100 training episodes (stage 0 promotes at 0.8)")
    p.add_argument("--target-gates", type=float, default=None, help="mean gates passed per episode")
    p.add_argument("--trainers", default="icarus,brax", help="comma list, run in this order")
    p.add_argument("--brax-curve", choices=("separate", "inline", "off"), default="separate",
                   help="how Brax's success curve is taken: separate = a second, logged run (Brax's "
                        "logger is a host callback every iteration and slows the timed run), inline "
                        "= the timed run logs, off = no curve")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", metavar="OUT", default=None)
    p.add_argument("--verbose", action="store_true")
    args = p.parse_args(argv)
    trainers = [t.strip() for t in args.trainers.split(",") if t.strip()]
    unknown = sorted(set(trainers) - set(TRAINERS))
    if unknown:
        raise SystemExit(f"--trainers: unknown {unknown}; choose from {list(TRAINERS)}")

    import brax
    shim = ensure_device_put_replicated()
    config, chunks, per_chunk = build_plan(args)
    stages = STAGE_SETS[args.stages]
    if args.scheduler == "frozen":
        stages = frozen_scheduler(stages)
    env = make_env(stages=stages, action_mode=config.action_mode,
                   max_episode_steps=config.max_episode_steps)
    device = jax.devices()[0]
    report = {
        "benchmark": "brax_peer", "version": 1, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "command": " ".join([sys.executable.split("/")[-1]] + sys.argv),
        "device": f"{device.platform}:{getattr(device, 'device_kind', '')}",
        "device_count": jax.device_count(), "host": platform.node(),
        "versions": {"jax": jax.__version__, "brax": brax.__version__, "python": platform.python_version()},
        "device_put_replicated_shim": shim, "scheduler": args.scheduler, "stages": args.stages,
        "settings": config.to_json(), "chunks": chunks, "iterations_per_part": per_chunk,
        "target_success": args.target_success, "target_gates": args.target_gates, "results": {},
    }
    for name in trainers:
        print(f"running {name}: {config.total_steps:,} env steps in {chunks} parts ...", flush=True)
        run = run_icarus if name == "icarus" else run_brax_peer
        report["results"][name] = run(config, env, chunks, per_chunk, args)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2, default=float)
        print(f"wrote {args.json}")
    print(table(report), flush=True)
    return report


if __name__ == "__main__":
    main()
