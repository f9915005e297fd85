"""Seed sweeps: N seeds trained at once in one compiled program (the chunk vmapped over a stack of
TrainStates, each seed with its own env batch), each seed its own run folder, and a summary of
when each seed reached each grade.

RUN/sweep.json names the seeds and, once done, holds the summary; RUN/seed_<s>/ is a complete run
folder (config.json with seed s, metrics.jsonl, eval/, best/, policy/, checkpoints/, results.json),
so every tool that reads a run reads one seed of a sweep.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from icarus_jax.checkpoint import CheckpointError, TrainCheckpointer
from icarus_jax.config import TrainConfig, config_hash
from icarus_jax.errors import ConfigError
from icarus_jax.eval.grade import GRADE_LETTERS
from icarus_jax.progress import SweepProgressBar
from icarus_jax.runfiles import read_json, write_json
from icarus_jax.train.hooks import Callback, close_all, standard_callbacks
from icarus_jax.train.loop import (
    RunError, default_evaluator, env_for, finish_run, fresh_state_config, guarded, open_run, resume_state,
    run_chunks, validated)
from icarus_jax.train.step import init_sweep_state, make_train_chunk, stack_states, unalias

SWEEP_FILE = "sweep.json"
SWEEP_VERSION = "1.0"
SUMMARY_GRADES = ("B", "A", "S")  # the summary's "first reached" columns


def seed_dir(run_dir: Path, seed: int) -> Path:
    return Path(run_dir) / f"seed_{int(seed)}"


def is_sweep(run_dir: str | Path) -> bool:
    return (Path(run_dir) / SWEEP_FILE).is_file()


def _write(run_dir: Path, doc: dict) -> None:
    write_json(run_dir / SWEEP_FILE, doc)


def _open_sweep(config: TrainConfig, run_dir: Path, n_seeds: int | None, resume: bool, overrides: dict,
                log) -> tuple[list[int], list[tuple[TrainConfig, list, dict]]]:
    """The seeds and, per seed, (config, override history, changes) as `open_run` gives them."""
    if resume:
        seeds = [int(s) for s in read_json(run_dir / SWEEP_FILE)["seeds"]]
        opened = [open_run(config, seed_dir(run_dir, s), True, overrides, log) for s in seeds]
        base = dataclasses.replace(opened[0][0], seed=seeds[0])
        for s, (c, _, _) in zip(seeds, opened):
            if c.seed != s or dataclasses.replace(c, seed=seeds[0]) != base:
                raise RunError(f"{seed_dir(run_dir, s) / 'config.json'}: differs from the sweep's other "
                               "seeds in more than the seed")
        return seeds, opened
    if n_seeds is None or not 1 <= n_seeds <= 1024:
        raise ConfigError(f"seeds={n_seeds!r}: must be in [1, 1024]")
    if (run_dir / SWEEP_FILE).exists() or (run_dir / "config.json").exists():
        raise RunError(f"{run_dir} already holds a run; pass --resume {run_dir} or another --out")
    validated(config, new_run=True)
    if config.devices != "1":
        raise ConfigError(f"devices={config.devices!r}: a seed sweep runs on one device")
    seeds = [config.seed + k for k in range(n_seeds)]
    opened = [open_run(dataclasses.replace(config, seed=s), seed_dir(run_dir, s), False, {}, log) for s in seeds]
    _write(run_dir, {"version": SWEEP_VERSION, "seeds": seeds, "status": "running",
                     "config_hash": config_hash(config)})
    return seeds, opened


def _resume(ts, seeds, opened, checkpointers, dirs, overrides, log):
    """Every seed's checkpoint of the newest iteration all seeds have, stacked (or the fresh
    state if none has one), with the overrides applied; (state, config, wall offset)."""
    latest = [c.latest() for c in checkpointers]
    if any(it is None for it in latest) and not all(it is None for it in latest):
        raise CheckpointError(f"{dirs[0].parent}: some seeds have checkpoints and others none ({latest})")
    common = None if latest[0] is None else min(latest)
    host = jax.device_get(ts)
    parts, configs, walls = [], [], []
    for k, (ckpt, d, (config, history, changes)) in enumerate(zip(checkpointers, dirs, opened)):
        part, config, wall = resume_state(ckpt, jax.tree_util.tree_map(lambda x: x[k], host), config, d,
                                          history, changes, overrides, log, iteration=common)
        parts.append(part)
        configs.append(config)
        walls.append(wall)
    return unalias(stack_states(parts)), dataclasses.replace(configs[0], seed=seeds[0]), max(walls)


def train_sweep(config: TrainConfig, run_dir: str | Path, *, n_seeds: int | None = None, resume: bool = False,
                overrides: dict | None = None, show_progress: bool = True,
                evaluator: Callable[[Any], list] | None = None, callbacks: list[Callback] | None = None,
                log: Callable[[str], None] = print) -> dict:
    """Train seeds config.seed, ..., config.seed + n_seeds - 1 at once into run_dir/seed_<s>/
    (or resume the sweep in run_dir, `overrides` applied to every seed as `train` does); returns
    the summary written to run_dir/sweep.json (`summary_table(summary)` prints it).

    Each callback is called once per seed per chunk; metrics["seed"] says which. A user
    `evaluator` takes the stacked parameters and returns one results document per seed."""
    run_dir = Path(run_dir)
    if resume and not is_sweep(run_dir):
        raise RunError(f"--resume {run_dir}: no seed sweep there ({SWEEP_FILE} missing)")

    def body(cleanup, checkpointers):
        return _sweep_locked(config, run_dir, cleanup, checkpointers, n_seeds, resume, overrides or {},
                             show_progress, evaluator, callbacks, log)

    return guarded(run_dir, log, body)


def _sweep_locked(config, run_dir, cleanup, checkpointers, n_seeds, resume, overrides, show_progress,
                  evaluator, callbacks, log) -> dict:
    seeds, opened = _open_sweep(config, run_dir, n_seeds, resume, overrides, log)
    config = dataclasses.replace(opened[0][0], seed=seeds[0])
    dirs = [seed_dir(run_dir, s) for s in seeds]
    checkpointers += [TrainCheckpointer(d, keep=config.keep_checkpoints, log=log) for d in dirs]
    ts = init_sweep_state(fresh_state_config(config, resume), env_for(config), seeds, keep_traced=True)
    wall_offset = 0.0
    if resume:
        ts, config, wall_offset = _resume(ts, seeds, opened, checkpointers, dirs, overrides, log)
    env = env_for(config)
    configs = [dataclasses.replace(config, seed=s) for s in seeds]
    if evaluator is None and config.eval_every_chunks > 0:
        evaluator = default_evaluator(config, n_seeds=len(seeds))
    chunk = make_train_chunk(config, env, sweep=True, keep_traced=True)
    total = config.env_steps_run
    start_iteration = int(np.min(np.asarray(ts.iteration)))
    bar = SweepProgressBar(total, seeds, start_steps=start_iteration * config.steps_per_iteration) \
        if show_progress else None
    hooks_per_run, keepers = [], []
    for c, d, ckpt in zip(configs, dirs, checkpointers):
        hooks, keeper = standard_callbacks(c, d, ckpt, bar)
        hooks_per_run.append(hooks + list(callbacks or []))
        keepers.append(keeper)
    every_hook = [h for hooks in hooks_per_run for h in hooks]
    cleanup.callback(close_all, every_hook)
    ts, run = run_chunks(config, chunk, ts, evaluator, hooks_per_run, dirs, sweep=True, seeds=seeds,
                         wall_offset=wall_offset)
    close_all(every_hook)
    host = jax.device_get(ts)
    results = [finish_run(c, d, jax.tree_util.tree_map(lambda x: x[k], host), run, start_iteration, keeper, log)
               for k, (c, d, keeper) in enumerate(zip(configs, dirs, keepers))]
    summary = sweep_summary(run_dir, seeds)
    done_steps = sum(r["env_steps"] for r in results) - len(seeds) * start_iteration * config.steps_per_iteration
    summary.update({"version": SWEEP_VERSION, "seeds": seeds, "config_hash": config_hash(config),
                    "status": "interrupted" if run["stopped_by"] else "finished",
                    "stopped_by": run["stopped_by"], "wall_s": run["wall_s"],
                    "compile_and_first_chunk_s": run["compile_and_first_chunk_s"],
                    "chunk_compiles": chunk._cache_size(),
                    "env_steps_per_s": done_steps / max(run["wall_s"], 1e-9)})
    _write(run_dir, summary)
    if run["stopped_by"]:
        log(f"stopped by {run['stopped_by']}; checkpoints saved in each {run_dir}/seed_<s>/checkpoints. "
            f"Resume with: python -m icarus_jax.train --resume {run_dir}")
    return summary


def _letter(kpis: dict | None) -> str | None:
    return None if not kpis or "grade" not in kpis else str(kpis["grade"])[0]


def _graded(doc: dict) -> dict[str, dict]:
    """The KPI sets of one evaluation document that carry a grade, by name: the benchmark's, and
    any nested ones (e.g. validation episodes)."""
    out = {"benchmark": doc["kpis"]} if _letter(doc.get("kpis")) else {}
    for name, value in doc.items():
        if isinstance(value, dict) and _letter(value.get("kpis")):
            out[name] = value["kpis"]
    return out


def sweep_summary(run_dir: Path, seeds: list[int]) -> dict:
    """Per seed, from its eval/ files: env steps and wall time at which each evaluation first
    reached grade B, A and S (each graded KPI set apart), and the final and best grades and laps."""
    per_seed = []
    for s in seeds:
        d = seed_dir(run_dir, s)
        docs = [json.loads(p.read_text()) for p in sorted((d / "eval").glob("eval_*.json"))]
        first: dict[str, dict] = {}
        for doc in docs:
            for name, kpis in _graded(doc).items():
                rank = GRADE_LETTERS.index(_letter(kpis))
                for g in SUMMARY_GRADES:
                    key = f"{name}_{g}"
                    if rank <= GRADE_LETTERS.index(g) and key not in first:
                        first[key] = {"iteration": doc.get("iteration"), "env_steps": doc.get("env_steps"),
                                      "wall_s": doc.get("wall_s")}
        results = json.loads((d / "results.json").read_text()) if (d / "results.json").is_file() else {}
        last = docs[-1]["kpis"] if docs else None
        best = results.get("best_eval")
        per_seed.append({
            "seed": s, "first_reached": first,
            "final_grade": _letter(last), "final_lap_s": last.get("mean_lap_time_s") if last else None,
            "final_completion": last.get("completion_rate") if last else None,
            "best_grade": _letter(best), "best_lap_s": best.get("mean_lap_time_s") if best else None,
            "stage": results.get("curriculum_stage"), "promotions": results.get("promotions"),
            "demotions": results.get("demotions"), "env_steps": results.get("env_steps"),
        })
    return {"per_seed": per_seed}


def summary_table(summary: dict) -> str:
    """The summary as a text table: one line per seed; "to X" is the env steps (M) and seconds at
    which the validation score, then the benchmark's, first reached grade X."""
    def steps(entry):
        return "-" if entry is None else f"{entry['env_steps'] / 1e6:.0f}M/{entry['wall_s']:.0f}s"

    def first(r, g):
        return f"{steps(r['first_reached'].get('validation_' + g))} {steps(r['first_reached'].get('benchmark_' + g))}"

    def num(v, fmt="{:.2f}"):
        return "-" if v is None else fmt.format(v)

    head = (f"{'seed':>5} {'final':>5} {'lap_s':>6} {'best':>4} {'best_lap':>8} "
            + " ".join(f"{'to ' + g + ' (val bench)':>23}" for g in SUMMARY_GRADES)
            + f" {'stage':>5} {'prom':>4} {'dem':>4}")
    lines = [head]
    for r in summary["per_seed"]:
        lines.append(f"{r['seed']:>5} {r['final_grade'] or '-':>5} {num(r['final_lap_s']):>6} "
                     f"{r['best_grade'] or '-':>4} {num(r['best_lap_s']):>8} "
                     + " ".join(f"{first(r, g):>23}" for g in SUMMARY_GRADES)
                     + f" {num(r['stage'], '{}'):>5} {num(r['promotions'], '{}'):>4} {num(r['demotions'], '{}'):>4}")
    return "\n".join(lines)
