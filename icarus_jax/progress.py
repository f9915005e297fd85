"""Progress and metrics reporting between compiled chunks: a progress line, JSONL, TensorBoard.

Each reporter is a callback of the host loop, `reporter(env_steps, metrics, eval_result)`, where
`metrics` holds the chunk's last iteration's floats and `metrics.records` every iteration's.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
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
    """One line per update: a bar over env steps with steps/s, stage, success and ETA (both
    measured from the first update on, which follows the compile).

    On a terminal the line is redrawn in place; elsewhere (logs, notebooks in CI) each update is
    its own line so nothing is lost.
    """

    def __init__(self, total_steps: int, start_steps: int = 0, stream: TextIO | None = None, width: int = 24,
                 clock: Callable[[], float] = time.monotonic):
        self.total = max(int(total_steps), 1)
        self.start_steps = start_steps
        self.stream = stream or sys.stdout
        self.width = width
        self.clock = clock
        self.t0 = clock()
        self._first: tuple[float, float] | None = None  # (time, steps) of the first line
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def line(self, steps: float, metrics: dict[str, float]) -> str:
        now = self.clock()
        elapsed = now - self.t0
        # The first line comes after the compile: the rate and the ETA are measured from it, so
        # that minutes of compiling do not show as a slow run (an ETA of hours at the start).
        if self._first is None:
            self._first = (now, steps)
            rate = (steps - self.start_steps) / elapsed if elapsed > 0 else 0.0
            eta = float("inf")
        else:
            t1, s1 = self._first
            rate = (steps - s1) / (now - t1) if now > t1 else 0.0
            eta = (self.total - steps) / rate if rate > 0 else float("inf")
        frac = min(steps / self.total, 1.0)
        filled = int(frac * self.width)
        bar = "#" * filled + "-" * (self.width - filled)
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

    def __call__(self, env_steps: float, metrics: dict[str, float], eval_result: dict | None) -> None:
        """The loop's callback: the progress line, and a line per evaluation."""
        self.update(env_steps, metrics)
        if eval_result is not None:
            self.stream.write(eval_line(metrics, eval_result) + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def eval_line(metrics: dict[str, float], eval_result: dict) -> str:
    kpis = eval_result["kpis"]
    return (f"\n[eval] iteration {int(metrics.get('iteration', 0))}: grade {kpis.get('grade')} "
            f"completion {kpis.get('completion_rate', 0):.2f}")


class SweepProgressBar(ProgressBar):
    """The progress line of a seed sweep: called once per seed per chunk (metrics["seed"]), it
    prints when the last seed has reported, with every seed's stage and the mean success."""

    def __init__(self, total_steps: int, seeds: list[int], start_steps: int = 0, stream: TextIO | None = None):
        super().__init__(total_steps, start_steps=start_steps, stream=stream)
        self.seeds = list(seeds)
        self._chunk: dict[int, dict[str, float]] = {}

    def line(self, steps: float, metrics: dict[str, float]) -> str:
        per_seed = [self._chunk.get(s, {}) for s in self.seeds]
        stages = "/".join(str(int(m.get("curriculum/stage", 0))) for m in per_seed)
        mean = {k: sum(m.get(k, 0.0) for m in per_seed) / max(len(per_seed), 1)
                for k in ("curriculum/success_rate", "episode/gates_passed", "reward/total")}
        text = super().line(steps, {**mean, "curriculum/stage": 0})
        return text.replace("| stage 0 |", f"| {len(self.seeds)} seeds, stages {stages} | mean")

    def __call__(self, env_steps: float, metrics: dict[str, float], eval_result: dict | None) -> None:
        seed = int(metrics.get("seed", self.seeds[-1]))
        self._chunk[seed] = dict(metrics)
        if eval_result is not None:
            self._chunk[seed]["_eval_grade"] = str(eval_result["kpis"].get("grade", "?"))[0]
        if seed != self.seeds[-1]:
            return
        self.update(env_steps, metrics)
        grades = [self._chunk.get(s, {}).get("_eval_grade") for s in self.seeds]
        if any(g is not None for g in grades):
            self.stream.write(f"\n[eval] iteration {int(metrics.get('iteration', 0))}: grades "
                              + " ".join(f"seed {s}: {g}" for s, g in zip(self.seeds, grades)) + "\n")
            self.stream.flush()
        self._chunk = {}


class MetricsLog:
    """Appends one JSON object per training iteration to metrics.jsonl."""

    def __init__(self, run_dir: str | Path):
        self.path = Path(run_dir) / "metrics.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a", buffering=1)

    def write(self, record: dict[str, Any]) -> None:
        self._file.write(json.dumps(record, default=float) + "\n")

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class TensorBoardLog:
    """Every iteration's scalars as TensorBoard events under tb/ (a loop callback).

    The events are written on a thread of their own, which imports tensorboardX when the first
    scalars arrive: tensorboardX imports PyTorch where it is installed (Colab, most GPU images),
    3.2 s of a GPU host's warm start when it was imported on the way to the first iteration. An
    error of the writer (a full disk) is raised on the loop's thread at its next call or at
    `close`, which writes out everything logged before it returns."""

    def __init__(self, logdir: str | Path):
        import queue
        import threading
        self._logdir = str(logdir)
        self._queue: queue.Queue = queue.Queue()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._write_all, daemon=True, name="icarus-tensorboard")
        self._thread.start()

    @classmethod
    def open(cls, run_dir: str | Path) -> "TensorBoardLog | None":
        """A writer for `run_dir`/tb, or None when tensorboardX is not installed (it is optional)."""
        import importlib.util
        if importlib.util.find_spec("tensorboardX") is None:
            return None
        return cls(Path(run_dir) / "tb")

    def _write_all(self) -> None:
        writer = None
        try:
            while True:
                batch = self._queue.get()
                if batch is None:
                    break
                if writer is None:
                    from tensorboardX import SummaryWriter
                    writer = SummaryWriter(self._logdir)
                for tag, value, step in batch:
                    writer.add_scalar(tag, value, step)
                writer.flush()
        except BaseException as err:  # kept for the loop's thread to raise
            self._error = err
        finally:
            if writer is not None:
                try:
                    writer.close()
                except BaseException as err:
                    self._error = self._error or err

    def _raise_error(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def __call__(self, env_steps: float, metrics, eval_result: dict | None) -> None:
        self._raise_error()
        batch = []
        for record in getattr(metrics, "records", [metrics]):
            step = int(record.get("env_steps", 0))
            batch.extend((k, v, step) for k, v in record.items() if isinstance(v, (int, float)) and k != "env_steps")
        self._queue.put(batch)

    def close(self) -> None:
        """Write out what is queued and stop the writer."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        self._raise_error()


class MetricsError(ValueError):
    """metrics.jsonl has a garbled line before its last one (not the torn tail a kill leaves)."""


def _parse_metrics(path: Path) -> tuple[list[dict[str, Any]], bool]:
    """(records, torn): a last line that does not parse or lacks its newline is a kill's torn
    write and is left out; a bad line anywhere else raises MetricsError naming it."""
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        return [], False
    lines = text.split("\n")
    complete, tail = lines[:-1], lines[-1]  # text ending in "\n" leaves an empty tail
    records = []
    for n, line in enumerate(complete, start=1):
        try:
            record = json.loads(line)
            if not isinstance(record, dict):
                raise ValueError("not an object")
        except ValueError as err:
            if n == len(complete) and not tail:
                return records, True
            raise MetricsError(f"{path} line {n}: not a JSON record ({err}); move the file aside "
                               "to go on without the run's metrics history") from None
        records.append(record)
    return records, bool(tail)


def read_metrics(run_dir: str | Path) -> list[dict[str, Any]]:
    """All records of a run's metrics.jsonl. A torn last line (a kill mid-write, or a line being
    written now) is skipped; a garbled line before it raises MetricsError naming it."""
    return _parse_metrics(Path(run_dir) / "metrics.jsonl")[0]


def rewind_metrics(run_dir: str | Path, iteration: int) -> tuple[list[dict[str, Any]], str | None]:
    """Before a resume from `iteration`: drop a torn last line and the records after `iteration`
    (the resumed run writes them again), so the log reads as one uninterrupted run. Returns the
    records kept and a line saying what was dropped (None when nothing was)."""
    from icarus_jax.runfiles import atomic_write
    path = Path(run_dir) / "metrics.jsonl"
    records, torn = _parse_metrics(path)
    kept = [r for r in records if r.get("iteration", 0) <= iteration]
    if not torn and len(kept) == len(records):
        return kept, None
    atomic_write(path, "".join(json.dumps(r, default=float) + "\n" for r in kept).encode())
    dropped = ["a torn last line"] if torn else []
    if len(kept) < len(records):
        dropped.append(f"{len(records) - len(kept)} record(s) after iteration {iteration} (they are recomputed)")
    return kept, f"{path}: dropped {' and '.join(dropped)}"
