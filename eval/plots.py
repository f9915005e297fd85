"""Pictures of an evaluation: every episode's path over the gates, and the per-gate reach rates.

Figures are drawn with matplotlib's object API on an Agg canvas (no pyplot, no global backend
switch), so plotting works headless and leaves the caller's matplotlib state alone.
"""

from __future__ import annotations

import os

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from icarus_jax.envs.drone import GATE_FRAME_WIDTH_M
from icarus_jax.eval.kpis import EvalResult

OUTCOME_COLOURS = {"completed": "tab:green", "crashed": "tab:red", "timed out": "tab:orange"}
GATE_COLOUR = "black"


def _outcomes(episodes: dict) -> list[str]:
    return ["completed" if c else "crashed" if x else "timed out"
            for c, x in zip(episodes["completed"], episodes["crashed"], strict=True)]


def _save(fig: Figure, path: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=120)
    return path


def _gate_sets(episodes: dict) -> list[int]:
    """Episodes whose gates to draw: one when every episode flew the same course, else all."""
    gp = episodes["gate_pos"]
    same = np.allclose(gp, gp[:1], atol=1e-6) and np.allclose(episodes["gate_yaw"], episodes["gate_yaw"][:1])
    return [0] if same else list(range(len(gp)))


def _draw_gates(ax_top, ax_side, episodes: dict, index: int, alpha: float, label: bool) -> None:
    n = int(episodes["n_gates"][index])
    for g in range(n):
        c = episodes["gate_pos"][index, g]
        yaw = float(episodes["gate_yaw"][index, g])
        half = float(episodes["gate_size"][index, g]) / 2.0
        outer = half + GATE_FRAME_WIDTH_M
        across = np.array([-np.sin(yaw), np.cos(yaw)])  # the aperture's horizontal extent
        # top view: the gate is a bar across the direction of travel, the opening marked thin
        for a, b, width in ((outer, half, 4.0), (-half, -outer, 4.0), (half, -half, 1.0)):
            p, q = c[:2] + a * across, c[:2] + b * across
            ax_top.plot([p[0], q[0]], [p[1], q[1]], color=GATE_COLOUR, lw=width, alpha=alpha,
                        solid_capstyle="butt", zorder=3)
        # side view (x-z): the aperture square projected onto the x-z plane
        dx = half * across[0]
        xs = [c[0] - dx, c[0] + dx, c[0] + dx, c[0] - dx, c[0] - dx]
        zs = [c[2] - half, c[2] - half, c[2] + half, c[2] + half, c[2] - half]
        ax_side.plot(xs, zs, color=GATE_COLOUR, lw=1.5, alpha=alpha, zorder=3)
        if label:
            ax_top.annotate(str(g + 1), c[:2] + 1.2 * outer * across, fontsize=8, ha="center",
                            va="center", zorder=4)


def plot_trajectories(result: EvalResult, path: str, *, title: str | None = None) -> str:
    """Top view (x-y) and side view (x-z) of every episode over the gates, coloured by outcome."""
    if result.trajectories is None:
        raise ValueError("this result has no trajectories: evaluate(..., trajectories=True)")
    ep = result.episodes
    outcomes = _outcomes(ep)
    fig = Figure(figsize=(12, 6.5))
    ax_top, ax_side = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    gate_sets = _gate_sets(ep)
    for i in gate_sets:
        _draw_gates(ax_top, ax_side, ep, i, alpha=1.0 if len(gate_sets) == 1 else 0.25,
                    label=len(gate_sets) == 1)
    # Draw failures last so they stay visible over the (usually many) completed laps.
    order = sorted(range(result.n_episodes), key=lambda i: outcomes[i] != "completed")
    for i in order:
        end = int(ep["steps"][i]) + 1
        pos = result.trajectories[i, :end, :3]
        colour = OUTCOME_COLOURS[outcomes[i]]
        ax_top.plot(pos[:, 0], pos[:, 1], color=colour, lw=0.7, alpha=0.6)
        ax_side.plot(pos[:, 0], pos[:, 2], color=colour, lw=0.7, alpha=0.6)
        if outcomes[i] == "crashed":
            ax_top.plot(pos[-1, 0], pos[-1, 1], "x", color=colour, ms=6)
            ax_side.plot(pos[-1, 0], pos[-1, 2], "x", color=colour, ms=6)
    starts = ep["start_pos"]
    ax_top.plot(starts[:, 0], starts[:, 1], ".", color="tab:blue", ms=3, zorder=5)
    ax_top.set(xlabel="x (m)", ylabel="y (m)", title="top view", aspect="equal")
    ax_side.set(xlabel="x (m)", ylabel="z (m)", title="side view")
    ax_side.set_ylim(bottom=0.0)
    for ax in (ax_top, ax_side):
        ax.grid(alpha=0.3)
    counts = {k: outcomes.count(k) for k in OUTCOME_COLOURS}
    handles = [Line2D([], [], color=c, label=f"{k} ({counts[k]})") for k, c in OUTCOME_COLOURS.items()]
    handles.append(Line2D([], [], color="tab:blue", marker=".", ls="", label="start"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False)
    fig.suptitle(title or _title(result))
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    return _save(fig, path)


def plot_gate_reach(result: EvalResult, path: str, *, title: str | None = None) -> str:
    """Bar chart of the fraction of episodes that passed each gate: where the policy struggles."""
    reach = result.per_gate["reach_rate"]
    fig = Figure(figsize=(7, 4))
    ax = fig.add_subplot(1, 1, 1)
    gates = np.arange(1, len(reach) + 1)
    bars = ax.bar(gates, 100.0 * reach, color="tab:blue")
    for bar, r in zip(bars, reach, strict=True):
        ax.annotate(f"{r:.0%}", (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                    ha="center", va="bottom", fontsize=8)
    ax.set(xlabel="gate", ylabel="episodes reaching it (%)", ylim=(0, 110), xticks=gates)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title(title or _title(result).replace(": ", ":\n", 1), fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def _title(result: EvalResult) -> str:
    k = result.kpis
    lap = "-" if k["mean_lap_time_s"] is None else f"{k['mean_lap_time_s']:.2f} s"
    return (f"{result.course}, {result.n_episodes} episodes: completion {k['completion_rate']:.0%}, "
            f"crash {k['crash_rate']:.0%}, mean lap {lap}, grade {k['grade'].rsplit(' ', 1)[0]}")


def companion_path(path: str, suffix: str) -> str:
    """`plots/run.png` -> `plots/run_<suffix>.png`: where the CLI puts the second picture."""
    stem, ext = os.path.splitext(path)
    return f"{stem}_{suffix}{ext or '.png'}"
