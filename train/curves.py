"""The learning-curve PNG of a run: success rate, stage and gates passed against env steps and
wall-clock, plus the per-term reward breakdown."""

from __future__ import annotations

from pathlib import Path

from icarus_jax.progress import read_metrics


def plot_learning_curve(run_dir: str | Path, out: str | Path | None = None) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    records = read_metrics(run_dir)
    if not records:
        raise ValueError(f"{run_dir}: no metrics to plot")
    steps = [r["env_steps"] for r in records]
    wall = [r.get("wall_s", 0.0) for r in records]
    fig, axes = plt.subplots(2, 2, figsize=(12, 7))
    ax = axes[0, 0]
    ax.plot(steps, [r.get("curriculum/success_rate", 0) for r in records], label="window success rate")
    ax.plot(steps, [r.get("episode/success", 0) for r in records], alpha=0.5, label="episode success")
    ax.plot(steps, [r.get("episode/gate_fraction", 0) for r in records], alpha=0.5, label="gate fraction")
    ax.set_xlabel("env steps"); ax.set_ylim(-0.02, 1.02); ax.legend(); ax.set_title("success")
    ax = axes[0, 1]
    ax.plot(wall, [r.get("curriculum/stage", 0) for r in records], color="k")
    ax.set_xlabel("wall-clock s"); ax.set_ylabel("curriculum stage"); ax.set_title("stage")
    ax = axes[1, 0]
    ax.plot(steps, [r.get("episode/gates_passed", 0) for r in records])
    ax.set_xlabel("env steps"); ax.set_title("gates passed per finished episode")
    ax = axes[1, 1]
    for key in sorted(k for k in records[-1] if k.startswith("reward/") and k != "reward/total"):
        ax.plot(steps, [r.get(key, 0) for r in records], label=key[7:])
    ax.set_xlabel("env steps"); ax.set_title("reward per step, by term"); ax.legend(fontsize=7)
    fig.tight_layout()
    out = Path(out) if out else run_dir / "learning_curve.png"
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
