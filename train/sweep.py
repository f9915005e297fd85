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
from icarus_jax.config import ConfigError, TrainConfig, config_hash
from icarus_jax.eval.grade import GRADE_LETTERS
from icarus_jax.progress import SweepProgressBar
from icarus_jax.train.hooks import Callback, close_all, standard_callbacks
from icarus_jax.train.loop import (
    RunError, default_evaluator, env_for, finish_run, prepare_run_dir, run_chunks, total_chunks)
from icarus_jax.train.step import init_sweep_state, make_train_chunk, stack_states, unalias

SWEEP_FILE = "sweep.json"
SWEEP_VERSION = "1.0"
SUMMARY_GRADES = ("B", "A", "S")  # the summary's "first reached" columns


def seed_dir(run_dir: Path, seed: int) -> Path:
    return Path(run_dir) / f"seed_{int(seed)}"


def is_sweep(run_dir: str | Path) -> bool:
    return (Path(run_dir) / SWEEP_FILE).is_file()


def _prepare(config: TrainConfig, run_dir: Path, n_seeds: int | None, resume: bool
             ) -> tuple[TrainConfig, list[int]]:
    sweep_file = run_dir / SWEEP_FILE
    if resume:
        if not sweep_file.is_file():
            raise RunError(f"--resume {run_dir}: no seed sweep there ({SWEEP_FILE} missing)")
        seeds = [int(s) for s in json.loads(sweep_file.read_text())["seeds"]]
        configs = [prepare_run_dir(config, seed_dir(run_dir, s), True) for s in seeds]
        base = dataclasses.replace(configs[0], seed=seeds[0])
        for s, c in zip(seeds, configs):
            if c.seed != s or dataclasses.replace(c, seed=seeds[0]) != base:
                raise RunError(f"{seed_dir(run_dir, s) / 'config.json'}: differs from the sweep's other "
                               "seeds in more than the seed")
        return base, seeds
    if n_seeds is None or not 1 <= n_seeds <= 1024:
        raise ConfigError(f"seeds={n_seeds!r}: must be in [1, 1024]")
    if sweep_file.exists() or (run_dir / "config.json").exists():
        raise RunError(f"{run_dir} already holds a run; pass --resume {run_dir} or another --out")
    config.validate()
    if config.devices != "1":
        raise ConfigError(f"devices={config.devices!r}: a seed sweep runs on one device")
    seeds = [config.seed + k for k in range(n_seeds)]
    for s in seeds:
        prepare_run_dir(dataclasses.replace(config, seed=s), seed_dir(run_dir, s), False)
    _write(run_dir, {"version": SWEEP_VERSION, "seeds": seeds, "status": "running",
                     "config_hash": config_hash(config)})
    return config, seeds


def _write(run_dir: Path, doc: dict) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / SWEEP_FILE).write_text(json.dumps(doc, indent=2, default=float))


def _restore(ts, checkpointers: list[TrainCheckpointer], run_dir: Path, log):
    """Every seed's checkpoint of the newest iteration all seeds have, stacked; or `ts` if none."""
    latest = [c.latest() for c in checkpointers]
    if all(it is None for it in latest):
        log(f"no checkpoint in {run_dir} yet: starting from iteration 0")
        return ts
    if any(it is None for it in latest):
        raise CheckpointError(f"{run_dir}: some seeds have checkpoints and others none ({latest})")
    it = min(latest)
    host = jax.device_get(ts)
    parts = [c.restore(jax.tree_util.tree_map(lambda x: x[k], host), it)[0] for k, c in enumerate(checkpointers)]
    ts = unalias(stack_states(parts))
    log(f"resumed the sweep {run_dir} at iteration {it} ({float(ts.env_steps[0]):,.0f} env steps per seed)")
    return ts


