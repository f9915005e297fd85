"""The thin host loop: compiled chunks of training, and between them the callbacks (progress,
logs, checkpoints, best/; see train/hooks.py), periodic Track Alpha evaluation compiled ahead of
time, and a clean stop on SIGINT/SIGTERM. The callbacks of one chunk run while the device trains
the next. `run_chunks` drives one run or a seed sweep (train/sweep.py) alike."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from icarus_jax.checkpoint import CheckpointIncompatible, NoCheckpoint, TrainCheckpointer
from icarus_jax.config import (
    OVERRIDE_HISTORY, RESUME_FIXED, RESUME_OVERRIDABLE, TrainConfig, config_hash, split_run_config)
from icarus_jax.envs.env import RacingEnv, make_env
from icarus_jax.envs.rewards import RewardParams
from icarus_jax.envs.stages import stages_for
from icarus_jax.envs.tracks import training_track, with_track_stage
from icarus_jax.errors import ConfigError, field_checker
from icarus_jax.progress import ProgressBar, rewind_metrics
from icarus_jax.runfiles import DiskError, RunFileError, disk_error, read_json, write_json
from icarus_jax.runlock import RunLock
from icarus_jax.train.evaluator import PeriodicEvaluator
from icarus_jax.train.policy import initial_params, save_policy
from icarus_jax.train.hooks import Callback, chunk_metrics, close_all, eval_document, standard_callbacks
from icarus_jax.train.step import (
    TrainState, flat_opt_state, init_program, make_mesh, make_optimizer, make_train_chunk, shard_train_state, unalias)

RESULTS_VERSION = "1.0"
# The periodic evaluator compiles in a thread, never inside the loop: beside the training step's
# own compile on a host with at least this many cores (a GPU host), else right after it (on a
# 2-core CPU two compiles at once delayed the first iteration and saved nothing). The first
# evaluation waits for it only if it is not done by then.
SPARE_CORES_FOR_COMPILE = 4


def spare_cores() -> bool:
    """Whether this host compiles the evaluator beside the training step (SPARE_CORES_FOR_COMPILE)."""
    return (os.cpu_count() or 1) >= SPARE_CORES_FOR_COMPILE


def compile_evaluator_ahead(evaluator, params_like, after: threading.Event | None = None) -> bool:
    """Start the evaluator's ahead-of-time compile, if it has one (False if not): on a host with
    cores to spare, its rollouts side by side and, given `after`, once that is set."""
    start = getattr(evaluator, "compile_async", None)
    if start is None:
        return False
    if isinstance(evaluator, PeriodicEvaluator):
        start(params_like, after=after, parallel=spare_cores())
    else:
        start(params_like)
    return True


class TrainingDiverged(RuntimeError):
    """Loss or parameters became non-finite; the last good checkpoint is kept."""


class RunError(ValueError):
    """The run directory cannot be used as asked (exists already, has no run to resume)."""


def validated(config: TrainConfig, *, new_run: bool = False) -> TrainConfig:
    """The config checked whole (ConfigError naming the first bad field): its own fields, then
    those that depend on its stage set; for a `new_run` also the policy `init` names (a resumed
    run never reads it again: its checkpoint holds the parameters)."""
    stages = stages_for(config.validate())
    track = training_track(config)  # --track: the file's own checks
    n_stages = len(stages) + (track is not None)
    field_checker(config)(-n_stages <= config.start_stage < n_stages, "start_stage",
                          f"in [{-n_stages}, {n_stages - 1}] (the stages of stages={config.stages!r}"
                          + (" and the track's" if track is not None else "") + "; -1 is the last)")
    if new_run:
        initial_params(config)
    return config


def fresh_state_config(config: TrainConfig, resume: bool) -> TrainConfig:
    """The config a run's first state is built from: a resume's state comes from its checkpoint,
    so it does not load `init` (which may have moved since)."""
    return dataclasses.replace(config, init="") if resume else config


def env_for(config: TrainConfig) -> RacingEnv:
    stages, track = stages_for(config), training_track(config)
    if track is not None:  # --track: the curriculum, then a final stage on the track (envs/tracks.py)
        stages = with_track_stage(stages, track)
    return make_env(stages=stages, action_mode=config.action_mode,
                    reward=RewardParams(stall_penalty=config.stall_penalty, bonus_form=config.bonus_form),
                    max_episode_steps=config.max_episode_steps, track=track,
                    limits_fraction=config.limits_fraction)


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
    """Track Alpha evaluation of a policy's parameters (all episodes in one compiled call, compiled
    ahead of time; every seed of a sweep in the same call with `n_seeds`)."""
    course = training_track(config) or "track_alpha"  # best/ ranks on the run's track
    return PeriodicEvaluator(config, n_seeds=n_seeds, course=course)


# -- the run folder: config.json, resume overrides, the lock, disk errors -------------------------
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
    validated(dataclasses.replace(config, **{k: new for k, (_, new) in changes.items()}))
    return changes


def read_run_config(config_path: Path) -> tuple[TrainConfig, list]:
    """A run's config.json: the config and its history of resume overrides."""
    doc = read_json(config_path)
    try:
        config, history = split_run_config(doc)
        return validated(config), history
    except (ConfigError, TypeError) as err:
        raise RunFileError(f"{config_path}: not a valid run config ({err})") from None


