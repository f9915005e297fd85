"""Faults a run must survive: SIGKILL at random moments (several inside saves), corrupted run
files, a run held by another process, a disk that refuses writes. Each ends in an exact resume, or
in one line naming what is wrong and a documented exit code; never a traceback.

One tiny run (8 envs x 4 steps, 8-8 network, 1 iteration per chunk, a checkpoint per chunk) is
trained once uninterrupted (`reference`); the killed run must end equal to it, and the other
cases corrupt copies of it. Training subprocesses share the session's compilation cache.
"""

from __future__ import annotations

import errno
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from icarus_jax.checkpoint import CheckpointError, CheckpointIncompatible, TrainCheckpointer
from icarus_jax.runfiles import CHECKSUMS, DiskError
from icarus_jax.runlock import LOCK_NAME, RunLock

ROOT = Path(__file__).resolve().parents[1]
# test_resume's RESUME_CFG as flags (the same compiled chunk, so one compile serves both files),
# with a checkpoint every chunk of 2 iterations and the two newest kept.
STEPS_PER_IT = 16 * 8
ITERS = 24
ITERS_PER_CHUNK = 2
TINY = ["--preset", "smoke", "--num-envs", "16", "--unroll-length", "8", "--num-minibatches", "2",
        "--update-epochs", "1", "--hidden", "32,32", "--iterations-per-chunk", str(ITERS_PER_CHUNK),
        "--checkpoint-every-chunks", "1", "--keep-checkpoints", "2", "--eval-every-chunks", "0"]

# The CLI in a fresh interpreter, with the compilation cache of this test session.
DRIVER = r"""
import sys, jax
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
from icarus_jax.train.cli import main
sys.exit(main(sys.argv[2:]))
"""


def _total(iters: int) -> list[str]:
    return ["--total-steps", str(iters * STEPS_PER_IT)]


def _cli_cmd(*args) -> list[str]:
    return [sys.executable, "-c", DRIVER, jax.config.jax_compilation_cache_dir, *map(str, args)]


class _Reference:
    """The uninterrupted run of ITERS iterations, started at once in its own process (it trains
    while the module's other tests set up) and waited for by the tests that read it."""

    def __init__(self, path: Path):
        self.path = path
        self._log = open(path.parent / "reference.txt", "w")
        self._proc = subprocess.Popen(_cli_cmd("--out", path, *TINY, *_total(ITERS), "--no-progress"), cwd=ROOT,
                                      stdout=self._log, stderr=subprocess.STDOUT)

    def done(self) -> Path:
        if self._proc.returncode is None:
            self._proc.wait(timeout=600)
            self._log.close()
        assert self._proc.returncode == 0, (self.path.parent / "reference.txt").read_text()[-3000:]
        return self.path


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory) -> _Reference:
    return _Reference(tmp_path_factory.mktemp("faults") / "reference")


@pytest.fixture
def reference(reference_run) -> Path:
    return reference_run.done()


def _copy(reference: Path, tmp_path: Path) -> Path:
    dest = tmp_path / "run"
    shutil.copytree(reference, dest)
    return dest


def _metrics(run: Path) -> list[dict]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(line).items() if k != "wall_s"} for line in lines]


def _array_file(step_dir: Path) -> Path:
    """The largest array data file of a checkpoint (orbax's OCDBT data under .../d/)."""
    return max((p for p in step_dir.rglob("*") if p.is_file() and p.parent.name == "d"),
               key=lambda p: p.stat().st_size)


def _newest_sealed_step_dir(run: Path) -> Path:
    return max((p for p in (run / "checkpoints").iterdir() if p.name.isdigit() and (p / CHECKSUMS).exists()),
               key=lambda p: int(p.name))


# -- SIGKILL at 10 random moments, resuming each time ----------------------------------------------
def _save_in_progress(ck: Path, before: set[str]) -> bool:
    """An orbax temporary folder, or a new step folder not yet sealed by its checksums."""
    try:
        names = os.listdir(ck)
    except FileNotFoundError:
        return False
    return any(n not in before and (".orbax-checkpoint-tmp" in n or (n.isdigit() and not (ck / n / CHECKSUMS).exists()))
               for n in names)


def _newest_sealed_step(ck: Path) -> int:
    """The newest step sealed by its checksums (-1 for none)."""
    try:
        return max((int(n) for n in os.listdir(ck) if n.isdigit() and (ck / n / CHECKSUMS).exists()), default=-1)
    except FileNotFoundError:
        return -1


