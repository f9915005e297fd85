"""Helpers for the Colab notebook: training with a live progress line and learning curves, and
figures and videos shown inline.

Figures are drawn with matplotlib's object API on an Agg canvas and shown as PNG images, so they
display the same in Colab, Jupyter and a headless CI kernel whatever matplotlib backend is active.
"""

from __future__ import annotations

import io
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from icarus_jax.progress import read_metrics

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
    from IPython.display import Pretty

    records = read_metrics(run_dir)
    if not records:
        return Pretty("no metrics yet (the first chunk is compiling)")
    return png_image(curves_figure(records))


class LiveCurves:
    """A training callback for notebooks: the progress line in one display updated in place, the
    learning curves redrawn from the records received (at most every `refresh_s`), and a line
    per evaluation."""

    def __init__(self, total_steps: int, refresh_s: float = 5.0, start_steps: int = 0):
        from IPython.display import Pretty, display

        from icarus_jax.progress import ProgressBar

        self._pretty = Pretty
        self.refresh_s = refresh_s
        self.bar = ProgressBar(total_steps, start_steps=start_steps, stream=io.StringIO())  # its line only
        self.status = display(Pretty("compiling the training step..."), display_id=True)
        self.curves = display(Pretty(""), display_id=True)
        self.records: list[dict[str, Any]] = []
        self.last_draw = -math.inf

    def __call__(self, env_steps: float, metrics, eval_result) -> None:
        from icarus_jax.progress import eval_line

        self.records.extend(getattr(metrics, "records", [dict(metrics)]))
        self.status.update(self._pretty(self.bar.line(env_steps, metrics)))
        if eval_result is not None:
            print(eval_line(metrics, eval_result).strip())
        if getattr(metrics, "final", False) or time.monotonic() - self.last_draw >= self.refresh_s:
            self.redraw()

    def redraw(self) -> None:
        if self.records:
            self.curves.update(png_image(curves_figure(self.records)))
        self.last_draw = time.monotonic()


def png_image(fig):
    """A matplotlib Figure as an IPython PNG Image."""
    from IPython.display import Image
    return Image(data=figure_png(fig), format="png")


def train_live(config, run_dir: str | os.PathLike, *, refresh_s: float = 5.0) -> dict:
    """`icarus_jax.train.loop.train` with its progress line and the learning curves shown live
    (a `LiveCurves` callback; nothing is parsed from printed text).

    Interrupting the kernel stops training cleanly: the loop finishes its chunk, saves a
    checkpoint and the final policy, and returns results with status "interrupted".
    """
    from icarus_jax.train.loop import total_chunks, train

    total = total_chunks(config) * config.iterations_per_chunk * config.steps_per_iteration
    live = LiveCurves(total, refresh_s)
    results = train(config, Path(run_dir), show_progress=False, callbacks=[live])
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