def write_run_config(config_path: Path, config: TrainConfig, history: list) -> None:
    write_json(config_path, {**config.to_json(), **({OVERRIDE_HISTORY: history} if history else {})})


def guarded(run_dir: Path, log: Callable[[str], None], body: Callable[[contextlib.ExitStack, list], Any]) -> Any:
    """`body(cleanup, checkpointers)` with the run locked for this process (runlock); a write that
    fails for the disk's sake becomes one DiskError saying which checkpoints are kept."""
    checkpointers: list[TrainCheckpointer] = []
    try:
        with RunLock(run_dir, log=log), contextlib.ExitStack() as cleanup:
            return body(cleanup, checkpointers)
    except OSError as err:
        why = disk_error(err)
        if why is None:
            raise
        kept = "; ".join(c.kept() for c in checkpointers) or "the run folder was not changed"
        raise DiskError(f"writing {err.filename or run_dir} failed: {why}; {kept}") from None


def open_run(config: TrainConfig, run_dir: Path, resume: bool, overrides: dict[str, Any],
             log: Callable[[str], None]) -> tuple[TrainConfig, list, dict]:
    """(config, override history, changes): read on resume (the overrides checked before any
    work, so a refused flag costs nothing), else validated and written with an empty history."""
    config_path = run_dir / "config.json"
    if resume:
        if not config_path.is_file():
            raise RunError(f"--resume {run_dir}: no run there (config.json missing)")
        config, history = read_run_config(config_path)
        return config, history, resume_changes(config, overrides)
    if config_path.exists():
        raise RunError(f"{run_dir} already holds a run; pass --resume {run_dir} or another --out")
    validated(config, new_run=True)
    write_run_config(config_path, config, [])
    _, note = rewind_metrics(run_dir, 0)  # a killed earlier start's lines, if any
    if note:
        log(note)
    return config, [], {}


def restore_train_state(checkpointer: TrainCheckpointer, ts: TrainState, config: TrainConfig,
                        iteration: int | None = None) -> tuple[TrainState, int]:
    """(state, iteration) of the newest intact checkpoint (or `iteration`), shaped like `ts`. A
    checkpoint whose optimizer state is per parameter array (`make_optimizer(flat=False)`, as
    runs were written before the optimizer raveled the parameters) is read in that shape and
    raveled, so such a run resumes exactly where it stopped."""
    try:
        return checkpointer.restore(ts, iteration, set_aside_broken=True)
    except CheckpointIncompatible as err:
        per_array = ts.replace(opt_state=make_optimizer(config, flat=False).init(ts.params))
        try:
            old, it = checkpointer.restore(per_array, iteration, set_aside_broken=True)
        except CheckpointIncompatible:
            raise err from None
        return old.replace(opt_state=flat_opt_state(old.opt_state)), it


