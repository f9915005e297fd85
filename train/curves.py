"""The learning curves of a run: success rate, stage and gates passed against env steps and
wall-clock, plus the per-term reward breakdown. One figure, for the run's learning_curve.png and
the notebook's live and final curves alike.

Drawn with matplotlib's object API on an Agg canvas (no pyplot), so it renders the same in a
script, Colab, Jupyter or a headless CI kernel whatever backend is active.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from icarus_jax.progress import read_metrics


def learning_curve_figure(records: list[dict[str, Any]]):
    """A matplotlib Figure of a run's metrics records (one per training iteration)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    steps = [r["env_steps"] for r in records]
    wall = [r.get("wall_s", 0.0) for r in records]
    fig = Figure(figsize=(12, 7))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2)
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
    last = records[-1] if records else {}
    for key in sorted(k for k in last if k.startswith("reward/") and k != "reward/total"):
        ax.plot(steps, [r.get(key, 0) for r in records], label=key[len("reward/"):])
    ax.set_xlabel("env steps"); ax.set_title("reward per step, by term"); ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def figure_png(fig, dpi: int = 80) -> bytes:
    """A matplotlib Figure as PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def plot_learning_curve(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Write the run's learning curves (from its metrics.jsonl) to `out` (default
    RUN/learning_curve.png); returns the path."""
    run_dir = Path(run_dir)
    records = read_metrics(run_dir)
    if not records:
        raise ValueError(f"{run_dir}: no metrics to plot")
    out = Path(out) if out else run_dir / "learning_curve.png"
    learning_curve_figure(records).savefig(out, dpi=90)
    return out
