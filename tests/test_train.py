"""PPO pieces against independent references, and the fused step's compile/determinism/learning."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icarus_jax.config import PRESETS, TrainConfig
from icarus_jax.envs import StageConfig, make_env
from icarus_jax.train.gae import compute_gae
from icarus_jax.train.losses import Batch, ppo_loss
from icarus_jax.train.networks import LOG_STD_MAX, LOG_STD_MIN, Params, squashed_log_prob
from icarus_jax.train.step import flat_opt_state, init_sweep_state, init_train_state, make_optimizer, make_train_chunk


# -- GAE ----------------------------------------------------------------------------------------
def numpy_gae(rewards, values, next_values, dones, truncs, gamma, lam):
    """Reference loop, written out step by step."""
    T, B = rewards.shape
    adv = np.zeros((T, B))
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            if dones[t, b]:
                # episode ended at t: bootstrap only a truncation, never continue the chain
                boot = next_values[t, b] if truncs[t, b] else 0.0
                running = rewards[t, b] + gamma * boot - values[t, b]
            else:
                running = rewards[t, b] + gamma * next_values[t, b] - values[t, b] + gamma * lam * running
            adv[t, b] = running
    return adv, adv + values


def test_gae_matches_numpy_reference():
    rng = np.random.default_rng(0)
    T, B = 17, 5
    rewards = rng.normal(size=(T, B))
    values = rng.normal(size=(T, B))
    next_values = rng.normal(size=(T, B))
    dones = rng.random((T, B)) < 0.2
    truncs = dones & (rng.random((T, B)) < 0.5)
    adv, ret = compute_gae(*(jnp.asarray(x, jnp.float32) for x in (rewards, values, next_values, dones, truncs)),
                           gamma=0.99, lam=0.95)
    ref_adv, ref_ret = numpy_gae(rewards, values, next_values, dones, truncs, 0.99, 0.95)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-5, atol=1e-5)


def test_gae_single_step_by_hand():
    # one env, two steps, no dones: delta1 = 1 + 0.5*2 - 1 = 1; delta0 = 0 + 0.5*1 - 0 = 0.5
    # adv1 = 1, adv0 = 0.5 + 0.5*0.5*1 = 0.75
    adv, _ = compute_gae(jnp.array([[0.0], [1.0]]), jnp.array([[0.0], [1.0]]), jnp.array([[1.0], [2.0]]),
                         jnp.zeros((2, 1)), jnp.zeros((2, 1)), gamma=0.5, lam=0.5)
    np.testing.assert_allclose(np.asarray(adv)[:, 0], [0.75, 1.0], rtol=1e-6)


# -- PPO loss -----------------------------------------------------------------------------------
class _ConstantNets:
    """Mean action 0 and value 0 for every observation: the loss's arithmetic alone is tested."""

    def mean(self, params, obs):
        return jnp.zeros((obs.shape[0], 1))

    def value_fn(self, params, obs):
        return jnp.zeros((obs.shape[0],))


class _Params:
    log_std = jnp.zeros((1,))


def test_ppo_loss_hand_computed():
    # new log-probs under N(0, 1) squashed: u=0 -> -0.5 ln(2 pi); u=1 -> -0.5 - 0.5 ln(2 pi) - ln(1 - tanh(1)^2)
    half_log_2pi = 0.5 * math.log(2 * math.pi)
    new = np.array([-half_log_2pi, -0.5 - half_log_2pi - math.log(1 - math.tanh(1.0) ** 2)])
    ratios = np.array([1.5, 0.5])
    batch = Batch(obs=jnp.zeros((2, 3)), u=jnp.array([[0.0], [1.0]]), log_prob=jnp.asarray(new - np.log(ratios)),
                  advantage=jnp.array([1.0, -1.0]), target=jnp.array([1.0, 3.0]))
    total, parts = ppo_loss(_Params(), _ConstantNets(), batch, clip_eps=0.2, vf_coef=0.5, ent_coef=0.01,
                            normalize_advantage=False)
    # surrogates: min(1.5, 1.2) = 1.2 and min(-0.5, -0.8) = -0.8 -> policy loss -(0.4 / 2) = -0.2
    assert float(parts["loss/policy"]) == pytest.approx(-0.2, abs=1e-5)
    assert float(parts["loss/value"]) == pytest.approx(0.5 * (1 + 9) / 2, abs=1e-5)
    entropy = 0.5 * (math.log(2 * math.pi) + 1)
    assert float(parts["loss/entropy"]) == pytest.approx(entropy, abs=1e-5)
    assert float(total) == pytest.approx(-0.2 + 0.5 * 2.5 - 0.01 * entropy, abs=1e-5)
    assert float(parts["loss/clip_frac"]) == pytest.approx(1.0)


