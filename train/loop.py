"""The thin host loop: compiled chunks of training, and between them the callbacks (progress,
logs, checkpoints, best/; see train/hooks.py), periodic Track Alpha evaluation compiled ahead of
time, and a clean stop on SIGINT/SIGTERM. `run_chunks` drives one run or a seed sweep
(train/sweep.py) alike."""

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
from icarus_jax.progress import ProgressBar
from icarus_jax.train.evaluator import PeriodicEvaluator
from icarus_jax.train.hooks import Callback, chunk_metrics, close_all, eval_document, standard_callbacks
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


def default_evaluator(config: TrainConfig, n_seeds: int | None = None) -> PeriodicEvaluator:
    """Track Alpha evaluation of a policy's parameters (all episodes in one compiled call; every
    seed of a sweep in the same call with `n_seeds`)."""
    return PeriodicEvaluator(config, n_seeds=n_seeds)


def prepare_run_dir(config: TrainConfig, run_dir: Path, resume: bool) -> TrainConfig:
    """The run's config: read from run_dir/config.json on resume, else validated and written."""
    config_path = run_dir / "config.json"
    if resume:
        if not config_path.is_file():
            raise RunError(f"--resume {run_dir}: no run there (config.json missing)")
        return TrainConfig.from_json(json.loads(config_path.read_text())).validate()
    if config_path.exists():
        raise RunError(f"{run_dir} already holds a run; pass --resume {run_dir} or another --out")
    config.validate()
    run_dir.mkdir(parents=True, exist_ok=True)
    config_path.write_text(json.dumps(config.to_json(), indent=2))
    return config


def restore_or_fresh(checkpointer: TrainCheckpointer, template: TrainState, run_dir: Path,
                     log: Callable[[str], None], iteration: int | None = None) -> TrainState:
    """The newest checkpoint (or `iteration`) shaped like `template`, or `template` if none yet."""
    try:
        ts, it = checkpointer.restore(template, iteration)
    except CheckpointError:
        if checkpointer.latest() is not None:
            raise
        log(f"no checkpoint in {run_dir} yet: starting from iteration 0")
        return template
    ts = unalias(ts)
    log(f"resumed {run_dir} at iteration {it} ({int(ts.env_steps):,} env steps)")
    return ts


