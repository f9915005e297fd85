"""The thin host loop: compiled chunks of training, and between them progress, logs,
checkpoints, periodic Track Alpha evaluation, and a clean stop on SIGINT/SIGTERM."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from icarus_jax.checkpoint import CheckpointError, TrainCheckpointer, save_policy
from icarus_jax.config import TrainConfig, config_hash
from icarus_jax.envs.env import RacingEnv, make_env
from icarus_jax.envs.stages import STAGE_SETS
from icarus_jax.eval.selection import selection_key
from icarus_jax.progress import MetricsLog, ProgressBar
from icarus_jax.train.networks import make_networks, make_policy_fn
from icarus_jax.train.step import (
    TrainState, init_train_state, make_mesh, make_train_chunk, shard_train_state, unalias)

RESULTS_VERSION = "1.0"


class TrainingDiverged(RuntimeError):
    """Loss or parameters became non-finite; the last good checkpoint is kept."""


class RunError(ValueError):
    """The run directory cannot be used as asked (exists already, has no run to resume)."""


def env_for(config: TrainConfig) -> RacingEnv:
    return make_env(stages=STAGE_SETS[config.stages], action_mode=config.action_mode,
                    max_episode_steps=config.max_episode_steps)


class _StopFlag:
    """SIGINT/SIGTERM set a flag; the loop finishes its chunk, saves and exits cleanly."""

    def __init__(self):
        self.signal: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: no handlers, Ctrl-C raises as usual
                pass
        return self

    def _handle(self, signum, _frame):
        if self.signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C stops at once
        self.signal = signum

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def default_evaluator(config: TrainConfig) -> Callable[[Any], dict]:
    """The periodic evaluation of a policy's parameters: the Track Alpha benchmark's results
    document (for the logs) with, under "validation", the scores on episodes disjoint from it
    that choose best/ (`icarus_jax.eval.selection`)."""
    from icarus_jax.eval.selection import evaluate_for_selection
    from icarus_jax.envs.observation import OBS_SIZE
    nets, _ = make_networks(OBS_SIZE, 4, config.hidden, jax.random.PRNGKey(0), config.init_log_std)
    policy_fn = make_policy_fn(nets)

    def run(params) -> dict:
        return evaluate_for_selection(policy_fn, params, episodes=config.eval_episodes,
                                      action_mode=config.action_mode)

    return run


def train(config: TrainConfig, run_dir: str | Path, *, resume: bool = False, show_progress: bool = True,
          evaluator: Callable[[Any], dict] | None = None, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) training into `run_dir`; returns the results written to results.json."""
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    if resume:
        if not config_path.is_file():
            raise RunError(f"--resume {run_dir}: no run there (config.json missing)")
        config = TrainConfig.from_json(json.loads(config_path.read_text())).validate()
    else:
        if config_path.exists():
            raise RunError(f"{run_dir} already holds a run; pass --resume {run_dir} or another --out")
        config.validate()
        run_dir.mkdir(parents=True, exist_ok=True)
        config_path.write_text(json.dumps(config.to_json(), indent=2))

    env = env_for(config)
    chunk_len = config.iterations_per_chunk
    n_chunks = -(-config.num_iterations // chunk_len)  # whole chunks: one compiled shape
    total_iterations = n_chunks * chunk_len
    total_steps = total_iterations * config.steps_per_iteration

    checkpointer = TrainCheckpointer(run_dir, keep=config.keep_checkpoints)
    ts = init_train_state(config, env)
    if resume:
        try:
            ts, it = checkpointer.restore(ts)
        except CheckpointError:
            if checkpointer.latest() is not None:
                raise
            log(f"no checkpoint in {run_dir} yet: starting from iteration 0")
        else:
            ts = unalias(ts)
            log(f"resumed {run_dir} at iteration {it} ({int(ts.env_steps):,} env steps)")

    if evaluator is None and config.eval_every_chunks > 0:
        evaluator = default_evaluator(config)
    mesh = make_mesh(config.devices)
    ts = shard_train_state(ts, mesh)
    chunk = make_train_chunk(config, env, mesh=mesh, template=ts)
    metrics_log = MetricsLog(run_dir)
    start_iteration = int(ts.iteration)
    bar = ProgressBar(total_steps, start_steps=int(ts.env_steps)) if show_progress else None
    best_key, best_kpis, last_eval = None, None, None
    best_file = run_dir / "best" / "eval.json"
    if best_file.is_file():
        best_doc = json.loads(best_file.read_text())
        best_kpis = best_doc.get("kpis")
        best_key = selection_key(best_doc) if best_kpis else None

    t_start = time.monotonic()
    compile_s = None
    stopped_by = None
    chunks_done = start_iteration // chunk_len
    with _StopFlag() as stop:
        while chunks_done < n_chunks:
            t0 = time.monotonic()
            new_ts, metrics = chunk(ts)
            metrics = jax.device_get(metrics)
            if compile_s is None:
                compile_s = time.monotonic() - t0
            healthy = np.asarray(metrics["health/finite"])
            if not np.all(healthy > 0):
                bad = chunks_done * chunk_len + int(np.argmin(healthy)) + 1
                metrics_log.close()
                raise TrainingDiverged(
                    f"non-finite loss or parameters in the chunk ending at iteration {bad}; the last good "
                    f"checkpoint (iteration {checkpointer.latest()}) is kept in {checkpointer.directory}")
            ts = new_ts
            chunks_done += 1
            it_end = int(ts.iteration)
            steps_end = float(ts.env_steps)
            wall = time.monotonic() - t_start
            for i in range(chunk_len):
                record = {k: float(np.asarray(v)[i]) for k, v in metrics.items()}
                record["iteration"] = it_end - chunk_len + i + 1
                record["env_steps"] = steps_end - (chunk_len - 1 - i) * config.steps_per_iteration
                record["wall_s"] = wall
                metrics_log.write(record)
            metrics_log.flush()
            last = {k: float(np.asarray(v)[-1]) for k, v in metrics.items()}
            if bar:
                bar.update(steps_end, last)

            final = chunks_done == n_chunks
            if evaluator is not None and config.eval_every_chunks and (
                    chunks_done % config.eval_every_chunks == 0 or final):
                last_eval = _evaluate_and_keep_best(evaluator, ts, config, run_dir, it_end, steps_end, wall)
                # best/ is ranked on validation episodes, never on the benchmark it is graded on.
                k = selection_key(last_eval)
                if best_key is None or k < best_key:
                    best_key, best_kpis = k, last_eval["kpis"]
                    validation = last_eval.get("validation")
                    save_policy(run_dir / "best", ts.params, config,
                                {"iteration": it_end, "env_steps": steps_end, "kpis": best_kpis,
                                 "validation_kpis": validation["kpis"] if validation else None})
                    (run_dir / "best" / "eval.json").write_text(json.dumps(last_eval, indent=2, default=float))
                if bar:
                    val = last_eval.get("validation")
                    log(f"\n[eval] iteration {it_end}: grade {last_eval['kpis'].get('grade')} "
                        f"completion {last_eval['kpis'].get('completion_rate', 0):.2f}"
                        + (f"; validation {val['kpis']['grade'][0]} {val['kpis']['completion_rate']:.2f}"
                           if val else ""))
            if final or stop.signal is not None or chunks_done % config.checkpoint_every_chunks == 0:
                checkpointer.save(it_end, ts)
            if stop.signal is not None and not final:
                stopped_by = signal.Signals(stop.signal).name
                break
    if bar:
        bar.close()
    metrics_log.close()
    checkpointer.close()
    save_policy(run_dir / "policy", ts.params, config, {"iteration": int(ts.iteration),
                                                        "env_steps": float(ts.env_steps)})
    wall = time.monotonic() - t_start
    results = {
        "version": RESULTS_VERSION, "config_hash": config_hash(config),
        "status": "interrupted" if stopped_by else "finished", "stopped_by": stopped_by,
        "iteration": int(ts.iteration), "env_steps": float(ts.env_steps),
        "wall_s": wall, "compile_and_first_chunk_s": compile_s,
        "env_steps_per_s": (float(ts.env_steps) - start_iteration * config.steps_per_iteration) / max(wall, 1e-9),
        "curriculum_stage": int(ts.curriculum.stage), "promotions": int(ts.curriculum.promotions),
        "last_eval": last_eval["kpis"] if last_eval else None, "best_eval": best_kpis,
    }
    (run_dir / "results.json").write_text(json.dumps(results, indent=2, default=float))
    try:
        from icarus_jax.train.curves import plot_learning_curve
        plot_learning_curve(run_dir)
    except Exception as err:  # a plot must never lose a finished run
        log(f"learning-curve plot skipped: {err}")
    if stopped_by:
        log(f"stopped by {stopped_by} at iteration {int(ts.iteration)}; checkpoint saved in "
            f"{run_dir / 'checkpoints'}. Resume with: python -m icarus_jax.train --resume {run_dir}")
    return results


def _evaluate_and_keep_best(evaluator, ts: TrainState, config: TrainConfig, run_dir: Path,
                            iteration: int, env_steps: float, wall: float) -> dict:
    result = evaluator(ts.params)
    doc = dict(result)
    doc.update({"iteration": iteration, "env_steps": env_steps, "wall_s": wall,
                "config_hash": config_hash(config), "checkpoint": str(run_dir / "checkpoints" / str(iteration))})
    out = run_dir / "eval" / f"eval_{iteration:07d}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2, default=float))
    return doc