def train_sweep(config: TrainConfig, run_dir: str | Path, *, n_seeds: int | None = None, resume: bool = False,
                show_progress: bool = True, evaluator: Callable[[Any], list] | None = None,
                callbacks: list[Callback] | None = None, log: Callable[[str], None] = print) -> dict:
    """Train seeds config.seed, ..., config.seed + n_seeds - 1 at once into run_dir/seed_<s>/
    (or resume the sweep in run_dir); returns the summary written to run_dir/sweep.json.

    Each callback is called once per seed per chunk; metrics["seed"] says which. A user
    `evaluator` takes the stacked parameters and returns one results document per seed.
    `summary_table(summary)` prints the summary."""
    run_dir = Path(run_dir)
    config, seeds = _prepare(config, run_dir, n_seeds, resume)
    env = env_for(config)
    dirs = [seed_dir(run_dir, s) for s in seeds]
    configs = [dataclasses.replace(config, seed=s) for s in seeds]
    checkpointers = [TrainCheckpointer(d, keep=config.keep_checkpoints) for d in dirs]
    ts = init_sweep_state(config, env, seeds)
    if resume:
        ts = _restore(ts, checkpointers, run_dir, log)
    if evaluator is None and config.eval_every_chunks > 0:
        evaluator = default_evaluator(config, n_seeds=len(seeds))
    chunk = make_train_chunk(config, env, sweep=True)
    total = total_chunks(config) * config.iterations_per_chunk * config.steps_per_iteration
    start_iteration = int(np.min(np.asarray(ts.iteration)))
    bar = SweepProgressBar(total, seeds, start_steps=start_iteration * config.steps_per_iteration) \
        if show_progress else None
    hooks_per_run, keepers = [], []
    for c, d, ckpt in zip(configs, dirs, checkpointers):
        hooks, keeper = standard_callbacks(c, d, ckpt, bar)
        hooks_per_run.append(hooks + list(callbacks or []))
        keepers.append(keeper)
    try:
        ts, run = run_chunks(config, chunk, ts, evaluator, hooks_per_run, dirs, sweep=True, seeds=seeds)
    finally:
        close_all([h for hooks in hooks_per_run for h in hooks])
    if bar is not None:
        bar.close()
    host = jax.device_get(ts)
    results = [finish_run(c, d, jax.tree_util.tree_map(lambda x: x[k], host), run, start_iteration, keeper, log)
               for k, (c, d, keeper) in enumerate(zip(configs, dirs, keepers))]
    summary = sweep_summary(run_dir, seeds)
    summary.update({"version": SWEEP_VERSION, "seeds": seeds, "config_hash": config_hash(config),
                    "status": "interrupted" if run["stopped_by"] else "finished",
                    "stopped_by": run["stopped_by"], "wall_s": run["wall_s"],
                    "compile_and_first_chunk_s": run["compile_and_first_chunk_s"],
                    "chunk_compiles": chunk._cache_size(),
                    "env_steps_per_s": sum(r["env_steps"] for r in results)
                    - len(seeds) * start_iteration * config.steps_per_iteration})
    summary["env_steps_per_s"] /= max(run["wall_s"], 1e-9)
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
    """The summary as a text table: one line per seed."""
    def steps(entry):
        return "-" if entry is None else f"{entry['env_steps'] / 1e6:.1f}M/{entry['wall_s']:.0f}s"

    head = (f"{'seed':>5} {'final':>5} {'lap_s':>6} {'best':>4} {'best_lap':>8} "
            + " ".join(f"{'to ' + g:>13}" for g in SUMMARY_GRADES) + f" {'stage':>5} {'prom':>4} {'dem':>4}")
    lines = [head]
    for r in summary["per_seed"]:
        lap = "-" if r["final_lap_s"] is None else f"{r['final_lap_s']:.2f}"
        best_lap = "-" if r["best_lap_s"] is None else f"{r['best_lap_s']:.2f}"
        firsts = " ".join(f"{steps(r['first_reached'].get('benchmark_' + g)):>13}" for g in SUMMARY_GRADES)
        lines.append(f"{r['seed']:>5} {r['final_grade'] or '-':>5} {lap:>6} {r['best_grade'] or '-':>4} "
                     f"{best_lap:>8} {firsts} {r['stage'] if r['stage'] is not None else '-':>5} "
                     f"{r['promotions'] if r['promotions'] is not None else '-':>4} "
                     f"{r['demotions'] if r['demotions'] is not None else '-':>4}")
    return "\n".join(lines)
