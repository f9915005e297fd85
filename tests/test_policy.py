"""train/policy.py: networks from a config, and the policy files save_policy writes and
load_policy reads back (tiny networks: no env is built, nothing is compiled but one apply)."""

from __future__ import annotations

import dataclasses
import json
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icarus_jax.checkpoint import CheckpointError
from icarus_jax.config import PRESETS, config_hash
from icarus_jax.envs.env import ACTION_SIZE
from icarus_jax.envs.observation import OBS_SIZE
from icarus_jax.train.networks import DeterministicPolicy
from icarus_jax.train.policy import POLICY_META, load_policy, networks_for, params_like, save_policy

TINY = dataclasses.replace(PRESETS["smoke"], hidden=(8, 5), init_log_std=-1.0)


def test_networks_for_sizes_the_networks_from_the_env_and_the_config():
    nets, params = networks_for(TINY, jax.random.PRNGKey(3))
    kernels = [params.policy["params"][f"Dense_{i}"]["kernel"].shape for i in range(3)]
    assert kernels == [(OBS_SIZE, 8), (8, 5), (5, ACTION_SIZE)] == [(73, 8), (8, 5), (5, 4)]
    np.testing.assert_array_equal(params.log_std, np.full(ACTION_SIZE, -1.0, np.float32))
    assert nets.value_fn(params, jnp.zeros(OBS_SIZE)).shape == ()
    # The default key is PRNGKey(0), and one key always gives the same parameters.
    _, again = networks_for(TINY)
    _, zero = networks_for(TINY, jax.random.PRNGKey(0))
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(again), jax.tree_util.tree_leaves(zero)))


def test_saved_policy_loads_back_equal_and_flies_as_the_squashed_mean(tmp_path):
    nets, params = networks_for(TINY, jax.random.PRNGKey(5))
    save_policy(tmp_path / "policy", params, TINY, {"iteration": 7})
    policy_fn, loaded, meta = load_policy(tmp_path)  # a run folder resolves to its policy/
    assert meta["iteration"] == 7 and meta["directory"] == str(tmp_path / "policy")
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(loaded)):
        np.testing.assert_array_equal(a, b)
    # Equal networks give equal, equally hashed policies: the harness's compile cache key.
    assert policy_fn == DeterministicPolicy(nets) and hash(policy_fn) == hash(DeterministicPolicy(nets))
    obs = jnp.linspace(-1.0, 1.0, OBS_SIZE)
    np.testing.assert_allclose(policy_fn(loaded, obs), np.tanh(nets.mean(params, obs)), atol=1e-7)
    # The policy's config hashes as the config itself: a run and an evaluation of it agree.
    assert config_hash(meta["config"]) == config_hash(TINY) and len(config_hash(TINY)) == 12


def test_a_policy_is_read_without_computing_or_compiling_anything(tmp_path, caplog):
    # Widths no other test uses: nothing of these networks is compiled in this process yet, so an
    # eager initialization of a template would show here as compiles (it cost a fine-tune's start
    # about 2.7 s on the CPU, three times over: --init is read by the CLI, the check and the state).
    config = dataclasses.replace(TINY, hidden=(7, 3))
    template = params_like(config)
    assert [leaf.shape for leaf in jax.tree_util.tree_leaves(template.policy["params"]["Dense_0"])] == [(7,), (OBS_SIZE, 7)]
    assert template.log_std.shape == (ACTION_SIZE,) and template.log_std.dtype == np.float32
    assert not any(isinstance(leaf, jax.Array) for leaf in jax.tree_util.tree_leaves(template))
    # Values written by hand into that structure, so that saving compiles nothing either.
    params = jax.tree_util.tree_map(
        lambda s: (np.arange(np.prod(s.shape)) / 7.0 - 1.0).astype(s.dtype).reshape(s.shape), template)
    save_policy(tmp_path / "policy", params, config)
    with jax.log_compiles(), caplog.at_level(logging.DEBUG, logger="jax"):
        _, loaded, _ = load_policy(tmp_path)
    assert not [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(loaded)):
        np.testing.assert_array_equal(a, b)
    assert float(loaded.value["params"]["Dense_0"]["kernel"][0, 1]) == np.float32(1 / 7.0 - 1.0)


def test_a_policy_whose_parameters_do_not_match_its_config_is_refused(tmp_path):
    _, params = networks_for(TINY)
    save_policy(tmp_path, params, TINY)
    meta = json.loads((tmp_path / POLICY_META).read_text())
    meta["config"]["hidden"] = [8, 6]
    (tmp_path / POLICY_META).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="parameter shapes do not match|truncated or foreign"):
        load_policy(tmp_path)


def test_init_loads_exactly_the_given_parameters_and_refuses_another_network(tmp_path):
    from icarus_jax.errors import ConfigError
    from icarus_jax.train.policy import initial_params

    _, params = networks_for(TINY, jax.random.PRNGKey(9))
    save_policy(tmp_path / "src" / "policy", params, TINY)
    assert initial_params(TINY) is None  # no init: fresh parameters
    loaded = initial_params(dataclasses.replace(TINY, init=str(tmp_path / "src")))
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(loaded)):
        np.testing.assert_array_equal(a, b)
    # Another width or action mode would give the parameters another meaning: one line, naming both.
    with pytest.raises(ConfigError, match=r"^init='.*src': that policy has hidden=\(8, 5\), this run hidden=\(8, 6\); pass --hidden 8,5"):
        initial_params(dataclasses.replace(TINY, hidden=(8, 6), init=str(tmp_path / "src")))
    with pytest.raises(ConfigError, match=r"action_mode='ctbr', this run action_mode='motors'"):
        initial_params(dataclasses.replace(TINY, action_mode="motors", init=str(tmp_path / "src")))
    with pytest.raises(ConfigError, match=r"^init='.*nowhere': .*no such file or directory"):
        initial_params(dataclasses.replace(TINY, init=str(tmp_path / "nowhere")))
    # The shipped policy by name.
    shipped = initial_params(dataclasses.replace(PRESETS["default"], init="pretrained"))
    assert shipped.policy["params"]["Dense_0"]["kernel"].shape == (OBS_SIZE, 256)


def test_a_run_started_from_a_policy_takes_its_network_unless_the_user_sets_one(tmp_path):
    from icarus_jax.errors import ConfigError
    from icarus_jax.train.cli import build_parser, config_from_args
    from icarus_jax.train.policy import init_hidden

    _, params = networks_for(TINY, jax.random.PRNGKey(2))
    save_policy(tmp_path / "src" / "policy", params, TINY)
    src = str(tmp_path / "src")
    assert init_hidden(src) == (8, 5) and init_hidden("pretrained") == (256, 256)

    def config(*flags):
        return config_from_args(build_parser().parse_args(list(flags)), "cpu")

    # The CPU form of the default preset has its own widths; a policy's own win over them.
    assert config().hidden == (128, 128)
    assert config("--init", src).hidden == (8, 5)
    assert config("--init", "pretrained").hidden == (256, 256)
    assert config("--preset", "smoke", "--init", src).hidden == (8, 5)
    # A width the user sets is theirs: it must match the policy's, or the command is refused.
    assert config("--init", src, "--hidden", "8,5").hidden == (8, 5)
    with pytest.raises(ConfigError, match=r"that policy has hidden=\(8, 5\), this run hidden=\(8, 6\)"):
        config("--init", src, "--hidden", "8,6")
    with pytest.raises(ConfigError, match=r"^init='.*nowhere': .*no such file or directory"):
        config("--init", str(tmp_path / "nowhere"))
