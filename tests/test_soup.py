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


# Hand-worked greedy soups: the scores each mean would fly on the selection courses.
_FLOORS = dict(min_random=0.995, min_random_max=0.975)
_ALONE = {(0,): dict(random=0.990, random_max=0.960, lap=3.50), (1,): dict(random=1.000, random_max=0.980, lap=3.60),
          (2,): dict(random=0.999, random_max=0.980, lap=3.45), (3,): dict(random=0.998, random_max=0.970, lap=3.40)}
_MEANS = {(1, 2): dict(random=0.999, random_max=0.979, lap=3.50),       # floors met, shorter lap: kept
          (1, 2, 3): dict(random=0.999, random_max=0.974, lap=3.45),    # under the random_max floor: dropped
          (1, 2, 0): dict(random=0.996, random_max=0.976, lap=3.48)}    # floors met, shorter lap: kept


def _fake_scorer(table, asked):
    def score(indices):
        asked.append(tuple(indices))
        return table[tuple(indices)]
    return score


def test_a_greedy_soup_takes_policies_by_random_max_and_keeps_those_that_shorten_the_lap():
    from bench.soup import greedy_choice
    asked = []
    chosen, best, log = greedy_choice(4, _fake_scorer({**_ALONE, **_MEANS}, asked), **_FLOORS)
    # Order by random_max: 1 and 2 tie at 0.98 (given order), then 3, then 0.
    assert asked == [(0,), (1,), (2,), (3,), (1, 2), (1, 2, 3), (1, 2, 0)]
    assert chosen == [1, 2, 0] and best == _MEANS[(1, 2, 0)]
    assert [row["kept"] for row in log[4:]] == [True, False, True]
    # A first policy under the floors is replaced by the first mean that meets them, lap or not.
    table = {(0,): dict(random=0.990, random_max=0.960, lap=3.40), (1,): dict(random=0.990, random_max=0.950, lap=3.30),
             (0, 1): dict(random=0.996, random_max=0.976, lap=3.50)}
    assert greedy_choice(2, _fake_scorer(table, []), **_FLOORS)[0] == [0, 1]
    # Means that never reach the floors keep the first policy alone.
    table[(0, 1)] = dict(random=0.996, random_max=0.970, lap=3.20)
    assert greedy_choice(2, _fake_scorer(table, []), **_FLOORS)[0] == [0]


def test_the_greedy_cli_writes_the_mean_of_the_chosen_policies_and_its_log(tmp_path, monkeypatch, capsys):
    import bench.soup
    params = [_saved(tmp_path, f"p{i}", 10 + i) for i in range(4)]
    paths = [str(tmp_path / f"p{i}") for i in range(4)]
    seen = {}

    def scorer(loaded, episodes, seed_base):
        seen.update(paths=[row["policy"] for row in loaded.provenance], episodes=episodes, seed_base=seed_base)
        return _fake_scorer({**_ALONE, **_MEANS}, [])
    monkeypatch.setattr(bench.soup, "_selection_scorer", scorer)
    assert main([str(tmp_path / "out"), "--greedy", "--episodes", "50", *paths]) == 0
    assert seen == dict(paths=paths, episodes=50, seed_base=30000)
    _, mean, meta = load_policy(tmp_path / "out")
    assert [r["policy"] for r in meta["soup"]] == [paths[1], paths[2], paths[0]]
    for m, *xs in zip(*map(jax.tree_util.tree_leaves, [mean, params[1], params[2], params[0]])):
        np.testing.assert_allclose(m, sum(np.asarray(x) for x in xs) / 3, rtol=1e-6, atol=1e-7)
    doc = json.loads((tmp_path / "out" / "policy.json").read_text())["greedy"]
    assert (doc["episodes"], doc["seed_base"], doc["min_random_max"]) == (50, 30000, 0.975)
    assert doc["log"][5] == {"policies": [paths[1], paths[2], paths[3]], "scores": _MEANS[(1, 2, 3)], "kept": False}
    assert "kept 3 of 4: random 0.996, random_max 0.976, mean lap 3.480 s" in capsys.readouterr().out


def test_bad_greedy_arguments_are_one_line_naming_the_flag(tmp_path, capsys):
    _saved(tmp_path, "a", 1)
    a = str(tmp_path / "a")
    for argv, message in (([f"{a}=2"], "--greedy weighs the policies it keeps equally"),
                          (["--min-random", "1.5", a], "--min-random 1.5: must be in [0, 1]"),
                          (["--min-random-max", "-0.1", a], "--min-random-max -0.1: must be in [0, 1]"),
                          (["--episodes", "0", a], "--episodes 0: must be in [1, 10000]"),
                          (["--seed-base", "-1", a], "--seed-base -1: must be in [0, ")):
        assert main([str(tmp_path / "o"), "--greedy", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "o").exists()
