"""Helpers for the Colab notebook: training with a live progress line and learning curves, and
figures and videos shown inline.

The curves are train/curves.py's figure, shown as PNG images, so they display the same in Colab,
Jupyter and a headless CI kernel whatever matplotlib backend is active.
"""

from __future__ import annotations

import io
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from icarus_jax.progress import ProgressBar, eval_line
from icarus_jax.train.curves import figure_png, learning_curve_figure


def in_colab() -> bool:
    """Whether this kernel runs in Google Colab."""
    return "google.colab" in sys.modules


def png_image(fig):
    """A matplotlib Figure as an IPython PNG Image."""
    from IPython.display import Image
    return Image(data=figure_png(fig), format="png")


class LiveCurves:
    """A training callback for notebooks: the progress line in one display updated in place, the
    learning curves redrawn from the records received (at most every `refresh_s`), and a line
    per evaluation."""

    def __init__(self, total_steps: int, refresh_s: float = 5.0, start_steps: int = 0):
        from IPython.display import Pretty, display

        self._pretty = Pretty
        self.refresh_s = refresh_s
        self.bar = ProgressBar(total_steps, start_steps=start_steps, stream=io.StringIO())  # its line only
        self.status = display(Pretty("compiling the training step..."), display_id=True)
        self.curves = display(Pretty(""), display_id=True)
        self.records: list[dict[str, Any]] = []
        self.last_draw = -math.inf

    def __call__(self, env_steps: float, metrics, eval_result) -> None:
        self.records.extend(getattr(metrics, "records", [dict(metrics)]))
        self.status.update(self._pretty(self.bar.line(env_steps, metrics)))
        if eval_result is not None:
            print(eval_line(metrics, eval_result).strip())
        if getattr(metrics, "final", False) or time.monotonic() - self.last_draw >= self.refresh_s:
            self.redraw()

    def redraw(self) -> None:
        if self.records:
            self.curves.update(png_image(learning_curve_figure(self.records)))
        self.last_draw = time.monotonic()


def train_live(config, run_dir: str | os.PathLike, *, refresh_s: float = 5.0) -> dict:
    """`icarus_jax.train.loop.train` with its progress line and the learning curves shown live
    (a `LiveCurves` callback; nothing is parsed from printed text).

    Interrupting the kernel stops training cleanly: the loop finishes its chunk, saves a
    checkpoint and the final policy, and returns results with status "interrupted".
    """
    from icarus_jax.train.loop import train

    total = config.env_steps_run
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