def test_the_log_std_is_held_inside_its_bounds_where_it_has_a_gradient():
    # One sample at the mean (u = 0 = mean) with advantage 1, ratio 1, no entropy bonus: its
    # log-prob is -log_std - ln(2 pi)/2, so d(policy loss)/d(log_std) = +1 (a smaller std makes it
    # likelier) inside the bounds, half of that exactly at the cap (the clip's tie), and 0 past it:
    # a parameter past the cap would stay there, so every update projects it back.
    def loss(log_std, raw):
        params = _Params()
        params.log_std = log_std
        behaviour = -min(raw, LOG_STD_MAX) - 0.5 * math.log(2 * math.pi)  # ratio 1 at log_std = raw
        batch = Batch(obs=jnp.zeros((1, 3)), u=jnp.zeros((1, 1)), log_prob=jnp.array([behaviour]),
                      advantage=jnp.ones((1,)), target=jnp.zeros((1,)))
        return ppo_loss(params, _ConstantNets(), batch, clip_eps=0.2, vf_coef=0.0, ent_coef=0.0,
                        normalize_advantage=False)[0]

    for raw, grad in ((-0.5, 1.0), (LOG_STD_MAX, 0.5), (0.4, 0.0)):
        assert float(jax.grad(loss)(jnp.array([raw]), raw)[0]) == pytest.approx(grad, abs=1e-6)


def test_the_optimizer_is_clip_then_adam_by_hand_in_either_layout():
    """Both layouts of `make_optimizer` take the steps of clipping by the global norm, then
    Adam, written out here in numpy; the flat one's state is the per-array one's, raveled."""
    cfg = dataclasses.replace(PRESETS["default"], learning_rate=1e-2, max_grad_norm=0.5)
    params = Params(policy={"w": jnp.ones((2, 3))}, value={"b": jnp.zeros((2,))}, log_std=jnp.full((2,), -0.5))
    grads = [Params(policy={"w": jnp.full((2, 3), 0.3 * k - 0.4)}, value={"b": jnp.array([0.1 * k, -0.2])},
                    log_std=jnp.array([0.05, 0.02 * k])) for k in range(1, 4)]
    b1, b2, eps, lr = 0.9, 0.999, 1e-5, 1e-2
    m = v = np.zeros(10)
    expected = []
    for t, g in enumerate(grads, start=1):
        flat = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(g)])
        flat = flat * min(1.0, 0.5 / np.linalg.norm(flat))
        m, v = b1 * m + (1 - b1) * flat, b2 * v + (1 - b2) * flat ** 2
        expected.append(-lr * (m / (1 - b1 ** t)) / (np.sqrt(v / (1 - b2 ** t)) + eps))
    states = {}
    for layout in (True, False):
        opt = make_optimizer(cfg, flat=layout)
        state = opt.init(params)
        for g, want in zip(grads, expected):
            updates, state = opt.update(g, state, params)
            got = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(updates)])
            np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-9)
        states[layout] = state
    for x, y in zip(jax.tree_util.tree_leaves(flat_opt_state(states[False])), jax.tree_util.tree_leaves(states[True])):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6)
    assert states[True][1][0].mu.shape == (10,)  # one vector, not one array per parameter


