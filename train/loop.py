"""The thin host loop: compiled chunks of training, and between them progress, logs,
checkpoints, periodic Track Alpha evaluation, and a clean stop on SIGINT/SIGTERM."""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from icarus_jax.checkpoint import NoCheckpoint, TrainCheckpointer, save_policy
from icarus_jax.config import RESUME_FIXED, RESUME_OVERRIDABLE, ConfigError, TrainConfig, config_hash
from icarus_jax.envs.env import RacingEnv, make_env
from icarus_jax.envs.stages import STAGE_SETS
from icarus_jax.eval.selection import selection_key
from icarus_jax.progress import MetricsLog, ProgressBar, rewind_metrics
from icarus_jax.runfiles import DiskError, RunFileError, disk_error, read_json, write_json
from icarus_jax.runlock import RunLock
from icarus_jax.train.networks import make_networks, make_policy_fn
from icarus_jax.train.step import (
    TrainState, init_train_state, make_mesh, make_train_chunk, shard_train_state, unalias)

RESULTS_VERSION = "1.0"
OVERRIDE_HISTORY = "resume_overrides"  # config.json key: what each --resume changed, in order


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


def resume_changes(config: TrainConfig, overrides: dict[str, Any]) -> dict[str, list]:
    """{field: [old, new]} of the overrides that change the run's config; ConfigError naming the
    first flag that a resume cannot honour (config.RESUME_FIXED says why)."""
    changes: dict[str, list] = {}
    for name, value in overrides.items():
        old = getattr(config, name)
        if value == old:
            continue
        if name not in RESUME_OVERRIDABLE:
            why = RESUME_FIXED.get(name, "it is not one of the fields a resume may change")
            raise ConfigError(f"--{name.replace('_', '-')} {value!r}: cannot change on --resume (the run has "
                              f"{old!r}): {why}; start a new run with --out")
        changes[name] = [old, value]
    dataclasses.replace(config, **{k: new for k, (_, new) in changes.items()}).validate()
    return changes


def _read_run_config(config_path: Path) -> tuple[TrainConfig, list]:
    """A run's config.json: the config and its history of resume overrides."""
    doc = read_json(config_path)
    history = doc.pop(OVERRIDE_HISTORY, [])
    try:
        return TrainConfig.from_json(doc).validate(), history if isinstance(history, list) else []
    except (ConfigError, TypeError) as err:
        raise RunFileError(f"{config_path}: not a valid run config ({err})") from None


def _write_run_config(config_path: Path, config: TrainConfig, history: list) -> None:
    write_json(config_path, {**config.to_json(), **({OVERRIDE_HISTORY: history} if history else {})})


def train(config: TrainConfig, run_dir: str | Path, *, resume: bool = False, overrides: dict | None = None,
          show_progress: bool = True, evaluator: Callable[[Any], dict] | None = None,
          log: Callable[[str], None] = print) -> dict:
    """Run (or resume) training into `run_dir`; returns the results written to results.json.

    The run is locked for this process (runlock). On resume, `overrides` ({field: value}) change
    the fields a resume may change and are recorded in config.json. A write that fails for the
    disk's sake raises DiskError, keeping the last good checkpoint."""
    run_dir = Path(run_dir)
    if resume and not (run_dir / "config.json").is_file():
        raise RunError(f"--resume {run_dir}: no run there (config.json missing)")
    if overrides and not resume:
        raise RunError("overrides apply to a resumed run only")
    checkpointer = None
    try:
        with RunLock(run_dir, log=log), contextlib.ExitStack() as cleanup:
            checkpointer = TrainCheckpointer(run_dir, keep=config.keep_checkpoints, log=log)
            return _train_locked(config, run_dir, checkpointer, cleanup, resume, overrides or {},
                                 show_progress, evaluator, log)
    except OSError as err:
        why = disk_error(err)
        if why is None:
            raise
        kept = checkpointer.kept() if checkpointer is not None else "the run folder was not changed"
        raise DiskError(f"writing {err.filename or run_dir} failed: {why}; {kept}") from None


def _close_quietly(log_file: MetricsLog) -> None:
    try:
        log_file.close()
    except (OSError, ValueError):  # closed already, or a full disk fails the last flush too
        pass


def _train_locked(config, run_dir, checkpointer, cleanup, resume, overrides, show_progress, evaluator,
                  log) -> dict:
    config_path = run_dir / "config.json"
    history: list = []
    changes: dict[str, list] = {}
    if resume:
        config, history = _read_run_config(config_path)
        changes = resume_changes(config, overrides)  # before any work: a refused flag costs nothing
    else:
        if config_path.exists():
            raise RunError(f"{run_dir} already holds a run; pass --resume {run_dir} or another --out")
        config.validate()
        _write_run_config(config_path, config, history)
        _, note = rewind_metrics(run_dir, 0)  # a killed earlier start's lines, if any
        if note:
            log(note)
    checkpointer.keep = config.keep_checkpoints

    env = env_for(config)
    ts = init_train_state(config, env)
    wall_offset = 0.0
    if resume:
        try:
            ts, it = checkpointer.restore(ts, set_aside_broken=True)
        except NoCheckpoint:
            it = 0
            log(f"no checkpoint in {run_dir} yet: starting from iteration 0")
        else:
            ts = unalias(ts)
            log(f"resumed {run_dir} at iteration {it} ({int(ts.env_steps):,} env steps)")
        if changes:
            config = dataclasses.replace(config, **{k: new for k, (_, new) in changes.items()})
            if config.total_steps < float(ts.env_steps):
                raise ConfigError(f"--total-steps {config.total_steps}: the run has already done "
                                  f"{float(ts.env_steps):,.0f} env steps")
            history.append({"at_iteration": int(it), "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                            "changes": changes})
            _write_run_config(config_path, config, history)
            checkpointer.keep = config.keep_checkpoints
            log("resume overrides (recorded in config.json): "
                + ", ".join(f"{k} {old!r} -> {new!r}" for k, (old, new) in changes.items()))
            if "max_episode_steps" in changes:
                env = env_for(config)
        same = sorted(set(overrides) - set(changes))
        if same:
            log(f"already the run's value: {', '.join(f'{k}={overrides[k]!r}' for k in same)}")
        kept, note = rewind_metrics(run_dir, it)
        if note:
            log(note)
        wall_offset = float(kept[-1].get("wall_s", 0.0)) if kept else 0.0

    chunk_len = config.iterations_per_chunk
    n_chunks = -(-config.num_iterations // chunk_len)  # whole chunks: one compiled shape
    total_iterations = n_chunks * chunk_len
    total_steps = total_iterations * config.steps_per_iteration

    if evaluator is None and config.eval_every_chunks > 0:
        evaluator = default_evaluator(config)
    mesh = make_mesh(config.devices)
    ts = shard_train_state(ts, mesh)
    chunk = make_train_chunk(config, env, mesh=mesh, template=ts)
    metrics_log = MetricsLog(run_dir)
    cleanup.callback(_close_quietly, metrics_log)
    start_iteration = int(ts.iteration)
    bar = ProgressBar(total_steps, start_steps=int(ts.env_steps)) if show_progress else None
    best_key, best_kpis, last_eval = None, None, None
    best_file = run_dir / "best" / "eval.json"
    if best_file.is_file():
        best_doc = read_json(best_file)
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
                record["wall_s"] = wall_offset + wall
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
                    write_json(run_dir / "best" / "eval.json", last_eval)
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
    write_json(run_dir / "results.json", results)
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
    write_json(out, doc)
    return doc

