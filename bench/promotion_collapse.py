"""What happened around each promotion of a seed sweep (or one run): read from metrics.jsonl.

    python -m bench.promotion_collapse RUN [RUN ...] [--window 20] [--json out.json]

For every seed folder (RUN/seed_<s>/, or RUN itself for a single run) and every stage change: the
iteration and env steps, the success rate of the stage's own episodes in the `--window`
iterations before and after it, the lowest windowed success afterwards, the value loss, raw
advantage scale and explained variance just before and just after, demotions, and whether the run
collapsed (a stage >= 1 whose own-episode success stayed below 0.05 for its last `--window`
iterations). Ends with one line per run folder: seeds collapsed, promotions, demotions.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from icarus_jax.progress import read_metrics

KEYS = ("loss/value", "advantage/raw_std", "value/explained_variance", "episode/stage_success",
        "episode/mixed_success", "curriculum/success_rate")


def _mean(records, key):
    vals = [r[key] for r in records if key in r and np.isfinite(r[key])]
    return float(np.mean(vals)) if vals else None


def analyse(run: Path, window: int) -> dict:
    records = read_metrics(run)
    if not records:
        return {"run": str(run), "records": 0}
    stages = np.array([r.get("curriculum/stage", 0) for r in records])
    changes = [i for i in range(1, len(records)) if stages[i] != stages[i - 1]]
    events = []
    for i in changes:
        before, after = records[max(0, i - window):i], records[i:i + window]
        later = records[i:(changes[changes.index(i) + 1] if i != changes[-1] else len(records))]
        rolling = [_mean(later[j:j + window], "episode/stage_success") for j in range(0, max(1, len(later) - window + 1))]
        rolling = [x for x in rolling if x is not None]
        events.append({
            "iteration": records[i]["iteration"], "env_steps": records[i]["env_steps"],
            "from_stage": int(stages[i - 1]), "to_stage": int(stages[i]),
            "kind": "promotion" if stages[i] > stages[i - 1] else "demotion",
            **{f"before/{k}": _mean(before, k) for k in KEYS},
            **{f"after/{k}": _mean(after, k) for k in KEYS},
            "lowest_windowed_stage_success_after": min(rolling) if rolling else None,
        })
    tail = records[-window:]
    collapsed = int(stages[-1]) >= 1 and (_mean(tail, "episode/stage_success") or 0.0) < 0.05
    return {"run": str(run), "records": len(records), "final_stage": int(stages[-1]),
            "promotions": sum(e["kind"] == "promotion" for e in events),
            "demotions": sum(e["kind"] == "demotion" for e in events),
            "collapsed": collapsed, "events": events}


def run_folders(path: Path) -> list[Path]:
    seeds = sorted(path.glob("seed_*"), key=lambda p: int(p.name.split("_")[1]))
    return seeds or [path]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--window", type=int, default=20, help="iterations before/after a stage change")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    out = []
    for root in map(Path, args.runs):
        rows = [analyse(r, args.window) for r in run_folders(root)]
        for row in rows:
            for e in row.get("events", []):
                def fmt(k):
                    v = e[k]
                    return "   -  " if v is None else f"{v:6.3f}"
                print(f"{row['run']}: {e['kind']} {e['from_stage']}->{e['to_stage']} at it {e['iteration']} "
                      f"({e['env_steps'] / 1e6:.1f}M): stage success {fmt('before/episode/stage_success')} -> "
                      f"{fmt('after/episode/stage_success')} (lowest after {fmt('lowest_windowed_stage_success_after')}), "
                      f"value loss {fmt('before/loss/value')} -> {fmt('after/loss/value')}, adv std "
                      f"{fmt('before/advantage/raw_std')} -> {fmt('after/advantage/raw_std')}, expl. var "
                      f"{fmt('before/value/explained_variance')} -> {fmt('after/value/explained_variance')}")
        print(f"{root}: {sum(r.get('collapsed', False) for r in rows)}/{len(rows)} collapsed, "
              f"final stages {[r.get('final_stage') for r in rows]}, promotions "
              f"{sum(r.get('promotions', 0) for r in rows)}, demotions {sum(r.get('demotions', 0) for r in rows)}")
        out.append({"root": str(root), "runs": rows})
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