def test_the_update_takes_the_steps_of_a_minibatch_loop_written_out():
    """`make_ppo_update` against its definition stepped by hand in Python: per epoch a permutation
    drawn from the split key, per minibatch the loss's gradient, the optimizer on the parameter
    tree, the update added leaf by leaf and the log-std clipped to its bounds. The parameters and
    every step's loss parts (epochs x minibatches) agree; a log-std pushed past its cap is held
    there."""
    from icarus_jax.train.policy import ACTION_SIZE, OBS_SIZE, networks_for
    from icarus_jax.train.step import make_ppo_update

    cfg = dataclasses.replace(PRESETS["smoke"], num_envs=8, unroll_length=4, num_minibatches=4, update_epochs=2,
                              hidden=(8, 8), learning_rate=3e-2).validate()
    nets, params = networks_for(cfg)
    params = params.replace(log_std=jnp.array([LOG_STD_MAX - 1e-4, -0.3, LOG_STD_MIN + 1e-4, -1.0]))
    n = cfg.steps_per_iteration
    k = jax.random.split(jax.random.PRNGKey(3), 5)
    # Advantages that push every std up: the cap is reached and must hold.
    batch = Batch(obs=jax.random.normal(k[0], (n, OBS_SIZE)), u=3.0 * jax.random.normal(k[1], (n, ACTION_SIZE)),
                  log_prob=jnp.full((n,), -12.0), advantage=jnp.abs(jax.random.normal(k[3], (n,))) + 1.0,
                  target=jax.random.normal(k[4], (n,)))
    opt = make_optimizer(cfg)
    key = jax.random.PRNGKey(7)
    got_params, _, got_parts = jax.jit(make_ppo_update(cfg, nets, opt))(params, opt.init(params), key, batch)

    loss_kw = dict(clip_eps=cfg.clip_eps, vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef,
                   normalize_advantage=cfg.normalize_advantage)
    p, state, parts = params, opt.init(params), []
    for _ in range(cfg.update_epochs):
        key, k_perm = jax.random.split(key)
        perm = np.asarray(jax.random.permutation(k_perm, n)).reshape(cfg.num_minibatches, -1)
        row = []
        for idx in perm:
            mb = jax.tree_util.tree_map(lambda x: x[idx], batch)
            (_, aux), grads = jax.value_and_grad(ppo_loss, has_aux=True)(p, nets, mb, **loss_kw)
            updates, state = opt.update(grads, state, p)
            p = jax.tree_util.tree_map(lambda a, u: a + u, p, updates)
            p = p.replace(log_std=jnp.clip(p.log_std, LOG_STD_MIN, LOG_STD_MAX))  # back inside its bounds
            row.append({**aux, "grad_norm": np.sqrt(sum(float(jnp.sum(g ** 2)) for g in jax.tree_util.tree_leaves(grads)))})
        parts.append(row)
    for a, b in zip(jax.tree_util.tree_leaves(got_params), jax.tree_util.tree_leaves(p)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert float(got_params.log_std[0]) == LOG_STD_MAX  # held at the cap, not past it
    assert float(got_params.log_std[1]) > -0.3  # moved up, inside the bounds
    assert sorted(got_parts) == sorted(parts[0][0])
    for name, values in got_parts.items():
        assert values.shape == (cfg.update_epochs, cfg.num_minibatches), name
        want = np.array([[float(step[name]) for step in row] for row in parts])
        np.testing.assert_allclose(np.asarray(values), want, rtol=1e-4, atol=1e-6, err_msg=name)


def test_the_flat_optimizer_compiles_a_gradient_step_to_fewer_operations():
    """What the flat layout is for: the compiled minibatch step has at least one operation fewer
    per parameter array than the per-array layout's (bench.update_ops counts them)."""
    from bench.update_ops import counted, loop_body_ops
    from icarus_jax.train.policy import ACTION_SIZE, OBS_SIZE, networks_for
    from icarus_jax.train.step import make_ppo_update

    cfg = dataclasses.replace(PRESETS["smoke"], num_envs=8, unroll_length=4, num_minibatches=2, update_epochs=1,
                              hidden=(8, 8)).validate()
    nets, params = networks_for(cfg)
    n = cfg.steps_per_iteration
    batch = Batch(obs=jnp.ones((n, OBS_SIZE)), u=jnp.zeros((n, ACTION_SIZE)), log_prob=jnp.zeros((n,)),
                  advantage=jnp.arange(n, dtype=jnp.float32), target=jnp.ones((n,)))
    ops = {}
    for flat in (True, False):
        opt = make_optimizer(cfg, flat=flat)
        compiled = jax.jit(make_ppo_update(cfg, nets, opt)).lower(
            params, opt.init(params), jax.random.PRNGKey(0), batch).compile()
        ops[flat] = counted(loop_body_ops(compiled.as_text()))
    assert ops[True] <= ops[False] - len(jax.tree_util.tree_leaves(params)), ops


def test_squashed_log_prob_matches_numerical_density():
    # a = tanh(u), u ~ N(m, s): P(a < A) = Phi((atanh A - m) / s); differentiate numerically.
    m, s = 0.3, 0.7

    def cdf(a):
        return 0.5 * (1 + math.erf((math.atanh(a) - m) / (s * math.sqrt(2))))

    for a in (-0.9, -0.3, 0.0, 0.5, 0.95):
        h = 1e-5
        density = (cdf(a + h) - cdf(a - h)) / (2 * h)
        u = jnp.array([math.atanh(a)])
        ours = float(jnp.exp(squashed_log_prob(u, jnp.array([m]), jnp.log(jnp.array([s])))))
        assert ours == pytest.approx(density, rel=1e-3)


# -- the fused step -------------------------------------------------------------------------------
TINY = dataclasses.replace(PRESETS["smoke"], num_envs=16, unroll_length=8, num_minibatches=2, update_epochs=1,
                           iterations_per_chunk=2, hidden=(32, 32))


@pytest.fixture(scope="module")
def tiny_chunk():
    env = make_env(max_episode_steps=TINY.max_episode_steps)
    return env, make_train_chunk(TINY, env)


def test_unalias_gives_every_leaf_its_own_buffer_in_one_program():
    """A state whose leaves share buffers (one array twice, and jit's equal outputs) comes out
    with the same values in distinct buffers, from one compiled program for the whole tree."""
    from icarus_jax.train import step

    shared = jnp.arange(3.0)
    a, b = jax.jit(lambda: (jnp.zeros((2, 2)), jnp.zeros((2, 2))))()
    tree = {"x": shared, "y": shared, "a": a, "b": b, "n": jnp.array(7, jnp.int32), "k": jnp.ones((4,), jnp.uint32)}
    before = step._copy_leaves._cache_size()
    out = step.unalias(tree)
    assert step._copy_leaves._cache_size() == before + 1  # one program, whatever the leaves' shapes
    leaves = jax.tree_util.tree_leaves(out)
    pointers = {x.unsafe_buffer_pointer() for x in leaves}
    assert len(pointers) == len(leaves)
    assert not pointers & {x.unsafe_buffer_pointer() for x in jax.tree_util.tree_leaves(tree)}
    for x, y in zip(leaves, jax.tree_util.tree_leaves(tree)):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_same_seed_same_parameters(tiny_chunk):
    env, chunk = tiny_chunk
    a, _ = chunk(init_train_state(TINY, env))
    b, _ = chunk(init_train_state(TINY, env))
    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    c, _ = chunk(init_train_state(dataclasses.replace(TINY, seed=1), env))
    assert any(not np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(c.params)))


