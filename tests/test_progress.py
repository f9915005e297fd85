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


def _tensorboard_scalars(folder) -> list[tuple[str, int, float]]:
    """(tag, step, value) of every scalar in the TFRecord event files under `folder`, read with
    the event protocol buffer and the record framing (length, crc, data, crc) by hand."""
    import struct
    from pathlib import Path

    from tensorboardX.proto import event_pb2

    out = []
    for path in sorted(Path(folder).glob("events.out.tfevents.*")):
        data = path.read_bytes()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            event = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
            i += 12 + n + 4
            out.extend((v.tag, event.step, v.simple_value) for v in event.summary.value)
    return out


def test_tensorboard_scalars_are_written_on_the_writers_thread_by_close(tmp_path):
    """Every record's numbers reach tb/ as scalars at their env step (strings and the step itself
    are not scalars), all of them written once `close` returns."""
    import pytest

    pytest.importorskip("tensorboardX")
    from types import SimpleNamespace

    from icarus_jax.progress import TensorBoardLog

    log = TensorBoardLog.open(tmp_path)
    records = [{"env_steps": 1000, "loss/total": 0.5, "episodes": 3, "note": "x"},
               {"env_steps": 2000, "loss/total": 0.25, "episodes": 4, "note": "y"}]
    log(2000, SimpleNamespace(records=records), None)
    log(3000, {"env_steps": 3000.0, "loss/total": 0.125}, None)
    log.close()
    got = sorted(_tensorboard_scalars(tmp_path / "tb"))
    assert got == sorted([("loss/total", 1000, 0.5), ("episodes", 1000, 3.0), ("loss/total", 2000, 0.25),
                          ("episodes", 2000, 4.0), ("loss/total", 3000, 0.125)])


def test_opening_tensorboard_imports_nothing_until_the_first_scalars(tmp_path):
    """tensorboardX (and PyTorch, which it imports where installed) is not imported on the way
    to the first iteration: opening the log leaves it alone; the writer's thread imports it."""
    import subprocess
    import sys

    import pytest

    pytest.importorskip("tensorboardX")
    code = (
        "import sys\n"
        "from icarus_jax.progress import TensorBoardLog\n"
        f"log = TensorBoardLog.open({str(tmp_path)!r})\n"
        "assert 'tensorboardX' not in sys.modules, 'imported at open'\n"
        "log(10, {'env_steps': 10, 'x': 1.0}, None)\n"
        "log.close()\n"
        "assert 'tensorboardX' in sys.modules\n")
    subprocess.run([sys.executable, "-c", code], check=True)
    assert any((tmp_path / "tb").glob("events.out.tfevents.*"))


def test_a_tensorboard_writer_error_is_raised_on_the_loops_thread(tmp_path):
    """A writer that cannot write (tb/ is a file, as on a broken disk) fails the run: its error is
    raised by the next call or by `close`, not lost on the writer's thread."""
    import pytest

    pytest.importorskip("tensorboardX")
    from icarus_jax.progress import TensorBoardLog

    (tmp_path / "tb").write_text("not a folder")
    log = TensorBoardLog.open(tmp_path)
    log(10, {"env_steps": 10, "x": 1.0}, None)
    with pytest.raises(OSError):
        log.close()
