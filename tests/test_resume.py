"""Checkpoints, exact resume and failure handling: nothing paid for is lost, nothing bad passes."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.flatten_util import ravel_pytree

from icarus_jax.checkpoint import CheckpointError, TrainCheckpointer
from icarus_jax.train.policy import load_policy
from icarus_jax.config import PRESETS
from icarus_jax.train.loop import TrainingDiverged, env_for, train
from icarus_jax.train.step import init_train_state, make_optimizer

# Small enough to compile and run in seconds on a 2-core CPU; 2 iterations per chunk.
RESUME_CFG = dataclasses.replace(PRESETS["smoke"], num_envs=16, unroll_length=8, num_minibatches=2,
                                 update_epochs=1, hidden=(32, 32), iterations_per_chunk=2,
                                 checkpoint_every_chunks=1, eval_every_chunks=0)


def _params(run_dir: Path):
    env = env_for(RESUME_CFG)
    template = init_train_state(RESUME_CFG, env)
    ckpt = TrainCheckpointer(run_dir)
    ts, it = ckpt.restore(template)
    ckpt.close()
    return ts, it


@pytest.fixture(scope="module")
def full_run(tmp_path_factory) -> Path:
    """A run of 4 iterations without a stop: what every resumed run must equal."""
    run = tmp_path_factory.mktemp("full") / "run"
    train(dataclasses.replace(RESUME_CFG, total_steps=4 * RESUME_CFG.steps_per_iteration), run, show_progress=False)
    return run


def _half_run(run: Path) -> None:
    """A run of 4 iterations stopped after 2: the config says 4 iterations, the stop is
    simulated by a run that only had 2 to do, whose config is then extended."""
    steps = RESUME_CFG.steps_per_iteration
    train(dataclasses.replace(RESUME_CFG, total_steps=2 * steps), run, show_progress=False)
    (run / "config.json").write_text(json.dumps(dataclasses.replace(RESUME_CFG, total_steps=4 * steps).to_json()))


def _assert_same_run(a_dir: Path, b_dir: Path) -> None:
    a, it_a = _params(a_dir)
    b, it_b = _params(b_dir)
    assert it_a == it_b == 4
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_resume_is_exact(tmp_path, full_run):
    _half_run(tmp_path / "half")
    full = dataclasses.replace(RESUME_CFG, total_steps=4 * RESUME_CFG.steps_per_iteration)
    train(full, tmp_path / "half", resume=True, show_progress=False)
    _assert_same_run(full_run, tmp_path / "half")
    # metrics of the resumed run continue the iteration count without gaps
    its = [json.loads(line)["iteration"] for line in (tmp_path / "half" / "metrics.jsonl").read_text().splitlines()]
    assert its == [1, 2, 3, 4]


def test_resume_of_a_per_array_optimizer_checkpoint_is_exact(tmp_path, full_run):
    """A checkpoint whose Adam moments are one array per parameter (the optimizer state that
    `make_optimizer(flat=False)` keeps, as older runs saved it) resumes to the same run."""
    run = tmp_path / "half"
    _half_run(run)
    ts, it = _params(run)
    unravel = ravel_pytree(ts.params)[1]
    per_array = make_optimizer(RESUME_CFG, flat=False).init(ts.params)
    adam = per_array[1][0]
    flat_adam = ts.opt_state[1][0]
    assert isinstance(adam, optax.ScaleByAdamState) and flat_adam.mu.ndim == 1
    old_form = ts.replace(opt_state=(per_array[0], (adam._replace(count=flat_adam.count, mu=unravel(flat_adam.mu),
                                                                  nu=unravel(flat_adam.nu)),) + per_array[1][1:]))
    shutil.rmtree(run / "checkpoints" / str(it))
    ckpt = TrainCheckpointer(run)
    ckpt.save(it, old_form)
    ckpt.close()
    with pytest.raises(CheckpointError):  # not readable as the flat form...
        _params(run)
    train(dataclasses.replace(RESUME_CFG, total_steps=4 * RESUME_CFG.steps_per_iteration), run, resume=True,
          show_progress=False)
    _assert_same_run(full_run, run)  # ...but resumed exactly


def test_diverged_training_stops_and_keeps_last_good_checkpoint(tmp_path):
    run = tmp_path / "run"
    cfg = dataclasses.replace(RESUME_CFG, total_steps=2 * RESUME_CFG.steps_per_iteration)
    train(cfg, run, show_progress=False)
    good, it = _params(run)
    bad = dataclasses.replace(cfg, total_steps=4 * cfg.steps_per_iteration, reward_scale=1e30)
    (run / "config.json").write_text(json.dumps(bad.to_json()))
    with pytest.raises(TrainingDiverged, match="non-finite"):
        train(bad, run, resume=True, show_progress=False)
    kept, it_kept = _params(run)
    assert it_kept == it
    for x, y in zip(jax.tree_util.tree_leaves(good.params), jax.tree_util.tree_leaves(kept.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_incompatible_checkpoint_is_refused(tmp_path):
    run = tmp_path / "run"
    cfg = dataclasses.replace(RESUME_CFG, total_steps=2 * RESUME_CFG.steps_per_iteration)
    train(cfg, run, show_progress=False)
    other = dataclasses.replace(cfg, hidden=(16, 16), total_steps=4 * cfg.steps_per_iteration)
    (run / "config.json").write_text(json.dumps(other.to_json()))
    with pytest.raises(CheckpointError, match="shape"):
        train(other, run, resume=True, show_progress=False)


def _compiles(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.getMessage().startswith("Compiling ")]


def test_saving_host_arrays_and_restoring_compile_nothing_and_stacking_is_one_program(caplog):
    """A sweep saves each seed from a host copy of its state, and a restore puts the arrays it
    read back on the device: both are one transfer, not a compiled program per leaf shape (which
    `jnp.asarray` of a NumPy array is: 53 of them for a TrainState); stacking the seeds' states
    is one program. Shapes no other test uses, so no program for them is compiled already."""
    from icarus_jax.checkpoint import from_saveable, to_saveable
    from icarus_jax.train.step import stack_states

    tree = {"a": np.arange(105, dtype=np.float32).reshape(3, 5, 7), "b": np.arange(11, dtype=np.int32),
            "empty": np.zeros((0, 13), np.float32), "mask": np.arange(72).reshape(2, 9, 4) % 3 == 0}
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level("WARNING"):
            items, manifest = to_saveable(tree)
            back = from_saveable({k: np.asarray(v) for k, v in items.items()}, manifest, tree)
            assert _compiles(caplog) == []
            stacked = stack_states([back, tree, back])
            assert len(_compiles(caplog)) == 1, _compiles(caplog)
    finally:
        jax.config.update("jax_log_compiles", False)
    assert sorted(items) == ["leaf_00000", "leaf_00001", "leaf_00003"]  # orbax refuses the empty one
    assert [m["shape"] for m in manifest["leaves"]] == [[3, 5, 7], [11], [0, 13], [2, 9, 4]]
    for k, x in tree.items():
        assert isinstance(back[k], jax.Array) and not back[k].committed  # as training's own arrays
        assert back[k].dtype == x.dtype and stacked[k].shape == (3,) + x.shape
        np.testing.assert_array_equal(np.asarray(back[k]), x)
        for i in range(3):
            np.testing.assert_array_equal(np.asarray(stacked[k][i]), x)


# -- a real kill -9 in the middle of saving -----------------------------------------------------
SAVER = r"""
import sys, jax.numpy as jnp
from icarus_jax.checkpoint import TrainCheckpointer
ckpt = TrainCheckpointer(sys.argv[1], keep=2)
for step in range(1, 1000):
    state = {"a": jnp.full((256, 1024), float(step)), "b": jnp.full((64,), float(step))}
    print("saving", step, flush=True)
    ckpt.save(step, state)