def test_training_keeps_the_log_std_parameter_inside_its_bounds(tiny_chunk):
    # A policy loaded with its log-std past the bounds (the 400M-step GPU default ended at
    # +0.0008, past the cap of 0): the first update brings the parameter back inside.
    env, chunk = tiny_chunk
    ts = init_train_state(TINY, env)
    ts = ts.replace(params=ts.params.replace(log_std=jnp.array([0.5, 0.001, -0.3, -6.0])))
    ts, _ = chunk(ts)
    log_std = np.asarray(ts.params.log_std)
    assert np.all(log_std <= LOG_STD_MAX) and np.all(log_std >= LOG_STD_MIN), log_std
    assert log_std[2] != -0.3  # an inside value is trained, not held


def test_compiles_once_across_iterations_promotions_and_demotions(tiny_chunk):
    env, chunk = tiny_chunk
    ts = init_train_state(TINY, env)
    ts, _ = chunk(ts)
    size = chunk._cache_size()
    # A full window of successes: the next curriculum update promotes to stage 1.
    cur = ts.curriculum
    ts = ts.replace(curriculum=cur.replace(window=jnp.ones_like(cur.window), window_count=jnp.asarray(10**6, jnp.int32)))
    ts, m = chunk(ts)
    assert int(ts.curriculum.stage) == 1
    assert int(ts.env_state.info["reset_pool"].stage) == 1  # the stage reaches the env as data
    ts, m = chunk(ts)
    # Long in stage 1 with a full window of failures: the next update demotes to stage 0.
    cur = ts.curriculum
    ts = ts.replace(curriculum=cur.replace(window=jnp.zeros_like(cur.window),  # two buffers: both donated
                                           window_count=jnp.asarray(10**6, jnp.int32),
                                           episodes_in_stage=jnp.asarray(10**6, jnp.int32)))
    ts, m = chunk(ts)
    assert int(ts.curriculum.stage) == 0 and int(ts.curriculum.demotions) == 1
    assert np.asarray(m["curriculum/demotions"]).tolist() == [1.0, 1.0]
    assert int(ts.env_state.info["reset_pool"].stage) == 0
    assert chunk._cache_size() == size
    assert np.all(np.isfinite(np.asarray(m["loss/total"])))


