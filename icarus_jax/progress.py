"""Progress and metrics reporting between compiled chunks: a progress line, JSONL, TensorBoard."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any, TextIO


def _fmt_duration(seconds: float) -> str:
    if not math.isfinite(seconds) or seconds < 0:
        return "--:--"
    seconds = int(seconds)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def _fmt_count(n: float) -> str:
    for unit, scale in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(n) >= scale:
            return f"{n / scale:.2f}{unit}"
    return f"{n:.0f}"


class ProgressBar:
    """One line per update: a bar over env steps with steps/s, stage, success and ETA.

    On a terminal the line is redrawn in place; elsewhere (logs, notebooks in CI) each update is
    its own line so nothing is lost.
    """

    def __init__(self, total_steps: int, start_steps: int = 0, stream: TextIO | None = None, width: int = 24):
        self.total = max(int(total_steps), 1)
        self.start_steps = start_steps
        self.stream = stream or sys.stdout
        self.width = width
        self.t0 = time.monotonic()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def line(self, steps: float, metrics: dict[str, float]) -> str:
        elapsed = time.monotonic() - self.t0
        rate = (steps - self.start_steps) / elapsed if elapsed > 0 else 0.0
        frac = min(steps / self.total, 1.0)
        filled = int(frac * self.width)
        bar = "#" * filled + "-" * (self.width - filled)
        eta = (self.total - steps) / rate if rate > 0 else float("inf")
        return (f"[{bar}] {100 * frac:5.1f}% {_fmt_count(steps)}/{_fmt_count(self.total)} steps "
                f"| {_fmt_count(rate)}/s | stage {int(metrics.get('curriculum/stage', 0))} "
                f"| success {metrics.get('curriculum/success_rate', 0.0):.2f} "
                f"| gates {metrics.get('episode/gates_passed', 0.0):.2f} "
                f"| reward {metrics.get('reward/total', 0.0):+.3f} "
                f"| {_fmt_duration(elapsed)} elapsed, ETA {_fmt_duration(eta)}")

    def update(self, steps: float, metrics: dict[str, float]) -> None:
        text = self.line(steps, metrics)
        if self.tty:
            self.stream.write("\r" + text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


class MetricsLog:
    """Appends one JSON object per training iteration to metrics.jsonl, and mirrors scalars to
    TensorBoard event files under tb/ when tensorboardX is installed."""

    def __init__(self, run_dir: str | Path):
        self.path = Path(run_dir) / "metrics.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a", buffering=1)
        try:
            from tensorboardX import SummaryWriter
            self._tb = SummaryWriter(str(Path(run_dir) / "tb"))
        except ImportError:  # TensorBoard output is optional
            self._tb = None

    def write(self, record: dict[str, Any]) -> None:
        self._file.write(json.dumps(record, default=float) + "\n")
        if self._tb is not None:
            step = int(record.get("env_steps", 0))
            for k, v in record.items():
                if isinstance(v, (int, float)) and k != "env_steps":
                    self._tb.add_scalar(k, v, step)

    def flush(self) -> None:
        self._file.flush()
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def read_metrics(run_dir: str | Path) -> list[dict[str, Any]]:
    """All records of a run's metrics.jsonl (a truncated last line, from a kill, is skipped)."""
    out = []
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out
