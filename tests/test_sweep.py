"""Seed sweeps: seed k of a vmapped sweep trains as a single run with seed k (to float32 rounding),
the sweep compiles once, writes a run folder per seed and a summary, resumes exactly; and the
loop's callbacks."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from icarus_jax.checkpoint import TrainCheckpointer
from icarus_jax.train.policy import load_policy
from icarus_jax.config import PRESETS
from icarus_jax.train.loop import env_for, train
from icarus_jax.train.step import init_train_state
from icarus_jax.train.sweep import SUMMARY_GRADES, seed_dir, sweep_summary, train_sweep

# 16 envs x 8 steps, 2 iterations per chunk, 2 chunks; evaluation of 2 short episodes per chunk
# in the full sweep (the periodic evaluator's vmapped path), none in the comparisons.
CFG = dataclasses.replace(PRESETS["smoke"], num_envs=16, unroll_length=8, num_minibatches=2, update_epochs=1,
                          hidden=(32, 32), iterations_per_chunk=2, checkpoint_every_chunks=1,
                          eval_every_chunks=0, total_steps=4 * 16 * 8)
SEEDS = [3, 4]


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _checkpoint(run_dir, config):
    template = init_train_state(config, env_for(config))
    ckpt = TrainCheckpointer(run_dir)
    ts, it = ckpt.restore(template)
    ckpt.close()
    return ts, it


class _Recorder:
    """A user callback: what it was called with, per call."""

    def __init__(self):
        self.calls = []

    def __call__(self, env_steps, metrics, eval_result):
        self.calls.append((env_steps, dict(metrics), eval_result, len(metrics.records), metrics.final))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    base = dataclasses.replace(CFG, seed=SEEDS[0])
    sweep_calls = _Recorder()
    evaluated = dataclasses.replace(base, eval_every_chunks=1, eval_episodes=2)
    summary = train_sweep(evaluated, root / "sweep", n_seeds=2, show_progress=False, callbacks=[sweep_calls])
    single_calls = _Recorder()
    for k, seed in enumerate(SEEDS):
        train(dataclasses.replace(CFG, seed=seed), root / f"single_{seed}", show_progress=False,
              callbacks=[single_calls] if k == 0 else None)
    # A sweep of 2 iterations, then resumed to 4 (its configs extended as a longer run's).
    half = dataclasses.replace(base, total_steps=2 * CFG.steps_per_iteration)
    train_sweep(half, root / "resumed", n_seeds=2, show_progress=False)
    for seed in SEEDS:
        path = seed_dir(root / "resumed", seed) / "config.json"
        path.write_text(json.dumps(dataclasses.replace(CFG, seed=seed).to_json()))
    resumed = train_sweep(base, root / "resumed", resume=True, show_progress=False)
    return {"root": root, "summary": summary, "resumed": resumed, "sweep_calls": sweep_calls,
            "single_calls": single_calls}


def test_sweep_seed_trains_as_the_single_run_of_that_seed(runs):
    """Within float32 rounding, not bit for bit: vmap adds the seed axis to every op, and XLA's CPU
    backend then fuses and vectorizes the MJX physics differently (the first differences, of one
    ulp, are in the mass-matrix factorization), which the training carries on. Every integer of
    the state (iteration, curriculum, episode bookkeeping) is identical."""
    root = runs["root"]
    for seed in SEEDS:
        cfg = dataclasses.replace(CFG, seed=seed)
        swept, it_s = _checkpoint(seed_dir(root / "sweep", seed), cfg)
        single, it_1 = _checkpoint(root / f"single_{seed}", cfg)
        assert it_s == it_1 == 4
        for a, b in zip(_leaves(swept), _leaves(single)):
            if a.dtype.kind in "iub":
                np.testing.assert_array_equal(a, b)
            elif a.size:
                assert np.max(np.abs(a - b)) <= 1e-4 * max(float(np.max(np.abs(b))), 1.0)
        for a, b in zip(_leaves(swept.params), _leaves(single.params)):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    a, b = (_leaves(_checkpoint(seed_dir(root / "sweep", s), dataclasses.replace(CFG, seed=s))[0].params)
            for s in SEEDS)
    assert any(not np.allclose(x, y, atol=1e-3) for x, y in zip(a, b))  # the seeds did differ


def test_sweep_compiles_once_and_writes_a_run_folder_per_seed(runs):
    root, summary = runs["root"] / "sweep", runs["summary"]
    assert summary["chunk_compiles"] == 1 and summary["status"] == "finished"
    assert [r["seed"] for r in summary["per_seed"]] == SEEDS
    on_disk = json.loads((root / "sweep.json").read_text())
    assert on_disk["seeds"] == SEEDS and on_disk["per_seed"] == json.loads(json.dumps(summary["per_seed"]))
    for seed in SEEDS:
        d = seed_dir(root, seed)
        assert json.loads((d / "config.json").read_text())["seed"] == seed
        assert [json.loads(line)["iteration"] for line in (d / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3, 4]
        results = json.loads((d / "results.json").read_text())
        assert results["iteration"] == 4 and results["status"] == "finished"
        _, params, meta = load_policy(d / "policy")
        assert meta["config"]["seed"] == seed


def test_sweep_resume_is_exact(runs):
    root = runs["root"]
    assert runs["resumed"]["chunk_compiles"] == 1
    for seed in SEEDS:
        cfg = dataclasses.replace(CFG, seed=seed)
        full, _ = _checkpoint(seed_dir(root / "sweep", seed), cfg)
        resumed, it = _checkpoint(seed_dir(root / "resumed", seed), cfg)
        assert it == 4
        for a, b in zip(_leaves(full), _leaves(resumed)):
            np.testing.assert_array_equal(a, b)
        lines = (seed_dir(root / "resumed", seed) / "metrics.jsonl").read_text().splitlines()
        assert [json.loads(line)["iteration"] for line in lines] == [1, 2, 3, 4]


def test_callbacks_get_each_chunk_once_per_seed(runs):
    sweep_calls, single_calls = runs["sweep_calls"].calls, runs["single_calls"].calls
    # A single run: one call per chunk, the chunk's last iteration, its two records.
    assert [(c[1]["iteration"], c[3], c[4]) for c in single_calls] == [(2, 2, False), (4, 2, True)]
    assert [c[0] for c in single_calls] == [2 * CFG.steps_per_iteration, 4 * CFG.steps_per_iteration]
    assert all(c[2] is None for c in single_calls)  # no evaluation in these runs
    assert all(type(v) in (int, float) for v in single_calls[0][1].values())  # plain numbers, no arrays
    # The sweep: per chunk, once per seed, in seed order; each seed's values are its own, and its
    # evaluation document is the one written to its eval/.
    assert [(c[1]["seed"], c[1]["iteration"]) for c in sweep_calls] == [(3, 2), (4, 2), (3, 4), (4, 4)]
    for env_steps, metrics, doc, _, _ in sweep_calls:
        path = seed_dir(runs["root"] / "sweep", metrics["seed"]) / "eval" / f"eval_{metrics['iteration']:07d}.json"
        assert json.loads(path.read_text())["kpis"] == json.loads(json.dumps(doc["kpis"]))
    # The evaluator compiled once, ahead of time (reported by the first evaluation), then reused.
    compile_s = [c[2]["timing"]["compile_s"] for c in sweep_calls]
    assert compile_s[0] > 0 and compile_s[2:] == [0.0, 0.0]
    records = [json.loads(line) for line in (seed_dir(runs["root"] / "sweep", 4) / "metrics.jsonl").read_text().splitlines()]
    assert sweep_calls[3][1]["loss/total"] == records[-1]["loss/total"]
    assert single_calls[1][1]["loss/total"] == pytest.approx(sweep_calls[2][1]["loss/total"], rel=1e-4)


def test_sweep_evaluation_scores_each_seed_as_the_harness_does(runs):
    # The vmapped periodic evaluation of seed k against the harness's own call on seed k's policy.
    from icarus_jax.eval.rollout import evaluate

    for seed in SEEDS:
        d = seed_dir(runs["root"] / "sweep", seed)
        policy_fn, params, _ = load_policy(d / "policy")
        ref = evaluate(policy_fn, params, episodes=2)
        doc = json.loads((d / "eval" / "eval_0000004.json").read_text())
        for key in ("completion_rate", "crash_rate", "mean_gates_reached"):
            assert doc["kpis"][key] == ref.kpis[key], (seed, key)
        assert [e["gates_reached"] for e in doc["episodes"]] == list(ref.episodes["gates_reached"])
        assert [e["episode_time_s"] for e in doc["episodes"]] == list(ref.episodes["episode_time_s"])
        assert (d / "best" / "eval.json").is_file()


def test_summary_counts_the_first_evaluation_at_each_grade(tmp_path):
    # Hand-made eval files of one seed: D, B, S, A -> B first at the second, S and A at the third.
    d = seed_dir(tmp_path, 7)
    (d / "eval").mkdir(parents=True)
    for i, (grade, lap) in enumerate([("D", None), ("B", 9.0), ("S", 5.0), ("A", 6.0)]):
        doc = {"kpis": {"grade": grade + " - x", "completion_rate": 0.5, "mean_lap_time_s": lap},
               "iteration": 10 * (i + 1), "env_steps": 1000.0 * (i + 1), "wall_s": float(i + 1)}
        (d / "eval" / f"eval_{10 * (i + 1):07d}.json").write_text(json.dumps(doc))
    row = sweep_summary(tmp_path, [7])["per_seed"][0]
    first = row["first_reached"]
    assert [first[f"benchmark_{g}"]["iteration"] for g in SUMMARY_GRADES] == [20, 30, 30]
    assert row["final_grade"] == "A" and row["final_lap_s"] == 6.0


def test_cli_seeds_bad_value_exits_2(tmp_path):
    out = subprocess.run([sys.executable, "-m", "icarus_jax.train", "--out", str(tmp_path / "r"), "--seeds", "0"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "seeds" in out.stderr and "Traceback" not in out.stderr