def test_sigkill_at_ten_random_moments_then_resume_is_exact(reference_run, tmp_path):
    """Ten SIGKILLs: five at random moments of start-up (imports, lock, config, restore, metrics
    rewind, compilation), two at random moments of training, three inside saves (the process is
    frozen with SIGSTOP where a save is seen in progress, then killed there). Along the way: the
    first start asks for half the steps and a resume extends them (--total-steps, on every
    resume), a torn metrics line is left as a kill would, and before the last resume the newest
    checkpoint's array file is truncated. Every resume must succeed, and the run must end in the
    uninterrupted run's state, bit for bit."""
    # The uninterrupted run first: beside it, the first kill's process would compile the same
    # programs at the same time (on CI's 2 cores, beside the other test worker); after it, every
    # process here starts from the compilation cache, as a resumed user run does.
    reference_run.done()
    rng = random.Random(2024)
    plan = ["startup"] * 5 + ["training"] * 2 + ["save"] * 3
    rng.shuffle(plan)
    run, ck = tmp_path / "run", tmp_path / "run" / "checkpoints"
    outputs, inside_save, startup_s, torn = [], 0, 6.0, False
    for n, kind in enumerate(plan + ["finish"]):
        if kind == "finish":  # the newest checkpoint is damaged: the last resume must fall back
            victim = _array_file(_newest_sealed_step_dir(run))
            victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
        if n >= 3 and not torn and (run / "metrics.jsonl").exists():  # as if killed mid-line
            with open(run / "metrics.jsonl", "a") as f:
                f.write('{"iteration": 99, "loss/to')
            torn = True
        fresh = not (run / "config.json").exists()
        args = ["--out", run, *TINY, *_total(ITERS // 2)] if fresh else ["--resume", run, *_total(ITERS)]
        log_path = tmp_path / f"out{n}.txt"
        with open(log_path, "w") as log_file:
            proc = subprocess.Popen(_cli_cmd(*args, "--no-progress"), cwd=ROOT, stdout=log_file,
                                    stderr=subprocess.STDOUT)
        before = set(os.listdir(ck)) if ck.exists() else set()
        sealed_before = _newest_sealed_step(ck)
        start = time.monotonic()
        delay, settle, sealed_at = rng.uniform(0.2, startup_s), rng.uniform(0.0, 0.5), None
        while proc.poll() is None and kind != "finish":
            now = time.monotonic()
            if kind == "startup" and now - start >= delay:
                break
            saving = _save_in_progress(ck, before)
            if saving:
                startup_s = min(startup_s, now - start) if kind != "startup" else startup_s
                if kind == "save":
                    break
            if kind == "training":
                sealed = _newest_sealed_step(ck)
                if sealed_at is None and sealed > sealed_before:
                    sealed_at = now
                # A random moment of training after a new checkpoint, at the latest when the next
                # one is sealed: a tiny chunk and its save take about 0.2 s, and the run must not
                # finish before the last kill (that process would then end on its own).
                if sealed_at is not None and (now - sealed_at >= settle or sealed >= sealed_before + 2 * ITERS_PER_CHUNK):
                    break
            assert now - start < 300, f"kill {n} ({kind}): the moment never came"
            time.sleep(0.002)
        if kind == "finish":
            proc.wait(timeout=600)
        else:
            assert proc.poll() is None, f"process {n} ended before its kill:\n{log_path.read_text()}"
            os.kill(proc.pid, signal.SIGSTOP)  # freeze it, see where it is, then kill it there
            in_save = _save_in_progress(ck, before)
            inside_save += in_save
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)
            print(f"kill {n} ({kind}) after {time.monotonic() - start:.1f} s, newest checkpoint "
                  f"{_newest_sealed_step(ck)}{', inside a save' if in_save else ''}")
        outputs.append(log_path.read_text())
    final, everything = outputs[-1], "\n".join(outputs)
    assert proc.returncode == 0 and "finished" in final, final
    assert "Traceback" not in everything and "error:" not in everything, everything
    assert inside_save >= 3, f"only {inside_save} of the kills landed inside a save"
    assert "taking over the stale lock of pid" in everything  # a killed process's lock
    assert "dropped a torn last line" in everything
    assert "is not intact" in final and "truncated" in final and "using checkpoint" in final
    # the extension was applied once, printed and recorded; later resumes were told it holds
    assert "resume overrides (recorded in config.json): total_steps" in everything
    doc = json.loads((run / "config.json").read_text())
    assert doc["total_steps"] == ITERS * STEPS_PER_IT
    assert [h["changes"] for h in doc["resume_overrides"]] == [
        {"total_steps": [ITERS // 2 * STEPS_PER_IT, ITERS * STEPS_PER_IT]}]
    # ...and the run ends where the uninterrupted one did, bit for bit: the whole training state
    reference = reference_run.done()
    step_a, a = TrainCheckpointer(reference).arrays()
    step_b, b = TrainCheckpointer(run).arrays()
    assert step_a == step_b == ITERS and len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert (run / "policy" / "policy.msgpack").read_bytes() == (reference / "policy" / "policy.msgpack").read_bytes()
    # the metrics log reads as one run: every iteration once, each record as the uninterrupted run's
    assert _metrics(run) == _metrics(reference)


# -- corrupted files: one line naming the file, exit 2 ---------------------------------------------
def _train_cli(argv, capsys) -> tuple[int, str, str]:
    from icarus_jax.train.cli import main
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _one_line_error(err: str, *needles: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], lines[0]


def _garble(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: max(1, path.stat().st_size // 2)])


def _replace_third_line(path: Path) -> None:
    lines = path.read_text().splitlines(keepends=True)
    lines[2] = "{oops\n"
    path.write_text("".join(lines))


def _truncate_all_checkpoints(run: Path) -> None:
    for step_dir in (run / "checkpoints").iterdir():
        if step_dir.name.isdigit():
            victim = _array_file(step_dir)
            victim.write_bytes(victim.read_bytes()[:100])


def _unseal_all_checkpoints(run: Path) -> None:
    for step_dir in (run / "checkpoints").iterdir():
        if step_dir.name.isdigit():
            (step_dir / CHECKSUMS).unlink()


@pytest.mark.parametrize("damage, needles", [
    (lambda r: _garble(r / "config.json"), ["config.json: not valid JSON"]),
    (lambda r: (r / "config.json").write_text(json.dumps({**json.loads((r / "config.json").read_text()), "bogus": 1})),
     ["config.json: not a valid run config", "bogus"]),
    (lambda r: ((r / "best").mkdir(), (r / "best" / "eval.json").write_text('{"kpis": {"gra')),
     ["best/eval.json: not valid JSON"]),
    (lambda r: _replace_third_line(r / "metrics.jsonl"), ["metrics.jsonl line 3: not a JSON record"]),
    (_truncate_all_checkpoints, ["no intact checkpoint to resume from", f"newest, {ITERS}:", "truncated"]),
    (_unseal_all_checkpoints, ["no intact checkpoint to resume from", "its save did not finish"]),
], ids=["config-garbled", "config-foreign-field", "best-eval-garbled", "metrics-middle-line",
        "checkpoints-truncated", "checkpoints-unsealed"])
def test_corrupt_run_file_is_one_line_and_exit_2(reference, tmp_path, capsys, damage, needles):
    run = _copy(reference, tmp_path)
    damage(run)
    rc, _, err = _train_cli(["--resume", run, "--no-progress"], capsys)
    assert rc == 2
    _one_line_error(err, str(run), *needles)


def _flip_byte(path: Path) -> None:
    blob = bytearray(path.read_bytes())
    blob[len(blob) // 2] ^= 0x01
    path.write_bytes(bytes(blob))


@pytest.mark.parametrize("damage, needles", [
    (lambda p: _garble(p / "policy.msgpack"), ["policy.msgpack: does not match the checksum"]),
    (lambda p: _flip_byte(p / "policy.msgpack"), ["policy.msgpack: does not match the checksum"]),
    (lambda p: _garble(p / "policy.json"), ["policy.json: not valid JSON"]),
    (lambda p: (p / "policy.msgpack").unlink(), ["policy.msgpack: missing"]),
], ids=["params-truncated", "params-bit-flip", "meta-garbled", "params-missing"])
def test_corrupt_policy_file_is_one_line_and_exit_2(reference, tmp_path, capsys, damage, needles):
    from icarus_jax.eval.cli import main as eval_main
    policy = _copy(reference, tmp_path) / "policy"
    damage(policy)
    assert eval_main([str(policy)]) == 2
    _one_line_error(capsys.readouterr().err, *needles)


def test_run_killed_before_its_policy_folder_exports_from_its_checkpoints(reference, tmp_path, capsys):
    # A run killed before its first evaluation has checkpoints but no policy folder: export (and
    # eval) take the policy from its newest intact checkpoint, or from the one named.
    from icarus_jax.eval.cli import main as eval_main
    from icarus_jax.export import cli as export_cli, weights
    from icarus_jax.train.policy import load_policy
    run = _copy(reference, tmp_path)
    shutil.rmtree(run / "policy")
    _, final, _ = load_policy(reference / "policy")  # written from the state of the last iteration
    _, params, meta = load_policy(run)
    assert meta["iteration"] == ITERS and meta["source"] == "checkpoint"
    for x, y in zip(jax.tree_util.tree_leaves(final), jax.tree_util.tree_leaves(params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    wider = jax.tree_util.tree_map(lambda x: np.zeros(np.shape(x) + (2,), np.asarray(x).dtype), params)
    with pytest.raises(CheckpointIncompatible, match=rf"checkpoint {ITERS} of .*, \.params: .*checkpoint shape"):
        TrainCheckpointer(run).restore_part(wider, ".params")  # a template of other shapes is refused
    older = TrainCheckpointer(run).steps()[0]
    _, params_older, meta = load_policy(run / "checkpoints" / str(older))
    assert meta["iteration"] == older < ITERS
    assert not np.array_equal(weights.policy_layers(params_older)[0][0], weights.policy_layers(params)[0][0])
    assert export_cli.main([str(run / "checkpoints"), "--c", str(tmp_path / "c")]) == 0
    assert f"iteration {ITERS}" in (tmp_path / "c" / "icarus_policy.c").read_text()
    capsys.readouterr()
    victim = _array_file(run / "checkpoints" / str(older))  # a named checkpoint that is damaged
    victim.write_bytes(victim.read_bytes()[:10])
    assert export_cli.main([str(run / "checkpoints" / str(older)), "--c", str(tmp_path / "c2")]) == 2
    _one_line_error(capsys.readouterr().err, f"checkpoint {older}", "not intact")
    assert eval_main([str(run / "checkpoints" / str(older))]) == 2  # eval reads the same paths
    _one_line_error(capsys.readouterr().err, f"checkpoint {older}", "not intact")


# -- flags on --resume ----------------------------------------------------------------------------
def test_resume_fields_are_partitioned():
    import dataclasses
    from icarus_jax.config import RESUME_FIXED, RESUME_OVERRIDABLE, TrainConfig
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    assert not RESUME_OVERRIDABLE & set(RESUME_FIXED)
    assert RESUME_OVERRIDABLE | set(RESUME_FIXED) == names  # a new field must be classified


@pytest.mark.parametrize("flags, needles", [
    (["--num-envs", "32"], ["--num-envs 32: cannot change on --resume", "the run has 16", "env batch"]),
    (["--hidden", "16,16"], ["--hidden (16, 16): cannot change on --resume", "parameter shapes"]),
    (["--lr-schedule", "linear"], ["--lr-schedule 'linear': cannot change on --resume", "optimizer state"]),
    (["--preset", "smoke"], ["--preset cannot be used with --resume"]),
    (["--out", "elsewhere"], ["--out cannot be used with --resume"]),
    (["--total-steps", "64"], ["--total-steps 64: the run has already done 3,072 env steps"]),
])
def test_resume_flag_that_cannot_apply_is_one_line_and_exit_2(reference, tmp_path, capsys, flags, needles):
    run = _copy(reference, tmp_path)
    before = (run / "config.json").read_text()
    rc, _, err = _train_cli(["--resume", run, "--no-progress", *flags], capsys)
    assert rc == 2
    _one_line_error(err, *needles)
    assert (run / "config.json").read_text() == before


# -- one writer per run ---------------------------------------------------------------------------
def test_run_in_use_is_refused(reference, tmp_path, capsys):
    run = _copy(reference, tmp_path)
    with RunLock(run):  # this process holds it: a second writer (another open file) is refused
        for argv in (["--resume", run], ["--out", run, *TINY]):
            rc, _, err = _train_cli([*argv, "--no-progress"], capsys)
            assert rc == 2
            _one_line_error(err, f"{run} is in use by pid {os.getpid()} on {socket.gethostname()}")
    assert not (run / LOCK_NAME).exists()


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(), "started": 0}))
    said = []
    with RunLock(tmp_path, log=said.append):
        owner = json.loads((tmp_path / LOCK_NAME).read_text())
        assert owner["pid"] == os.getpid()
    assert len(said) == 1 and f"taking over the stale lock of pid {dead.pid}" in said[0]
    assert not (tmp_path / LOCK_NAME).exists()


# -- a disk that refuses writes: the last good checkpoint is kept, one line, non-zero exit ---------
SMALL = {"a": np.arange(2048, dtype=np.float32), "b": np.ones((3, 4), np.int32)}


def _refuse(code: int):
    def fail(path, *args, **kwargs):
        raise OSError(code, os.strerror(code), str(path))
    return fail


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS, errno.EACCES])
def test_failed_save_keeps_the_last_good_checkpoint(tmp_path, monkeypatch, code):
    import icarus_jax.checkpoint as checkpoint
    ckpt = TrainCheckpointer(tmp_path)
    ckpt.save(1, SMALL)
    monkeypatch.setattr(checkpoint, "write_checksums", _refuse(code))
    with pytest.raises(DiskError) as info:
        ckpt.save(2, {k: v + 1 for k, v in SMALL.items()})
    message = str(info.value)
    assert "\n" not in message and os.strerror(code) in message and errno.errorcode[code] in message
    assert "the last good checkpoint (iteration 1) is kept" in message
    assert TrainCheckpointer(tmp_path).steps() == [1]  # the partial one is gone
    state, step = TrainCheckpointer(tmp_path, log=lambda _: None).restore(SMALL)
    assert step == 1
    np.testing.assert_array_equal(np.asarray(state["a"]), SMALL["a"])


def test_failed_write_inside_orbax_is_a_disk_error(tmp_path, monkeypatch):
    """tensorstore reports a full disk as a message, not an OSError; its half-written folder goes."""
    import orbax.checkpoint as ocp
    ckpt = TrainCheckpointer(tmp_path)
    ckpt.save(1, SMALL)

    def full_disk(self, directory, *args, **kwargs):
        partial = Path(f"{directory}.orbax-checkpoint-tmp-1234")
        partial.mkdir()
        (partial / "chunk").write_bytes(b"\0" * 10)
        raise ValueError(f"Error writing local file {partial}/chunk: No space left on device [OS error: 28]")

    monkeypatch.setattr(ocp.Checkpointer, "save", full_disk)
    with pytest.raises(DiskError, match="saving checkpoint 2 failed: No space left on device; the last good"):
        ckpt.save(2, SMALL)
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["1"]


def test_full_disk_at_the_end_exits_4_with_one_line_and_keeps_the_checkpoint(reference, tmp_path, capsys,
                                                                             monkeypatch):
    """Through the CLI: the policy written when a run ends meets a full disk."""
    import icarus_jax.train.policy as policy
    run = _copy(reference, tmp_path)
    monkeypatch.setattr(policy, "atomic_write", _refuse(errno.ENOSPC))
    rc, _, err = _train_cli(["--resume", run, "--no-progress"], capsys)
    assert rc == 4
    _one_line_error(err, f"writing {run / 'policy' / 'policy.msgpack'} failed: No space left on device (ENOSPC)",
                    f"the last good checkpoint (iteration {ITERS}) is kept")
    assert TrainCheckpointer(run).latest() == ITERS
    assert not (run / LOCK_NAME).exists()


def test_read_only_run_folder_exits_4(tmp_path, capsys, monkeypatch):
    import icarus_jax.train.loop as loop
    monkeypatch.setattr(loop, "write_json", _refuse(errno.EROFS))
    rc, _, err = _train_cli(["--out", tmp_path / "new", *TINY, "--no-progress"], capsys)
    assert rc == 4
    _one_line_error(err, f"writing {tmp_path / 'new' / 'config.json'} failed: Read-only file system (EROFS)")


def test_checkpoint_checks(tmp_path):
    """Unit checks of the seal: a flipped byte, a missing file, no seal, the newest intact wins."""
    said = []
    ckpt = TrainCheckpointer(tmp_path, keep=3, log=said.append)
    for step in (1, 2, 3):
        ckpt.save(step, {k: v + step for k, v in SMALL.items()})
    _flip_byte(_array_file(tmp_path / "checkpoints" / "3"))
    (tmp_path / "checkpoints" / "2" / CHECKSUMS).unlink()
    fresh = TrainCheckpointer(tmp_path, log=said.append)
    assert "does not match its checksum" in fresh.problem(3)
    assert "its save did not finish" in fresh.problem(2)
    state, step = fresh.restore(SMALL)
    assert step == 1 and len(said) == 2 and "checkpoint 3" in said[0] and "checkpoint 2" in said[1]
    np.testing.assert_array_equal(np.asarray(state["a"]), SMALL["a"] + 1)
    shutil.rmtree(tmp_path / "checkpoints" / "1" / "state")
    with pytest.raises(CheckpointError, match="no intact checkpoint to resume from .newest, 3:"):
        TrainCheckpointer(tmp_path, log=said.append).restore(SMALL)
