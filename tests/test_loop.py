"""The host loop (train/loop.py run_chunks): one chunk in flight while the host reports the one
before, on a stand-in chunk (a jitted program that donates its input, as the real one does), so
the order of dispatches, reports and evaluations is seen without compiling a training step."""

from __future__ import annotations

import dataclasses
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from icarus_jax.config import PRESETS
from icarus_jax.train import loop

CHUNK_LEN = 3
CFG = dataclasses.replace(PRESETS["smoke"], num_envs=4, unroll_length=2, num_minibatches=1, update_epochs=1,
                          iterations_per_chunk=CHUNK_LEN, total_steps=5 * CHUNK_LEN * 4 * 2,
                          checkpoint_every_chunks=1000, eval_every_chunks=2)


@struct.dataclass
class State:
    iteration: jax.Array
    env_steps: jax.Array
    params: jax.Array
    bad_at: jax.Array  # the iteration whose metrics say non-finite (-1: none)


def _advance(ts: State):
    # Each iteration adds 1 to every parameter; the metrics are per iteration, as the real chunk's.
    its = ts.iteration + 1 + jnp.arange(CHUNK_LEN)
    return (ts.replace(iteration=ts.iteration + CHUNK_LEN, params=ts.params + CHUNK_LEN,
                       env_steps=ts.env_steps + CHUNK_LEN * CFG.steps_per_iteration),
            {"health/finite": jnp.where(its == ts.bad_at, 0.0, 1.0), "loss": its.astype(jnp.float32)})


_donating = jax.jit(_advance, donate_argnums=0)


class Recorder:
    """The stand-in chunk, the callback and the evaluator, all writing to one event list."""

    def __init__(self):
        self.events: list[tuple] = []
        self.kept: list = []  # every report's metrics, read again after the run
        self.stop_at_report: int | None = None
        self.flag = None

    def chunk(self, ts: State):
        self.events.append(("dispatch", int(ts.iteration) // CHUNK_LEN + 1))
        return _donating(ts)

    def hook(self, env_steps, metrics, eval_result):
        # The state the report reads is the state after this chunk, readable although the next
        # chunk (which donated that chunk's output) may be running already.
        state = metrics.state
        assert int(state.iteration) == int(metrics["iteration"])
        np.testing.assert_array_equal(np.asarray(state.params), np.full(2, metrics["iteration"], np.float32))
        self.events.append(("report", metrics.chunk, metrics.final, metrics.stopping, eval_result))
        self.kept.append(metrics)
        if self.stop_at_report == metrics.chunk:
            self.flag.signal = signal.SIGTERM

    # An evaluator with the PeriodicEvaluator's two-part interface: started, then finished.
    def ready(self) -> bool:
        return True

    def start(self, params):
        value = float(params[0])
        self.events.append(("eval start", value))
        return lambda: {"params": value}

    def __call__(self, params):  # after the last chunk, with nothing in flight
        return self.start(params)()


class _Flag:
    """Stands in for the loop's SIGINT/SIGTERM handler: a test sets `signal` itself."""

    def __init__(self):
        self.signal = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _run(rec: Recorder, monkeypatch, tmp_path, evaluator=None, bad_at: int = -1):
    rec.flag = _Flag()
    monkeypatch.setattr(loop, "_StopFlag", lambda: rec.flag)
    ts = State(iteration=jnp.zeros((), jnp.int32), env_steps=jnp.zeros((), jnp.float32), params=jnp.zeros(2),
               bad_at=jnp.asarray(bad_at, jnp.int32))
    return loop.run_chunks(CFG, rec.chunk, ts, evaluator, [[rec.hook]], [tmp_path], sweep=False)


def test_the_next_chunk_is_dispatched_before_this_chunks_reports(monkeypatch, tmp_path):
    rec = Recorder()
    ts, run = _run(rec, monkeypatch, tmp_path)
    assert [e[:2] for e in rec.events] == [
        ("dispatch", 1), ("dispatch", 2), ("report", 1), ("dispatch", 3), ("report", 2), ("dispatch", 4),
        ("report", 3), ("dispatch", 5), ("report", 4), ("report", 5)]
    assert [e[2] for e in rec.events if e[0] == "report"] == [False] * 4 + [True]
    assert int(ts.iteration) == 5 * CHUNK_LEN and run["stopped_by"] is None
    np.testing.assert_array_equal(np.asarray(ts.params), np.full(2, 5 * CHUNK_LEN, np.float32))
    # A report kept by a callback still holds its own chunk's state after the run.
    assert [int(m.state.iteration) for m in rec.kept] == [CHUNK_LEN * c for c in range(1, 6)]


def test_an_evaluation_is_put_on_the_device_before_the_next_chunk_and_reads_this_chunks_parameters(monkeypatch, tmp_path):
    rec = Recorder()
    _run(rec, monkeypatch, tmp_path, evaluator=rec)
    names = [e[0] for e in rec.events]
    # eval_every_chunks 2 and the final chunk: after chunks 2, 4 and 5
    for chunk in (2, 4):
        at = names.index("eval start", rec.events.index(("dispatch", chunk)))
        assert rec.events[at] == ("eval start", float(chunk * CHUNK_LEN))
        assert rec.events[at + 1] == ("dispatch", chunk + 1)
    # each report gets its own chunk's evaluation, with where in the run it was taken
    reports = {e[1]: e[4] and (e[4]["params"], e[4]["iteration"]) for e in rec.events if e[0] == "report"}
    assert reports == {1: None, 2: (6.0, 6), 3: None, 4: (12.0, 12), 5: (15.0, 15)}


def test_an_evaluator_without_a_start_runs_after_the_next_chunk_is_dispatched(monkeypatch, tmp_path):
    rec = Recorder()

    def plain(params):
        rec.events.append(("eval", float(params[0])))
        return {"params": float(params[0])}

    _run(rec, monkeypatch, tmp_path, evaluator=plain)
    i = rec.events.index(("eval", 6.0))
    assert rec.events[i - 1] == ("dispatch", 3) and rec.events[i + 1][:2] == ("report", 2)


def test_a_stop_asked_for_during_a_report_ends_the_run_after_the_chunk_in_flight(monkeypatch, tmp_path):
    rec = Recorder()
    rec.stop_at_report = 2  # while chunk 3 runs
    ts, run = _run(rec, monkeypatch, tmp_path)
    reports = [e for e in rec.events if e[0] == "report"]
    # Chunk 3 was in flight: it finishes and is reported as the stopping one (its checkpoint is
    # saved by the checkpoint cadence); nothing after it is dispatched.
    assert [(e[1], e[3]) for e in reports] == [(1, False), (2, False), (3, True)]
    assert ("dispatch", 4) not in rec.events
    assert run["stopped_by"] == "SIGTERM" and int(ts.iteration) == 3 * CHUNK_LEN


def test_a_diverged_chunk_is_the_last_one_dispatched(monkeypatch, tmp_path):
    rec = Recorder()
    with pytest.raises(loop.TrainingDiverged, match=f"iteration {2 * CHUNK_LEN}"):
        _run(rec, monkeypatch, tmp_path, bad_at=2 * CHUNK_LEN)  # the last iteration of chunk 2
    assert rec.events == [("dispatch", 1), ("dispatch", 2), ("report", 1, False, False, None)]