"""


@pytest.mark.parametrize("delay_s", [0.0, 0.05, 0.2])
def test_kill_9_during_save_leaves_a_loadable_checkpoint(tmp_path, delay_s):
    proc = subprocess.Popen([sys.executable, "-c", SAVER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if line.startswith("saving 3"):
                break
        time.sleep(delay_s)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    template = {"a": jnp.zeros((256, 1024)), "b": jnp.zeros((64,))}
    ckpt = TrainCheckpointer(tmp_path, keep=2)
    state, step = ckpt.restore(template)
    assert step >= 2
    assert float(state["a"][0, 0]) == float(step) and float(state["b"][-1]) == float(step)


# -- SIGTERM: finish the chunk, save, exit 0, say how to resume; then resume to the end ----------
def test_sigterm_saves_and_resume_finishes(tmp_path):
    run = tmp_path / "run"
    args = ["--preset", "smoke", "--num-envs", "16", "--unroll-length", "8", "--num-minibatches", "2",
            "--update-epochs", "1", "--hidden", "32,32", "--iterations-per-chunk", "2",
            "--checkpoint-every-chunks", "1000", "--total-steps", str(16 * 8 * 200)]
    proc = subprocess.Popen([sys.executable, "-m", "icarus_jax.train", "--out", str(run), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if "steps |" in line:  # the first progress line: training is under way
            proc.send_signal(signal.SIGTERM)
            break
    rest, _ = proc.communicate(timeout=300)
    out = "".join(lines) + rest
    assert proc.returncode == 0, out
    assert "stopped by SIGTERM" in out and f"--resume {run}" in out
    results = json.loads((run / "results.json").read_text())
    assert results["status"] == "interrupted"
    stopped_at = results["iteration"]
    assert 0 < stopped_at < 200
    # the stop's own checkpoint (the cadence alone would save none before iteration 2,000)
    assert (run / "checkpoints" / str(stopped_at)).is_dir(), sorted(p.name for p in (run / "checkpoints").iterdir())
    # the policy of the interrupted run is loadable
    policy_fn, params, meta = load_policy(run / "policy")
    assert policy_fn(params, jnp.zeros((73,))).shape == (4,)
    done = subprocess.run([sys.executable, "-m", "icarus_jax.train", "--resume", str(run), "--no-progress"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    results = json.loads((run / "results.json").read_text())
    assert results["status"] == "finished" and results["iteration"] == 200


@pytest.mark.parametrize("make_dir, message", [
    (lambda p: p / "missing", "no run there"),
    (lambda p: (p / "empty").mkdir() or p / "empty", "no run there"),
])
def test_resume_bad_directory_exits_2(tmp_path, make_dir, message):
    target = make_dir(tmp_path)
    out = subprocess.run([sys.executable, "-m", "icarus_jax.train", "--resume", str(target)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert message in out.stderr and "Traceback" not in out.stderr


def test_no_intact_checkpoint_exits_2(tmp_path):
    """Every checkpoint's array files truncated: one line naming the run, exit 2 (one damaged
    newest checkpoint falls back to an older one instead: tests/test_faults.py)."""
    run = tmp_path / "run"
    cfg = dataclasses.replace(RESUME_CFG, total_steps=2 * RESUME_CFG.steps_per_iteration)
    train(cfg, run, show_progress=False)
    for step_dir in (run / "checkpoints").iterdir():
        for f in step_dir.rglob("*"):
            if f.is_file() and f.parent.name == "d":
                f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    out = subprocess.run([sys.executable, "-m", "icarus_jax.train", "--resume", str(run)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2, out.stderr[-2000:]
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {run}: no intact checkpoint") and "Traceback" not in out.stderr


def test_existing_run_is_not_overwritten(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    out = subprocess.run([sys.executable, "-m", "icarus_jax.train", "--preset", "smoke", "--out", str(run)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "already holds a run" in out.stderr