def total_chunks(config: TrainConfig) -> int:
    return -(-config.num_iterations // config.iterations_per_chunk)  # whole chunks: one compiled shape


def train(config: TrainConfig, run_dir: str | Path, *, resume: bool = False, show_progress: bool = True,
          evaluator: Callable[[Any], dict] | None = None, callbacks: list[Callback] | None = None,
          log: Callable[[str], None] = print) -> dict:
    """Run (or resume) training into `run_dir`; returns the results written to results.json.

    `callbacks`: extra `callback(env_steps, metrics, eval_result)` called after every compiled
    chunk, after the run's own (see train/hooks.py)."""
    run_dir = Path(run_dir)
    config = prepare_run_dir(config, run_dir, resume)
    env = env_for(config)
    checkpointer = TrainCheckpointer(run_dir, keep=config.keep_checkpoints)
    ts = init_train_state(config, env)
    if resume:
        ts = restore_or_fresh(checkpointer, ts, run_dir, log)
    if evaluator is None and config.eval_every_chunks > 0:
        evaluator = default_evaluator(config)
    mesh = make_mesh(config.devices)
    ts = shard_train_state(ts, mesh)
    chunk = make_train_chunk(config, env, mesh=mesh, template=ts)
    n_chunks = total_chunks(config)
    bar = (ProgressBar(n_chunks * config.iterations_per_chunk * config.steps_per_iteration,
                       start_steps=int(ts.env_steps)) if show_progress else None)
    hooks, keeper = standard_callbacks(config, run_dir, checkpointer, bar)
    hooks += list(callbacks or [])
    start_iteration = int(ts.iteration)
    try:
        ts, run = run_chunks(config, chunk, ts, evaluator, [hooks], [run_dir], sweep=False)
    finally:
        close_all(hooks)
    results = finish_run(config, run_dir, ts, run, start_iteration, keeper, log)
    if run["stopped_by"]:
        log(f"stopped by {run['stopped_by']} at iteration {int(ts.iteration)}; checkpoint saved in "
            f"{run_dir / 'checkpoints'}. Resume with: python -m icarus_jax.train --resume {run_dir}")
    return results


class _HostCopy:
    """The sweep's state fetched to the host once per chunk, on first use, sliced per seed."""

    def __init__(self, ts: TrainState):
        self.ts, self._host = ts, None

    def seed(self, k: int) -> TrainState:
        if self._host is None:
            self._host = jax.device_get(self.ts)
        return jax.tree_util.tree_map(lambda x: x[k], self._host)


def run_chunks(config: TrainConfig, chunk, ts: TrainState, evaluator, hooks_per_run: list[list],
               run_dirs: list[Path], *, sweep: bool, seeds: list[int] | None = None
               ) -> tuple[TrainState, dict]:
    """Train chunk after chunk until the config's total, calling each run's callbacks after each
    (in a sweep, run k is seed k of the state's leading axis). Returns the state and what the
    results need (wall time, compile time, stop signal)."""
    chunk_len = config.iterations_per_chunk
    n_chunks = total_chunks(config)
    t_start = time.monotonic()
    compile_s, stopped_by = None, None
    chunks_done = int(np.min(np.asarray(ts.iteration))) // chunk_len
    compile_ahead = getattr(evaluator, "compile_async", None)
    if compile_ahead is not None and config.eval_every_chunks and chunks_done < n_chunks:
        compile_ahead(ts.params)  # compiles while the first chunk compiles and runs
    with _StopFlag() as stop:
        while chunks_done < n_chunks:
            t0 = time.monotonic()
            new_ts, metrics = chunk(ts)
            metrics = jax.device_get(metrics)
            if compile_s is None:
                compile_s = time.monotonic() - t0
                if compile_ahead is not None:
                    evaluator.wait()  # no compile inside the loop after the first chunk
            _check_health(metrics, chunks_done, chunk_len, run_dirs, sweep)
            ts = new_ts
            chunks_done += 1
            it_end = int(np.max(np.asarray(ts.iteration)))
            steps_end = float(np.max(np.asarray(ts.env_steps)))
            wall = time.monotonic() - t_start
            final = chunks_done == n_chunks
            evals = None
            if evaluator is not None and config.eval_every_chunks and (
                    chunks_done % config.eval_every_chunks == 0 or final):
                evals = evaluator(ts.params)
                evals = evals if sweep else [evals]
            host = _HostCopy(ts) if sweep else None
            for k, (hooks, run_dir) in enumerate(zip(hooks_per_run, run_dirs)):
                run_metrics = jax.tree_util.tree_map(lambda x: x[k], metrics) if sweep else metrics
                cfg = config if seeds is None else _with_seed(config, seeds[k])
                doc = None if evals is None else eval_document(evals[k], cfg, run_dir, it_end, steps_end, wall)
                cm = chunk_metrics(
                    run_metrics, iteration=it_end, env_steps=steps_end,
                    steps_per_iteration=config.steps_per_iteration, wall_s=wall, chunk=chunks_done,
                    final=final, stopping=stop.signal is not None,
                    state_fn=(lambda k=k: host.seed(k)) if sweep else (lambda: ts),
                    extra=None if seeds is None else {"seed": seeds[k]})
                for hook in hooks:
                    hook(steps_end, cm, doc)
            if stop.signal is not None and not final:
                stopped_by = signal.Signals(stop.signal).name
                break
    return ts, {"wall_s": time.monotonic() - t_start, "compile_and_first_chunk_s": compile_s,
                "stopped_by": stopped_by}


def _with_seed(config: TrainConfig, seed: int) -> TrainConfig:
    import dataclasses
    return dataclasses.replace(config, seed=int(seed))


def _check_health(metrics: dict, chunks_done: int, chunk_len: int, run_dirs: list[Path], sweep: bool) -> None:
    healthy = np.asarray(metrics["health/finite"]).reshape(len(run_dirs), -1)
    if np.all(healthy > 0):
        return
    k, i = np.unravel_index(int(np.argmin(healthy)), healthy.shape)
    bad = chunks_done * chunk_len + int(i) + 1
    where = f" (seed run {run_dirs[k]})" if sweep else ""
    raise TrainingDiverged(
        f"non-finite loss or parameters in the chunk ending at iteration {bad}{where}; the last good "
        f"checkpoint is kept in {run_dirs[k] / 'checkpoints'}")


def finish_run(config: TrainConfig, run_dir: Path, ts: TrainState, run: dict, start_iteration: int,
               keeper, log: Callable[[str], None]) -> dict:
    """The final policy, results.json and the learning curve of one run (`ts` unbatched)."""
    save_policy(run_dir / "policy", ts.params, config, {"iteration": int(ts.iteration),
                                                        "env_steps": float(ts.env_steps)})
    wall = run["wall_s"]
    results = {
        "version": RESULTS_VERSION, "config_hash": config_hash(config),
        "status": "interrupted" if run["stopped_by"] else "finished", "stopped_by": run["stopped_by"],
        "iteration": int(ts.iteration), "env_steps": float(ts.env_steps),
        "wall_s": wall, "compile_and_first_chunk_s": run["compile_and_first_chunk_s"],
        "env_steps_per_s": (float(ts.env_steps) - start_iteration * config.steps_per_iteration) / max(wall, 1e-9),
        "curriculum_stage": int(ts.curriculum.stage), "promotions": int(ts.curriculum.promotions),
        "demotions": int(ts.curriculum.demotions),
        "last_eval": keeper.last["kpis"] if keeper.last else None, "best_eval": keeper.best_kpis,
    }
    (run_dir / "results.json").write_text(json.dumps(results, indent=2, default=float))
    try:
        from icarus_jax.train.curves import plot_learning_curve
        plot_learning_curve(run_dir)
    except Exception as err:  # a plot must never lose a finished run
        log(f"learning-curve plot skipped: {err}")
    return results
