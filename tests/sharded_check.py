"""Run by tests/test_sharding.py in a subprocess with 4 simulated CPU devices: the sharded
training step must match the single-device one on a tiny config."""

import dataclasses
import json
import sys

import jax
import numpy as np

from icarus_jax.config import PRESETS
from icarus_jax.train.loop import env_for
from icarus_jax.train.step import init_train_state, make_mesh, make_train_chunk, shard_train_state


def main() -> None:
    assert jax.device_count() == 4, jax.devices()
    cfg = dataclasses.replace(PRESETS["smoke"], num_envs=16, unroll_length=8, num_minibatches=2,
                              update_epochs=1, iterations_per_chunk=2, hidden=(32, 32))
    env = env_for(cfg)
    single = make_train_chunk(cfg, env)
    ts1, m1 = single(init_train_state(cfg, env))
    mesh = make_mesh("all")
    ts = shard_train_state(init_train_state(cfg, env), mesh)
    sharded = make_train_chunk(cfg, env, mesh=mesh, template=ts)
    ts4, m4 = sharded(ts)
    obs_shards = len(ts4.env_state.obs.addressable_shards)
    diffs = [float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
             for a, b in zip(jax.tree_util.tree_leaves(ts1.params), jax.tree_util.tree_leaves(ts4.params))]
    scale = max(float(np.max(np.abs(np.asarray(a)))) for a in jax.tree_util.tree_leaves(ts1.params))
    json.dump({"max_param_diff": max(diffs), "param_scale": scale, "obs_shards": obs_shards,
               "obs_spec": str(ts4.env_state.obs.sharding.spec),
               "reward_single": float(m1["reward/total"][-1]), "reward_sharded": float(m4["reward/total"][-1]),
               "episodes_single": float(np.sum(m1["episodes"])), "episodes_sharded": float(np.sum(m4["episodes"]))},
              sys.stdout)


if __name__ == "__main__":
    main()
