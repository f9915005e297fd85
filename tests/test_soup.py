"""bench/soup.py: the weighted mean of policies, written as a policy folder (tiny networks; nothing
is compiled)."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from bench.soup import main, parse_ingredient, soup
from icarus_jax.config import PRESETS
from icarus_jax.errors import CliError
from icarus_jax.runfiles import file_digest
from icarus_jax.train.policy import load_policy, networks_for, save_policy

TINY = dataclasses.replace(PRESETS["smoke"], hidden=(6, 4))


def _saved(tmp_path, name, seed, config=TINY):
    _, params = networks_for(config, jax.random.PRNGKey(seed))
    save_policy(tmp_path / name, params, config)
    return params


def test_the_soup_is_the_weighted_mean_of_every_parameter(tmp_path):
    a, b = _saved(tmp_path, "a", 1), _saved(tmp_path, "b", 2)
    mean, config, provenance = soup([(str(tmp_path / "a"), 1.0), (str(tmp_path / "b"), 3.0)])
    assert config == TINY
    for x, y, m in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), jax.tree_util.tree_leaves(mean)):
        np.testing.assert_allclose(m, 0.25 * np.asarray(x) + 0.75 * np.asarray(y), rtol=1e-6, atol=1e-7)
    assert [round(r["weight"], 6) for r in provenance] == [0.25, 0.75]
    assert provenance[1]["params_sha256"] == file_digest(tmp_path / "b" / "policy.msgpack")[1]
    # One ingredient is itself, bit for bit.
    alone, _, _ = soup([(str(tmp_path / "a"), 5.0)])
    for x, m in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(alone)):
        np.testing.assert_array_equal(m, x)


def test_the_cli_writes_a_policy_that_loads_and_records_its_ingredients(tmp_path, capsys):
    _saved(tmp_path, "a", 1), _saved(tmp_path, "b", 2)
    assert main([str(tmp_path / "out"), str(tmp_path / "a"), f"{tmp_path / 'b'}=3"]) == 0
    _, params, meta = load_policy(tmp_path / "out")
    assert [r["policy"] for r in meta["soup"]] == [str(tmp_path / "a"), str(tmp_path / "b")]
    assert json.loads((tmp_path / "out" / "policy.json").read_text())["config"]["hidden"] == [6, 4]
    assert "wrote" in capsys.readouterr().out
    # A folder that holds something is not overwritten.
    assert main([str(tmp_path / "out"), str(tmp_path / "a")]) == 2
    assert "exists and is not empty" in capsys.readouterr().err


def test_policies_of_other_networks_and_bad_weights_are_refused_in_one_line(tmp_path, capsys):
    _saved(tmp_path, "a", 1)
    _saved(tmp_path, "wide", 2, dataclasses.replace(TINY, hidden=(6, 5)))
    with pytest.raises(CliError, match=r"wide: hidden=\(6, 5\), but .*a has hidden=\(6, 4\): a soup needs one network"):
        soup([(str(tmp_path / "a"), 1.0), (str(tmp_path / "wide"), 1.0)])
    for bad in ("x=0", "x=-1", "x=abc"):
        with pytest.raises(CliError, match="the weight after '=' must be a number > 0"):
            parse_ingredient(bad)
    assert parse_ingredient("runs/a/best") == ("runs/a/best", 1.0)
    assert parse_ingredient("runs/a/best=2.5") == ("runs/a/best", 2.5)
    assert main([str(tmp_path / "o2"), str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing" in err[0] and "no such file or directory" in err[0]
