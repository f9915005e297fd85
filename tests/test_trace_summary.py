"""bench/profile_step.py's trace summary, on a hand-written Perfetto trace (no JAX program runs)."""

from __future__ import annotations

import gzip
import json

import pytest

from bench.profile_step import trace_summary


def test_the_summary_counts_kernels_busy_time_and_gaps_per_device_stream(tmp_path):
    events = [
        {"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
        {"ph": "M", "name": "thread_name", "pid": 1, "tid": 7, "args": {"name": "Stream #7"}},
        {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}},
        # three kernels on the stream: 10 us, gap 5, 25 us, gap 10, 10 us -> span 60 us, busy 45 us
        {"ph": "X", "pid": 1, "tid": 7, "name": "fusion_a", "ts": 100.0, "dur": 10.0},
        {"ph": "X", "pid": 1, "tid": 7, "name": "gemm", "ts": 115.0, "dur": 25.0},
        {"ph": "X", "pid": 1, "tid": 7, "name": "fusion_a", "ts": 150.0, "dur": 10.0},
        {"ph": "X", "pid": 2, "tid": 1, "name": "PjitFunction(chunk)", "ts": 90.0, "dur": 80.0},
    ]
    folder = tmp_path / "plugins" / "profile" / "run"
    folder.mkdir(parents=True)
    with gzip.open(folder / "host.trace.json.gz", "wt") as f:
        json.dump({"traceEvents": events}, f)
    s = trace_summary(str(tmp_path))
    (stream,) = s["streams"]
    assert (stream["process"], stream["thread"], stream["kernels"]) == ("/device:GPU:0", "Stream #7", 3)
    assert stream["span_ms"] == pytest.approx(0.060) and stream["busy_ms"] == pytest.approx(0.045)
    assert stream["busy_share"] == pytest.approx(0.75)
    assert stream["gap_median_us"] == 10.0 and stream["gap_p90_us"] == 10.0  # gaps sorted: 5, 10
    assert [(k["name"], k["count"]) for k in stream["top"]] == [("gemm", 1), ("fusion_a", 2)]
    assert [k["ms"] for k in stream["top"]] == pytest.approx([0.025, 0.020])
    assert s["host_top"] == [{"name": "PjitFunction(chunk)", "count": 1, "ms": 0.08}]


def test_a_folder_without_a_trace_is_an_error_naming_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="no .*trace.json.gz"):
        trace_summary(str(tmp_path))
