"""Does every seed learn to race? Train N seeds of a preset and say, per seed, when and how well.

    python -m bench.reliability --seeds 3 --out R [--seed-base 0] [--sweep] [-- TRAIN FLAGS...]
    python -m bench.reliability --analyse R [R ...] [--json out.json] [--heldout 1000]

The first form trains seeds seed-base .. seed-base + N - 1, one `python -m icarus_jax.train
--seed S --out R/seed_S` after the other (each command timed from launch to exit, as a user runs
it), or all at once as one seed sweep (`--sweep`: `--seeds N`, one compiled program; on a GPU),
then analyses them. A seed whose run already finished is not trained again; an unfinished one
is resumed, so a killed benchmark carries on. Flags after `--` go to every training command.
The second form only analyses run folders (a run, or a folder of seed_<s>/ runs).

Per seed it prints: the command's wall time; env steps (M) and wall time (s) at which each
stage was first reached and at which the validation episodes (the ones that choose best/) first
graded B, A and S, and at which the Track Alpha benchmark first graded S; promotions and demotions (and the most demotions of any one stage); the
share of the new stage's course-start episodes ended by gate-budget expiry within 2M env steps
after each promotion (the worst promotion; the hover trap shows as a high share); the final
policy's and best/'s Track Alpha grades, completion and mean lap. With `--cadence K`, also the
Track Alpha grade and lap of the policy best/ would have held had the run evaluated only every K
iterations (and at its end), picked by the same validation rule from the run's own evaluations:
what a sparser evaluation cadence would have shipped, without training again. With `--heldout N`, best/ also
flies N held-out random courses and the same courses under `random_max` (one compiled evaluator
shared by every seed): completion and crash shares. The summary line counts seeds whose best/ is
S. `--json` writes every row and every promotion's numbers.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import print_table, write_json
from icarus_jax.progress import read_metrics

GRADES = ("B", "A", "S")
GRADE_ORDER = {"S": 0, "A": 1, "B": 2, "C": 3, "D": 4}
AFTER_PROMOTION_STEPS = 2_000_000  # the budget-expiry share is measured over this span
WALL_FILE = "command_wall_s.json"  # the training command's launch-to-exit time, written here


def _letter(grade: str | None) -> str | None:
    return grade.split()[0] if grade else None


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def budget_expiry_after(records: list[dict], start: int, end: int) -> float | None:
    """Mean share of the current stage's course-start episodes ended by budget expiry over
    records[start:end] (runs from before that metric existed: all episodes' time-outs)."""
    key = "episode/stage_budget_expired"
    span = records[start:end]
    if span and key not in span[0]:
        key = "episode/timed_out"
    values = [r[key] for r in span if key in r and r.get("episodes", 1) > 0]
    return float(np.mean(values)) if values else None


def promotions(records: list[dict]) -> list[dict[str, Any]]:
    """Every stage change: where, which way, and for promotions the expiry share after it."""
    events = []
    for i in range(1, len(records)):
        before, after = records[i - 1].get("curriculum/stage", 0), records[i].get("curriculum/stage", 0)
        if after == before:
            continue
        steps = records[i]["env_steps"]
        end = next((j for j in range(i, len(records))
                    if records[j]["env_steps"] > steps + AFTER_PROMOTION_STEPS
                    or records[j].get("curriculum/stage", 0) != after), len(records))
        events.append({"iteration": int(records[i]["iteration"]), "env_steps": steps,
                       "wall_s": records[i].get("wall_s"), "from": int(before), "to": int(after),
                       "kind": "promotion" if after > before else "demotion",
                       "budget_expired_after": budget_expiry_after(records, i, end) if after > before else None})
    return events


def best_at_cadence(evals: list[dict], every: int) -> dict | None:
    """The evaluation best/ would hold had only iterations that are multiples of `every`, and the
    last evaluation, been scored: the first smallest `selection_key`, as training picks it."""
    from icarus_jax.eval.selection import selection_key
    if not evals:
        return None
    kept = [d for d in evals if int(d.get("iteration", 0)) % every == 0] + [evals[-1]]
    return min(kept, key=selection_key)  # min keeps the first of equal keys, as training does


def analyse_run(run: Path, cadence: int = 0) -> dict[str, Any]:
    """One seed's row (see the module docstring)."""
    records = read_metrics(run)
    config = _read(run / "config.json") or {}
    results = _read(run / "results.json") or {}
    events = promotions(records)
    row: dict[str, Any] = {"run": str(run), "seed": config.get("seed"), "status": results.get("status", "running"),
                           "env_steps": records[-1]["env_steps"] if records else 0.0}
    wall = _read(run / WALL_FILE)
    row["command_s"] = wall["wall_s"] if wall else None
    row["loop_s"] = results.get("wall_s")
    for stage in range(1, 1 + max([int(r.get("curriculum/stage", 0)) for r in records] + [0])):
        first = next((e for e in events if e["kind"] == "promotion" and e["to"] == stage), None)
        if first:
            row[f"stage{stage}_M"] = first["env_steps"] / 1e6
            row[f"stage{stage}_s"] = first["wall_s"]
    evals = sorted((_read(p) or {} for p in (run / "eval").glob("eval_*.json")), key=lambda d: d.get("env_steps", 0))
    for grade in GRADES:
        hit = next((d for d in evals if GRADE_ORDER.get(_letter(
            (d.get("validation") or {}).get("kpis", {}).get("grade")), 9) <= GRADE_ORDER[grade]), None)
        row[f"val_{grade}_M"] = hit["env_steps"] / 1e6 if hit else None
        row[f"val_{grade}_s"] = hit.get("wall_s") if hit else None
    alpha_s = next((d for d in evals if _letter(d.get("kpis", {}).get("grade")) == "S"), None)
    row["alpha_S_M"] = alpha_s["env_steps"] / 1e6 if alpha_s else None  # the benchmark's first S
    row["alpha_S_s"] = alpha_s.get("wall_s") if alpha_s else None
    row["promotions"] = sum(e["kind"] == "promotion" for e in events)
    row["demotions"] = sum(e["kind"] == "demotion" for e in events)
    per_stage = [sum(e["kind"] == "demotion" and e["from"] == s for e in events) for s in range(1, 8)]
    row["most_demotions_of_a_stage"] = max(per_stage)
    shares = [e["budget_expired_after"] for e in events if e["budget_expired_after"] is not None]
    row["worst_expiry_after_promotion"] = max(shares) if shares else None
    last = evals[-1] if evals else None
    row["final_grade"] = _letter(last["kpis"]["grade"]) if last else None
    row["final_completion"] = last["kpis"]["completion_rate"] if last else None
    best = _read(run / "best" / "eval.json")
    row["best_grade"] = _letter(best["kpis"]["grade"]) if best else None
    row["best_completion"] = best["kpis"]["completion_rate"] if best else None
    row["best_lap_s"] = best["kpis"]["mean_lap_time_s"] if best else None
    row["best_at_M"] = best["env_steps"] / 1e6 if best and "env_steps" in best else None
    row["evaluations"] = len(evals)
    if cadence:
        sparse = best_at_cadence(evals, cadence)
        row[f"best_every{cadence}_grade"] = _letter(sparse["kpis"]["grade"]) if sparse else None
        row[f"best_every{cadence}_lap_s"] = sparse["kpis"]["mean_lap_time_s"] if sparse else None
    row["events"] = events
    return row


HELDOUT_COURSES = ("random", "random_max")


def add_heldout(rows: list[dict], episodes: int) -> None:
    """Score each row's best/ on `episodes` held-out courses of each HELDOUT_COURSES family."""
    from icarus_jax.eval.rollout import evaluate
    from icarus_jax.train.policy import load_policy
    for row in rows:
        best = Path(row["run"]) / "best"
        if not best.is_dir():
            continue
        policy_fn, params, meta = load_policy(str(best))
        mode = (meta.get("config") or {}).get("action_mode", "ctbr")
        for course in HELDOUT_COURSES:
            k = evaluate(policy_fn, params, episodes=episodes, course=course, action_mode=mode).kpis
            row[f"{course}_completion"] = k["completion_rate"]
            row[f"{course}_crash"] = k["crash_rate"]
        print(f"held-out {row['run']}: " + ", ".join(
            f"{c} {row[f'{c}_completion']:.3f} (crash {row[f'{c}_crash']:.3f})" for c in HELDOUT_COURSES), flush=True)


def run_folders(path: Path) -> list[Path]:
    seeds = sorted(path.glob("seed_*"), key=lambda p: int(p.name.split("_")[1]))
    return seeds or [path]


COLUMNS = ["seed", "command_s", "env_steps", "stage1_M", "stage2_M", "val_B_M", "val_A_M", "val_S_M",
           "alpha_S_M", "alpha_S_s", "promotions", "demotions", "worst_expiry_after_promotion", "final_grade",
           "best_grade", "best_completion", "best_lap_s"]


HELDOUT_COLUMNS = [f"{c}_{k}" for c in HELDOUT_COURSES for k in ("completion", "crash")]


def summarize(rows: list[dict]) -> dict[str, Any]:
    s_rows = [r for r in rows if r.get("best_grade") == "S"]
    heldout = {f"min_{c}": min((r[c] for r in rows if c in r), default=None) for c in HELDOUT_COLUMNS[::2]}
    to_s = [r["val_S_M"] for r in rows if r.get("val_S_M") is not None]
    return {"seeds": len(rows), "best_S": len(s_rows),
            "best_below_A": sum(GRADE_ORDER.get(r.get("best_grade") or "D", 4) > GRADE_ORDER["A"] for r in rows),
            "median_val_S_M": float(np.median(to_s)) if to_s else None,
            "worst_expiry_after_promotion": max([r["worst_expiry_after_promotion"] for r in rows
                                                 if r["worst_expiry_after_promotion"] is not None], default=None),
            "most_demotions_of_a_stage": max([r["most_demotions_of_a_stage"] for r in rows], default=0),
            **heldout}


def report(paths: list[Path], json_path: str | None, heldout: int = 0, cadence: int = 0) -> list[dict]:
    rows = [analyse_run(run, cadence) for root in paths for run in run_folders(root)]
    if heldout:
        add_heldout(rows, heldout)
    extra = [f"best_every{cadence}_grade", f"best_every{cadence}_lap_s"] if cadence else []
    print_table(rows, COLUMNS + ["evaluations"] + extra + (HELDOUT_COLUMNS if heldout else []))
    summary = summarize(rows)
    print(f"best/ grade S: {summary['best_S']} of {summary['seeds']} seeds; below A: {summary['best_below_A']}; "
          f"median env steps to validation S: {summary['median_val_S_M']}M; worst budget-expiry share after a "
          f"promotion: {summary['worst_expiry_after_promotion']}; most demotions of one stage: "
          f"{summary['most_demotions_of_a_stage']}" + "".join(
              f"; lowest {c.removeprefix('min_')}: {v:.3f}" for c, v in summary.items()
              if c.startswith("min_") and v is not None))
    write_json(json_path, {"rows": rows, "summary": summary})
    return rows


def _train(cmd: list[str], wall_file: Path | None) -> int:
    print("$", " ".join(cmd), flush=True)
    t0 = time.monotonic()
    rc = subprocess.call(cmd)
    wall = time.monotonic() - t0
    if wall_file is not None and rc == 0:
        wall_file.write_text(json.dumps({"wall_s": wall, "command": cmd}))
    print(f"exit {rc} after {wall:.0f} s", flush=True)
    return rc


def train_seeds(out: Path, seeds: list[int], sweep: bool, flags: list[str]) -> None:
    train = [sys.executable, "-m", "icarus_jax.train"]
    if sweep:
        done = (_read(out / "sweep.json") or {}).get("status") == "finished"
        if not done:
            resume = (out / "sweep.json").is_file()
            cmd = train + (["--resume", str(out)] if resume else
                           ["--seeds", str(len(seeds)), "--seed", str(seeds[0]), "--out", str(out), *flags])
            _train(cmd + ["--no-progress"], out / WALL_FILE if not resume else None)
        return
    for s in seeds:
        run = out / f"seed_{s}"
        if (_read(run / "results.json") or {}).get("status") == "finished":
            continue
        resume = (run / "config.json").is_file()
        cmd = train + (["--resume", str(run)] if resume else ["--seed", str(s), "--out", str(run), *flags])
        _train(cmd + ["--no-progress"], run / WALL_FILE if not resume else None)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    flags = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=3, help="how many seeds to train")
    p.add_argument("--seed-base", type=int, default=0)
    p.add_argument("--out", default=None, help="folder of the seeds' runs (train mode)")
    p.add_argument("--sweep", action="store_true", help="all seeds in one compiled sweep")
    p.add_argument("--analyse", nargs="+", default=None, help="only analyse these run folders")
    p.add_argument("--json", default=None)
    p.add_argument("--heldout", type=int, default=0, metavar="N",
                   help="also score every best/ on N held-out random and random_max courses (1000 is the target's)")
    p.add_argument("--cadence", type=int, default=0, metavar="K",
                   help="also the grade best/ would have had with an evaluation only every K iterations")
    args = p.parse_args(argv)
    if args.cadence < 0:
        p.error(f"--cadence must be >= 0 (0: off), got {args.cadence}")
    if args.analyse:
        report([Path(a) for a in args.analyse], args.json, args.heldout, args.cadence)
        return
    if not args.out:
        p.error("--out is required to train (or --analyse RUN...)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.seed_base, args.seed_base + args.seeds))
    train_seeds(out, seeds, args.sweep, flags)
    report([out], args.json or str(out / "reliability.json"), args.heldout, args.cadence)


if __name__ == "__main__":
    main()
