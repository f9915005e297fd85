"""The progress line's rate and ETA: measured from the first update (after the compile), so a
long compile does not show as a run of hours."""

import io

from icarus_jax.progress import ProgressBar


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _fields(line: str) -> dict:
    parts = [p.strip() for p in line.split("|")]
    eta = parts[-1].split("ETA ")[1]
    elapsed = parts[-1].split(" elapsed")[0]
    return {"rate": parts[1], "eta": eta, "elapsed": elapsed}


def test_rate_and_eta_leave_out_the_time_before_the_first_update():
    clock = _Clock()
    bar = ProgressBar(1_000_000, stream=io.StringIO(), clock=clock)
    clock.t = 30.0  # 30 s of compiling, then the first chunk of 40,000 steps
    first = _fields(bar.line(40_000, {}))
    assert first == {"rate": "1.33k/s", "eta": "--:--", "elapsed": "00:30"}
    clock.t = 32.0  # 40,000 more steps in 2 s: 20,000 steps/s, 920,000 to go
    second = _fields(bar.line(80_000, {}))
    assert second == {"rate": "20.00k/s", "eta": "00:46", "elapsed": "00:32"}


def test_a_resumed_run_counts_only_its_own_steps():
    clock = _Clock()
    bar = ProgressBar(1_000_000, start_steps=500_000, stream=io.StringIO(), clock=clock)
    clock.t = 10.0
    assert _fields(bar.line(540_000, {}))["rate"] == "4.00k/s"  # 40,000 of its own steps in 10 s
    clock.t = 12.0
    assert _fields(bar.line(580_000, {})) == {"rate": "20.00k/s", "eta": "00:21", "elapsed": "00:12"}