def resume_state(checkpointer: TrainCheckpointer, ts: TrainState, config: TrainConfig, run_dir: Path,
                 history: list, changes: dict, overrides: dict, log: Callable[[str], None],
                 iteration: int | None = None) -> tuple[TrainState, TrainConfig, float]:
    """(state, config, wall offset) of a resumed run: its newest intact checkpoint (or
    `iteration`), the overrides applied and recorded, metrics.jsonl rewound to the checkpoint."""
    try:
        ts, it = restore_train_state(checkpointer, ts, config, iteration)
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
        history.append({"at_iteration": int(it), "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "changes": changes})
        write_run_config(run_dir / "config.json", config, history)
        checkpointer.keep = config.keep_checkpoints
        log("resume overrides (recorded in config.json): "
            + ", ".join(f"{k} {old!r} -> {new!r}" for k, (old, new) in changes.items()))
    same = sorted(set(overrides) - set(changes))
    if same:
        log(f"already the run's value: {', '.join(f'{k}={overrides[k]!r}' for k in same)}")
    kept, note = rewind_metrics(run_dir, it)
    if note:
        log(note)
    return ts, config, float(kept[-1].get("wall_s", 0.0)) if kept else 0.0


# -- one run ------------------------------------------------------------------------------------
def train(config: TrainConfig, run_dir: str | Path, *, resume: bool = False, overrides: dict | None = None,
          show_progress: bool = True, evaluator: Callable[[Any], dict] | None = None,
          callbacks: list[Callback] | None = None, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) training into `run_dir`; returns the results written to results.json.

    `callbacks`: extra `callback(env_steps, metrics, eval_result)` called after every compiled
    chunk, after the run's own (train/hooks.py). The run is locked for this process (runlock).
    On resume, `overrides` ({field: value}) change the fields a resume may change and are
    recorded in config.json. A write that fails for the disk's sake raises DiskError, keeping the
    last good checkpoint."""
    run_dir = Path(run_dir)
    if resume and not (run_dir / "config.json").is_file():
        raise RunError(f"--resume {run_dir}: no run there (config.json missing)")
    if overrides and not resume:
        raise RunError("overrides apply to a resumed run only")
    if resume:  # a damaged config.json is refused before anything in the run folder is touched
        read_run_config(run_dir / "config.json")

    def body(cleanup, checkpointers):
        return _train_locked(config, run_dir, cleanup, checkpointers, resume, overrides or {},
                             show_progress, evaluator, callbacks, log)

    return guarded(run_dir, log, body)


def _train_locked(config, run_dir, cleanup, checkpointers, resume, overrides, show_progress, evaluator,
                  callbacks, log) -> dict:
    checkpointer = TrainCheckpointer(run_dir, keep=config.keep_checkpoints, log=log)
    checkpointers.append(checkpointer)
    config, history, changes = open_run(config, run_dir, resume, overrides, log)
    checkpointer.keep = config.keep_checkpoints
    env = env_for(config)
    init, init_args = init_program(fresh_state_config(config, resume), env, keep_traced=True)
    mesh = make_mesh(config.devices)
    chunk = None
    if not resume and mesh is None:
        # The training chunk traces and compiles on a thread while this one compiles and runs
        # the initial state's program: the two largest compiles of a start, side by side.
        chunk = make_train_chunk(config, env, keep_traced=True)
        like = init.out_like(*init_args)
        if like is not None:
            started = chunk.compile_ahead(like)
            if spare_cores() and config.eval_every_chunks > 0:
                # The evaluator as well, once the chunk's tracing is done: on one H100 the first
                # evaluation had waited about 16 s for an evaluator started with the loop.
                evaluator = evaluator if evaluator is not None else default_evaluator(config)
                after = getattr(chunk, "lowered_ahead", None) if started else None
                compile_evaluator_ahead(evaluator, like.params, after=after)
    ts = unalias(init(*init_args))
    wall_offset = 0.0
    if resume:
        ts, config, wall_offset = resume_state(checkpointer, ts, config, run_dir, history, changes,
                                               overrides, log)
        env = env_for(config)
    if evaluator is None and config.eval_every_chunks > 0:
        evaluator = default_evaluator(config)
    ts = shard_train_state(ts, mesh)
    if chunk is None:
        chunk = make_train_chunk(config, env, mesh=mesh, template=ts, keep_traced=True)
    bar = (ProgressBar(config.env_steps_run,
                       start_steps=int(ts.env_steps)) if show_progress else None)
    hooks, keeper = standard_callbacks(config, run_dir, checkpointer, bar)
    hooks += list(callbacks or [])
    cleanup.callback(close_all, hooks)  # also when training fails: every callback closed once
    start_iteration = int(ts.iteration)
    ts, run = run_chunks(config, chunk, ts, evaluator, [hooks], [run_dir], sweep=False, wall_offset=wall_offset)
    close_all(hooks)
    results = finish_run(config, run_dir, ts, run, start_iteration, keeper, log)
    if run["stopped_by"]:
        log(f"stopped by {run['stopped_by']} at iteration {int(ts.iteration)}; checkpoint saved in "
            f"{run_dir / 'checkpoints'}. Resume with: python -m icarus_jax.train --resume {run_dir}")
    return results


# -- the loop, for one run or a sweep -------------------------------------------------------------
class _HostCopy:
    """The sweep's state fetched to the host once per chunk, on first use, sliced per seed."""

    def __init__(self, ts: TrainState):
        self.ts, self._host = ts, None

    def seed(self, k: int) -> TrainState:
        if self._host is None:
            self._host = jax.device_get(self.ts)
        return jax.tree_util.tree_map(lambda x: x[k], self._host)


def run_chunks(config: TrainConfig, chunk, ts: TrainState, evaluator, hooks_per_run: list[list],
               run_dirs: list[Path], *, sweep: bool, seeds: list[int] | None = None,
               wall_offset: float = 0.0) -> tuple[TrainState, dict]:
    """Train chunk after chunk until the config's total, calling each run's callbacks after each
    (in a sweep, run k is seed k of the state's leading axis). Returns the state and what the
    results need (wall time, compile time, stop signal)."""
    chunk_len = config.iterations_per_chunk
    n_chunks = config.num_chunks
    t_start = time.monotonic()
    compile_s, stopped_by = None, None
    chunks_done = int(np.min(np.asarray(ts.iteration))) // chunk_len
    compile_ahead = evaluator is not None and bool(config.eval_every_chunks) and chunks_done < n_chunks
    params_like = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), ts.params)
    if compile_ahead and spare_cores():
        # A host with cores to spare compiles the evaluator beside the training step's compile
        # (a no-op if the run started it already).
        compile_evaluator_ahead(evaluator, params_like)
        compile_ahead = False
    with _StopFlag() as stop:
        # One chunk is always in flight: the next one is dispatched as soon as this one's
        # metrics pass the health check, and the device runs it while the host reports this
        # one (metrics, logs, evaluation documents, best/, checkpoints). On one H200 the host's
        # work between chunks had left the device idle for about a tenth of the run.
        t0 = time.monotonic()
        in_flight = chunk(ts) if chunks_done < n_chunks else None
        if in_flight is not None and compile_ahead:
            # A small host: once the step is compiled and the first chunk dispatched, so the
            # two compiles do not share its cores and delay the first iteration.
            compile_evaluator_ahead(evaluator, params_like)
        while in_flight is not None:
            new_ts, metrics = in_flight
            in_flight = None
            metrics = jax.device_get(metrics)
            if compile_s is None:
                compile_s = time.monotonic() - t0
            _check_health(metrics, chunks_done, chunk_len, hooks_per_run, run_dirs, sweep)
            chunks_done += 1
            it_end = int(np.max(np.asarray(new_ts.iteration)))
            steps_end = float(np.max(np.asarray(new_ts.env_steps)))
            wall = wall_offset + time.monotonic() - t_start
            final = chunks_done == n_chunks
            # Read once per chunk: a stop asked for while the next chunk runs ends the run after
            # that chunk, with its checkpoint.
            stopping = stop.signal is not None
            evaluate = evaluator is not None and bool(config.eval_every_chunks) and (
                chunks_done % config.eval_every_chunks == 0 or final)
            ts, results = new_ts, None
            if not (final or stopping):
                # The next chunk donates its input: what this chunk's reports read (the state for
                # checkpoints, best/ and callbacks; the evaluated parameters) is a copy.
                ts = unalias(new_ts)
                if evaluate and getattr(evaluator, "ready", lambda: False)():
                    results = evaluator.start(ts.params)  # on the device before the next chunk
                in_flight = chunk(new_ts)
            evals = None
            if evaluate:
                # Not compiled yet (or not a PeriodicEvaluator): after the next chunk, which
                # trains while this waits for the compile.
                evals = results() if results is not None else evaluator(ts.params)
                evals = evals if sweep else [evals]
            host = _HostCopy(ts) if sweep else None
            for k, (hooks, run_dir) in enumerate(zip(hooks_per_run, run_dirs)):
                run_metrics = jax.tree_util.tree_map(lambda x: x[k], metrics) if sweep else metrics
                cfg = config if seeds is None else dataclasses.replace(config, seed=int(seeds[k]))
                doc = None if evals is None else eval_document(evals[k], cfg, run_dir, it_end, steps_end, wall)
                cm = chunk_metrics(
                    run_metrics, iteration=it_end, env_steps=steps_end,
                    steps_per_iteration=config.steps_per_iteration, wall_s=wall, chunk=chunks_done,
                    final=final, stopping=stopping,
                    state_fn=(lambda k=k: host.seed(k)) if sweep else (lambda s=ts: s),
                    extra=None if seeds is None else {"seed": seeds[k]})
                for hook in hooks:
                    hook(steps_end, cm, doc)
            if stopping and not final:
                stopped_by = signal.Signals(stop.signal).name
    return ts, {"wall_s": time.monotonic() - t_start, "compile_and_first_chunk_s": compile_s,
                "stopped_by": stopped_by}


def _check_health(metrics: dict, chunks_done: int, chunk_len: int, hooks_per_run: list[list],
                  run_dirs: list[Path], sweep: bool) -> None:
    healthy = np.asarray(metrics["health/finite"]).reshape(len(run_dirs), -1)
    if np.all(healthy > 0):
        return
    k, i = np.unravel_index(int(np.argmin(healthy)), healthy.shape)
    bad = chunks_done * chunk_len + int(i) + 1
    kept = [h.checkpointer.kept() for h in hooks_per_run[k] if hasattr(h, "checkpointer")]
    where = f" of {run_dirs[k]}" if sweep else ""
    raise TrainingDiverged(f"non-finite loss or parameters in the chunk ending at iteration {bad}{where}; "
                           + (kept[0] if kept else f"checkpoints are in {run_dirs[k] / 'checkpoints'}"))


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
    write_json(run_dir / "results.json", results)
    try:
        from icarus_jax.train.curves import plot_learning_curve
        plot_learning_curve(run_dir)
    except Exception as err:  # a plot must never lose a finished run
        log(f"learning-curve plot skipped: {err}")
    return results
