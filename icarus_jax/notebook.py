"""Helpers for the Colab notebook: training with a live progress line and learning curves, and
figures and videos shown inline.

Figures are drawn with matplotlib's object API on an Agg canvas and shown as PNG images, so they
display the same in Colab, Jupyter and a headless CI kernel whatever matplotlib backend is active.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

from icarus_jax.progress import read_metrics

_PROGRESS_LINE = re.compile(r"^\[[#-]+\]")  # a ProgressBar line starts with its bar


def in_colab() -> bool:
    """Whether this kernel runs in Google Colab."""
    return "google.colab" in sys.modules


def curves_figure(records: list[dict[str, Any]]):
    """Learning curves of a run's metrics records: success rates, curriculum stage, and the
    reward per step by term, against env steps."""
    from matplotlib.figure import Figure

    steps = [r["env_steps"] for r in records]
    fig = Figure(figsize=(15, 4))
    ax_success, ax_stage, ax_reward = fig.subplots(1, 3)
    for key, label in (("curriculum/success_rate", "rolling success rate"),
                       ("episode/success", "episode success"), ("episode/gate_fraction", "gate fraction")):
        ax_success.plot(steps, [r.get(key, math.nan) for r in records], label=label)
    ax_success.set(xlabel="env steps", ylim=(-0.02, 1.02), title="success")
    ax_success.legend(fontsize=8)
    stages = [r.get("curriculum/stage", math.nan) for r in records]
    top = max([1] + [int(x) for x in stages if math.isfinite(x)])
    ax_stage.step(steps, stages, where="post", color="k")
    ax_stage.set(xlabel="env steps", ylabel="stage", title="curriculum stage", ylim=(-0.3, top + 0.3),
                 yticks=range(top + 1))
    last = records[-1] if records else {}
    terms = sorted(k for k in last if k.startswith("reward/") and k != "reward/total")
    for key in terms:
        ax_reward.plot(steps, [r.get(key, math.nan) for r in records], lw=1, label=key[len("reward/"):])
    ax_reward.plot(steps, [r.get("reward/total", math.nan) for r in records], color="k", lw=2, label="total")
    ax_reward.set(xlabel="env steps", title="reward per step, by term")
    ax_reward.legend(fontsize=7, ncol=2)
    for ax in (ax_success, ax_stage, ax_reward):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def figure_png(fig) -> bytes:
    """A matplotlib Figure as PNG bytes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    return buf.getvalue()


def curves_image(run_dir: str | os.PathLike):
    """The run's learning curves (from its metrics.jsonl) as an IPython Image, or a note if empty."""
    from IPython.display import Image, Pretty

    records = read_metrics(run_dir)
    if not records:
        return Pretty("no metrics yet (the first chunk is compiling)")
    return Image(data=figure_png(curves_figure(records)), format="png")


class _LiveStream(io.TextIOBase):
    """Stands in for stdout during training: progress lines update one display in place and
    redraw the curves (at most every `refresh_s`); any other line passes through."""

    def __init__(self, run_dir: Path, refresh_s: float, passthrough):
        from IPython.display import Pretty, display

        self._pretty = Pretty
        self.run_dir, self.refresh_s, self.passthrough = run_dir, refresh_s, passthrough
        self.status = display(Pretty("compiling the training step..."), display_id=True)
        self.curves = display(Pretty(""), display_id=True)
        self.last_draw = -math.inf
        self.pending = ""

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        self.pending += text
        *lines, self.pending = re.split(r"[\r\n]", self.pending)
        for line in lines:
            if _PROGRESS_LINE.match(line):
                self.status.update(self._pretty(line))
                if time.monotonic() - self.last_draw >= self.refresh_s:
                    self.redraw()
            elif line.strip():
                self.passthrough.write(line + "\n")
        return len(text)

    def redraw(self) -> None:
        self.curves.update(curves_image(self.run_dir))
        self.last_draw = time.monotonic()


def train_live(config, run_dir: str | os.PathLike, *, refresh_s: float = 5.0) -> dict:
    """`icarus_jax.train.loop.train` with its progress line and the learning curves shown live.

    Interrupting the kernel stops training cleanly: the loop finishes its chunk, saves a
    checkpoint and the final policy, and returns results with status "interrupted".
    """
    from icarus_jax.train.loop import train

    run_dir = Path(run_dir)
    live = _LiveStream(run_dir, refresh_s, passthrough=sys.stdout)
    try:
        with contextlib.redirect_stdout(live):
            results = train(config, run_dir, show_progress=True)
    finally:
        live.write("\n")
    live.redraw()
    return results


def episode_video(result, stem: str | os.PathLike, episode: int | None = None) -> str:
    """Render one episode of an `evaluate(..., trajectories=True)` result to `stem`.mp4 (or .gif
    without imageio-ffmpeg); the default episode is the first completed one, else the first."""
    import importlib.util

    from icarus_jax.eval import video

    if episode is None:
        episode = video.pick_episode(result.episodes)
    suffix = ".mp4" if importlib.util.find_spec("imageio_ffmpeg") else ".gif"
    path = os.fspath(stem) + suffix
    arrays = video.episode_arrays(result.trajectories, result.episodes, episode)
    return video.write_episode_video(**arrays, path=path, dt_s=result.dt_s)


def show_video(path: str | os.PathLike):
    """An MP4 or GIF file as an inline display object."""
    from IPython.display import Image, Video

    path = os.fspath(path)
    if path.lower().endswith(".gif"):
        return Image(filename=path)
    return Video(path, embed=True, width=480)