def test_tiny_training_improves_gates_passed():
    """One gate 3 m ahead with a wide aperture: short runs must learn to fly through it.

    Four seeds train at once (the sweep's vmapped chunk) and are judged together: a single run
    of 128 envs is too noisy to judge. At learning rate 3e-4 one seed passed and others did not,
    and which ones changed with the jax version (0.10.2 vs 0.12.0.1); at 1e-4 all four improved on
    both, the seed mean of the last 4 chunks reaching 0.28 from 0.09."""
    easy = StageConfig(n_gates=1, layout="straight", spacing=3.0, gate_size=2.0, pos_noise_xy=0.0,
                       pos_noise_z=0.0, yaw_noise_deg=0.0, start_noise_m=0.05,
                       gate_time_budget_entry=150, gate_time_budget_target=150)
    cfg = dataclasses.replace(PRESETS["smoke"], num_envs=128, unroll_length=16, num_minibatches=4, update_epochs=4,
                              learning_rate=1e-4, hidden=(64, 64), iterations_per_chunk=10, init_log_std=-1.2,
                              max_episode_steps=200)
    env = make_env(stages=(easy,), max_episode_steps=200)
    seeds = [0, 1, 2, 3]
    chunk = make_train_chunk(cfg, env, sweep=True)
    ts = init_sweep_state(cfg, env, seeds)
    history = []  # per chunk, per seed: mean gates passed per finished episode
    for _ in range(16):
        ts, m = chunk(ts)
        history.append(np.asarray(m["episode/gates_passed"]).reshape(len(seeds), -1).mean(axis=1))
    history = np.array(history)
    # Compare the first 2 chunks with the last 4.
    first, last = history[:2].mean(axis=0), history[-4:].mean(axis=0)
    assert last.mean() > first.mean() + 0.1 and last.mean() > 0.2, history.round(2).T
    assert np.sum(last > first) >= 3, history.round(2).T  # not one lucky seed


# -- best/ is chosen on validation episodes ----------------------------------------------------
# The tiny config of tests/test_resume.py (the same compiled chunk: the persistent cache serves it),
# saving a checkpoint only at the end.
TINY_CFG = dataclasses.replace(PRESETS["smoke"], num_envs=16, unroll_length=8, num_minibatches=2,
                               update_epochs=1, hidden=(32, 32), iterations_per_chunk=2,
                               checkpoint_every_chunks=10, eval_every_chunks=1)


def _kpis(letter, completion, lap):
    from icarus_jax.eval.grade import GRADE_STRINGS
    return {"grade": GRADE_STRINGS[letter], "completion_rate": completion, "crash_rate": 0.0,
            "mean_lap_time_s": lap}


