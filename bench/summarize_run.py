"""Print a run's learning curve as a short table: `python -m bench.summarize_run RUN_DIR [ROWS]`."""

from __future__ import annotations

import sys

from icarus_jax.progress import read_metrics

COLUMNS = [("iteration", "it"), ("env_steps", "steps"), ("wall_s", "wall_s"), ("curriculum/stage", "stage"),
           ("curriculum/success_rate", "win_succ"), ("episode/success", "succ"),
           ("episode/gates_passed", "gates"), ("episode/crashed", "crash"), ("episode/timed_out", "tout"),
           ("episode/length_steps", "len"), ("reward/total", "rew"), ("policy/std", "std")]


def main() -> None:
    run_dir = sys.argv[1]
    rows = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    records = read_metrics(run_dir)
    if not records:
        print(f"{run_dir}: no metrics")
        return
    stride = max(1, len(records) // rows)
    picked = records[::stride] + ([records[-1]] if (len(records) - 1) % stride else [])
    print(" ".join(f"{short:>9}" for _, short in COLUMNS))
    for r in picked:
        print(" ".join(f"{r.get(k, float('nan')):>9.4g}" for k, _ in COLUMNS))


if __name__ == "__main__":
    main()
