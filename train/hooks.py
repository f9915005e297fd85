"""What the host loop calls between compiled chunks: `callback(env_steps, metrics, eval_result)`.

`metrics` is a `ChunkMetrics`: the chunk's last iteration's metrics as floats, plus "iteration",
"env_steps", "wall_s" (and "seed" in a sweep), with the whole chunk's per-iteration records and
the state after it as attributes. `eval_result` is the evaluation document when one ran after
this chunk, else None. The progress line, the metrics log, TensorBoard, best/ and the checkpoint
cadence are each such a callback (`standard_callbacks`); a user adds their own with
`train(config, run_dir, callbacks=[fn])`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from icarus_jax.checkpoint import TrainCheckpointer
from icarus_jax.config import TrainConfig, config_hash
from icarus_jax.eval.selection import selection_key
from icarus_jax.progress import MetricsLog, ProgressBar, TensorBoardLog
from icarus_jax.runfiles import read_json, write_json
from icarus_jax.train.policy import save_policy


class ChunkMetrics(dict):
    """One chunk's report: a dict of floats (the last iteration's) and the attributes below."""

    records: list[dict[str, float]]  # one per iteration of the chunk, as written to metrics.jsonl
    chunk: int  # chunks done in this run so far (1 after the first)
    final: bool  # the run's last chunk
    stopping: bool  # a stop was requested (SIGINT/SIGTERM): the loop ends after this chunk

    def __init__(self, values: dict[str, float], *, records, chunk, final, stopping, state_fn):
        super().__init__(values)
        self.records, self.chunk, self.final, self.stopping = records, chunk, final, stopping
        self._state_fn = state_fn

    @property
    def state(self):
        """The TrainState after this chunk (in a sweep, this seed's, as host arrays)."""
        return self._state_fn()


Callback = Callable[[float, ChunkMetrics, "dict | None"], None]


def chunk_metrics(metrics: dict[str, Any], *, iteration: int, env_steps: float, steps_per_iteration: int,
                  wall_s: float, chunk: int, final: bool, stopping: bool, state_fn,
                  extra: dict[str, Any] | None = None) -> ChunkMetrics:
    """The ChunkMetrics of per-iteration arrays `metrics` ({name: (n,)}) ending at `iteration`."""
    arrays = {k: np.asarray(v) for k, v in metrics.items()}
    n = len(next(iter(arrays.values())))
    records = []
    for i in range(n):
        record = {k: float(v[i]) for k, v in arrays.items()}
        record["iteration"] = iteration - n + i + 1
        record["env_steps"] = env_steps - (n - 1 - i) * steps_per_iteration
        record["wall_s"] = wall_s
        record.update(extra or {})
        records.append(record)
    return ChunkMetrics(records[-1], records=records, chunk=chunk, final=final, stopping=stopping,
                        state_fn=state_fn)


class WriteMetrics:
    """metrics.jsonl: every iteration's record, flushed after each chunk."""

    def __init__(self, log: MetricsLog):
        self.log = log

    def __call__(self, env_steps, metrics: ChunkMetrics, eval_result) -> None:
        for record in metrics.records:
            self.log.write(record)
        self.log.flush()

    def close(self) -> None:
        try:
            self.log.close()
        except (OSError, ValueError):  # closed already, or a full disk fails the last flush too
            pass


class CheckpointCadence:
    """A checkpoint every `every` chunks, after the last chunk and when a stop is requested."""

    def __init__(self, checkpointer: TrainCheckpointer, every: int):
        self.checkpointer, self.every = checkpointer, every

    def __call__(self, env_steps, metrics: ChunkMetrics, eval_result) -> None:
        if metrics.final or metrics.stopping or metrics.chunk % self.every == 0:
            self.checkpointer.save(int(metrics["iteration"]), metrics.state)

    def close(self) -> None:
        self.checkpointer.close()


class KeepEvaluations:
    """eval/eval_<iteration>.json for every evaluation, and best/ (policy and eval.json) for the
    best so far by `eval.selection.selection_key`: the validation episodes' scores, never the
    benchmark's it is then graded on."""

    def __init__(self, run_dir: Path, config: TrainConfig):
        self.run_dir, self.config = run_dir, config
        self.best_key, self.best_kpis, self.last = None, None, None
        best_file = run_dir / "best" / "eval.json"
        if best_file.is_file():
            best_doc = read_json(best_file)
            self.best_kpis = best_doc.get("kpis")
            self.best_key = selection_key(best_doc) if self.best_kpis else None

    def __call__(self, env_steps, metrics: ChunkMetrics, eval_result) -> None:
        if eval_result is None:
            return
        it = int(metrics["iteration"])
        write_json(self.run_dir / "eval" / f"eval_{it:07d}.json", eval_result)
        self.last = eval_result
        key = selection_key(eval_result)
        if self.best_key is None or key < self.best_key:
            self.best_key, self.best_kpis = key, eval_result["kpis"]
            validation = eval_result.get("validation")
            save_policy(self.run_dir / "best", metrics.state.params, self.config,
                        {"iteration": it, "env_steps": env_steps, "kpis": self.best_kpis,
                         "validation_kpis": validation["kpis"] if validation else None})
            write_json(self.run_dir / "best" / "eval.json", eval_result)


def eval_document(result: dict, config: TrainConfig, run_dir: Path, iteration: int, env_steps: float,
                  wall_s: float) -> dict:
    """An evaluation's results document with where and when in the run it was taken."""
    doc = dict(result)
    doc.update({"iteration": iteration, "env_steps": env_steps, "wall_s": wall_s,
                "config_hash": config_hash(config), "checkpoint": str(run_dir / "checkpoints" / str(iteration))})
    return doc


def standard_callbacks(config: TrainConfig, run_dir: Path, checkpointer: TrainCheckpointer,
                       progress: ProgressBar | None) -> tuple[list, KeepEvaluations]:
    """The run's own callbacks, in order: metrics.jsonl, TensorBoard, eval files and best/, the
    progress line (if any), the checkpoint cadence. Returns them and the evaluation keeper."""
    keeper = KeepEvaluations(run_dir, config)
    hooks: list = [WriteMetrics(MetricsLog(run_dir))]
    tensorboard = TensorBoardLog.open(run_dir)
    if tensorboard is not None:
        hooks.append(tensorboard)
    hooks.append(keeper)
    if progress is not None:
        hooks.append(progress)
    hooks.append(CheckpointCadence(checkpointer, config.checkpoint_every_chunks))
    return hooks, keeper


def close_all(hooks: list) -> None:
    """Close every callback that has a `close`, each once however often this is called (a sweep
    shares its progress line among the seeds; a failed run closes from its cleanup)."""
    for hook in hooks:
        close = getattr(hook, "close", None)
        if close is not None and not getattr(hook, "_closed_by_loop", False):
            try:
                hook._closed_by_loop = True
            except AttributeError:  # a callback that takes no attributes is closed every time
                pass
            close()