def test_best_checkpoint_is_chosen_on_validation_not_on_the_benchmark(tmp_path):
    import json

    from icarus_jax.train.loop import train
    # Three evaluations: the benchmark gets better each time, the validation score worse after the
    # second. best/ must hold the second (validation S at 4.0 s), not the third (benchmark S).
    docs = iter([
        {"kpis": _kpis("D", 0.0, None), "validation": {"kpis": _kpis("A", 0.8, 5.0), "sets": ["first"]}},
        {"kpis": _kpis("C", 0.3, 7.0), "validation": {"kpis": _kpis("S", 0.95, 4.0), "sets": ["second"]}},
        {"kpis": _kpis("S", 1.0, 3.5), "validation": {"kpis": _kpis("B", 0.5, 4.0), "sets": ["third"]}},
    ])
    # 5 iterations and a step asked: 6 iterations, three whole chunks of 2, run
    cfg = dataclasses.replace(TINY_CFG, total_steps=5 * TINY_CFG.steps_per_iteration + 1)
    results = train(cfg, tmp_path / "run", show_progress=False, evaluator=lambda params: next(docs))
    assert results["env_steps"] == cfg.env_steps_run == 6 * 16 * 8 > cfg.total_steps
    best = json.loads((tmp_path / "run" / "best" / "eval.json").read_text())
    assert best["validation"]["sets"] == ["second"] and best["iteration"] == 4
    assert best["kpis"] == _kpis("C", 0.3, 7.0)  # its benchmark result, recorded beside it
    meta = json.loads((tmp_path / "run" / "best" / "policy.json").read_text())
    assert meta["iteration"] == 4 and meta["validation_kpis"] == _kpis("S", 0.95, 4.0)
    assert results["best_eval"] == _kpis("C", 0.3, 7.0)


# -- the command --------------------------------------------------------------------------------
@pytest.mark.parametrize("args, field", [
    (["--num-envs", "-3"], "num_envs"),
    (["--total-steps", "-1"], "total_steps"),
    (["--num-envs", "10", "--unroll-length", "3", "--num-minibatches", "7"], "num_minibatches"),
    (["--gamma", "abc"], "gamma"),
    (["--preset", "nope"], "preset"),
    (["--no-such-field", "1"], "no-such-field"),
    (["--start-along", "0.95"], "start_along"),
    (["--limits-fraction", "1.5"], "limits_fraction"),
    (["--bonus-form", "shaped"], "bonus_form"),
    (["--start-stage", "4"], "start_stage"),
    (["--start-stage", "-5"], "start_stage"),  # the default's four stages: -4..3
    (["--init", "pretrained", "--hidden", "64,64"], "init"),
])
def test_cli_bad_values_exit_2_naming_the_field(args, field, tmp_path):
    out = subprocess.run([sys.executable, "-m", "icarus_jax.train", "--out", str(tmp_path / "r"), *args],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    lines = [line for line in out.stderr.splitlines() if line.startswith("error")]
    assert len(lines) == 1 and field in lines[0], out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "r").exists()  # a refused command leaves nothing behind


def test_cli_help_names_each_fields_default_once():
    from icarus_jax.train.cli import build_parser

    text = " ".join(build_parser().format_help().split())  # argparse wraps lines
    assert "(default: None)" not in text
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        shown = ",".join(map(str, f.default)) if isinstance(f.default, tuple) else str(f.default)
        assert text.count(f"{flag} V (default: {shown})") == 1, flag


def test_the_run_length_line_says_what_whole_chunks_train():
    from icarus_jax.train.cli import run_length
    smoke = PRESETS["smoke"]  # 40,960 = 40 iterations of 64 x 16, four chunks of 10: exact
    assert run_length(smoke) == "64 envs x 16 steps, 40 iterations, 40,960 env steps"
    # 8,192 steps of 256 x 32 is one iteration; a chunk is 5: 5 x 8,192 = 40,960 steps train
    short = dataclasses.replace(smoke, num_envs=256, unroll_length=32, iterations_per_chunk=5, total_steps=8192)
    assert (short.num_chunks, short.iterations_run, short.env_steps_run) == (1, 5, 40_960)
    assert run_length(short) == ("256 envs x 32 steps, 5 iterations, 40,960 env steps "
                                 "(total_steps 8,192 rounded up to whole chunks of 5 iterations)")
    # the GPU default: 400M / 262,144 = 1,525.9 -> 1,526 iterations -> 153 chunks of 10
    assert PRESETS["default"].env_steps_run == 1530 * 8192 * 32 == 401_080_320


