"""Brax's own PPO trains the racing env unchanged: our side-by-side peer (issue 2).

Brax gets the batched env icarus trains (`wrap_env=False`): our `AutoResetWrapper` restarts
finished episodes from a pool of fresh starts, redrawn every unroll by `PeriodicRefresh`, where
brax's `EpisodeWrapper`/`AutoResetWrapper` would cut episodes at a fixed length and replay one
cached first state.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest


def _device_put_replicated(tree, devices):
    """Stand-in for `jax.device_put_replicated`, which jax 0.10 removed and brax 0.14.2 still
    calls (google/brax#671): one stacked copy per device, sharded along the leading axis."""
    mesh = jax.sharding.Mesh(np.array(devices), ("devices",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("devices"))
    return jax.tree_util.tree_map(
        lambda x: jax.device_put(np.stack([np.asarray(x)] * len(devices)), sharding), tree)


@pytest.mark.timeout(300)
def test_brax_ppo_trains_the_env_for_a_few_iterations(env, monkeypatch):
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    from icarus_jax.envs.wrappers import AutoResetWrapper, PeriodicRefresh

    if not hasattr(jax, "device_put_replicated"):
        monkeypatch.setattr(jax, "device_put_replicated", _device_put_replicated, raising=False)

    progress, params_seen = [], []
    network_factory = functools.partial(
        ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(16,), value_hidden_layer_sizes=(16,))
    num_timesteps = 256
    make_policy, params, _ = ppo.train(
        PeriodicRefresh(AutoResetWrapper(env, pool_size=4), every=8), num_timesteps=num_timesteps,
        wrap_env=False,
        num_envs=8, episode_length=env.max_episode_steps, unroll_length=8, batch_size=8,
        num_minibatches=2, num_updates_per_batch=1, learning_rate=1e-3,
        num_evals=1, run_evals=False, num_eval_envs=8, network_factory=network_factory, seed=0,
        progress_fn=lambda step, metrics: progress.append((step, metrics)),
        policy_params_fn=lambda step, _, p: params_seen.append((step, p)))

    # One training epoch ran past num_timesteps, and reported finite losses.
    assert len(progress) == 1
    step, metrics = progress[0]
    assert step >= num_timesteps
    for name in ("training/policy_loss", "training/v_loss", "training/entropy_loss"):
        assert np.isfinite(float(metrics[name])), name
    assert float(metrics["training/sps"]) > 0
    # The policy really was updated: its parameters moved away from their initial values.
    (step0, init_params), (_, final_params) = params_seen[0], params_seen[-1]
    assert step0 == 0
    moved = jax.tree_util.tree_map(lambda a, b: float(jnp.max(jnp.abs(a - b))), init_params[1], final_params[1])
    assert max(jax.tree_util.tree_leaves(moved)) > 0.0
    for leaf in jax.tree_util.tree_leaves(final_params):
        assert np.all(np.isfinite(np.asarray(leaf)))
    # The trained policy drives our env: actions for a batch of observations, in [-1, 1].
    policy = make_policy(params, deterministic=True)
    obs = env.reset(jax.random.PRNGKey(0)).obs[None]
    action, _ = policy(obs, jax.random.PRNGKey(1))
    assert action.shape == (1, env.action_size)
    assert np.all(np.abs(np.asarray(action)) <= 1.0)


@pytest.mark.timeout(300)
def test_the_peer_benchmark_trains_icarus_for_the_steps_it_plans(capsys):
    """`bench/brax_peer.py`'s icarus side, at a tiny size: the chunk the train CLI builds,
    compiled apart from its timed parts, trains exactly the planned env steps."""
    from bench import brax_peer

    report = brax_peer.main(["--trainers", "icarus", "--num-envs", "8", "--unroll", "8", "--steps", "128",
                             "--chunks", "2", "--minibatches", "2", "--epochs", "1", "--hidden", "16"])
    result = report["results"]["icarus"]
    # 128 env steps of 8 envs x 8 steps: 2 iterations, one per timed part.
    assert (report["chunks"], report["iterations_per_part"]) == (2, 1)
    assert result["parts"] == 2 and result["env_steps"] == 128.0
    assert [p["env_steps"] for p in result["curve"]] == [64.0, 128.0]
    assert result["compile_s"] > 0 and result["steady_env_steps_per_s"] > 0
    assert "icarus" in capsys.readouterr().out