def test_cpu_form_of_the_default_preset_fits_20_minutes_and_evaluates():
    from icarus_jax.config import resolve_for_backend
    from icarus_jax.train.cli import expected_duration

    cpu = resolve_for_backend(PRESETS["default"], "default", "cpu", set())
    assert (cpu.num_envs, cpu.total_steps, cpu.hidden) == (256, 24_000_000, (128, 128))
    assert 0 < cpu.eval_every_chunks * cpu.iterations_per_chunk * cpu.steps_per_iteration < cpu.total_steps
    # fields the user set are kept; the GPU and other presets are untouched
    mine = resolve_for_backend(dataclasses.replace(PRESETS["default"], total_steps=123), "default", "cpu",
                               {"total_steps"})
    assert mine.total_steps == 123 and mine.num_envs == 256
    assert resolve_for_backend(PRESETS["default"], "default", "gpu", set()) == PRESETS["default"]
    assert resolve_for_backend(PRESETS["smoke"], "smoke", "cpu", set()) == PRESETS["smoke"]
    note = expected_duration("default", "cpu", set(), cpu)
    # 24M steps at the measured 29.1-47.0 s per million: 11.6-18.8 min
    assert note.startswith("expected: about 12-19 min on a 2-core CPU"), note
    gpu = expected_duration("default", "gpu", set(), PRESETS["default"])
    assert gpu.startswith("expected: about 3 min on one H100"), gpu  # 400M x 0.385 s per million: 154 s
    assert expected_duration("default", "cpu", {"num_envs"}, cpu) is None  # not the measured shapes
    # nor when a shape came from a policy (--init pretrained on a CPU trains (256, 256) networks)
    assert expected_duration("default", "cpu", set(), dataclasses.replace(cpu, hidden=(256, 256))) is None
    assert expected_duration("smoke", "cpu", set(), PRESETS["smoke"]) is None


def test_a_host_with_spare_cores_starts_the_evaluator_once_the_chunk_is_lowered(tmp_path, monkeypatch):
    from icarus_jax.train import loop

    calls = []

    def record(evaluator, params_like, after=None):
        calls.append({"evaluator": evaluator, "like": params_like, "after": after})
        return True

    monkeypatch.setattr(loop, "spare_cores", lambda: True)
    monkeypatch.setattr(loop, "compile_evaluator_ahead", record)
    # Program objects of their own, as in a fresh process (an earlier run here compiled its chunk
    # ahead already); their traced and compiled forms still come from the caches on disk.
    from icarus_jax import program_cache
    monkeypatch.setattr(program_cache, "_PROGRAMS", {})
    docs = iter([{"kpis": _kpis("D", 0.0, None), "validation": {"kpis": _kpis("D", 0.0, None), "sets": []}}
                 for _ in range(3)])
    evaluator = lambda params: next(docs)  # noqa: E731
    cfg = dataclasses.replace(TINY_CFG, total_steps=2 * TINY_CFG.steps_per_iteration)
    loop.train(cfg, tmp_path / "run", show_progress=False, evaluator=evaluator)
    # Once before the initial state's program runs (after the chunk's lowering), once more as the
    # loop starts (a no-op for an evaluator already compiling); both for the run's own evaluator.
    assert [c["evaluator"] is evaluator for c in calls] == [True, True]
    early, at_loop = calls
    chunk = loop.make_train_chunk(cfg, loop.env_for(cfg), keep_traced=True)  # the run's program object
    assert early["after"] is chunk.lowered_ahead and at_loop["after"] is None
    from icarus_jax.train.policy import load_policy
    final = load_policy(tmp_path / "run" / "policy")[1]
    for like in (early["like"], at_loop["like"]):  # the parameters' shapes, known before any ran
        assert [(x.shape, x.dtype) for x in jax.tree_util.tree_leaves(like)] == \
            [(x.shape, x.dtype) for x in jax.tree_util.tree_leaves(final)]
