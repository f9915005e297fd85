"""The block draw (`envs/draws.py`): what it hands back, and that a course or an episode start
hashes its key once, not once per number (each hash is compiled separately)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icarus_jax.envs.course import build_gates
from icarus_jax.envs.draws import course_numbers, uniform_block, uniform_int, unit
from icarus_jax.envs.stages import DEFAULT_STAGES, stack_stages

_RANDOM = ("random_bits", "random_split", "random_fold_in", "threefry2x32")


def _random_ops(fn, *args) -> dict[str, int]:
    """How many of each random primitive `fn`'s jaxpr holds, sub-jaxprs included."""
    counts = dict.fromkeys(_RANDOM, 0)

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name in counts:
                counts[eqn.primitive.name] += 1
            for p in eqn.params.values():
                for sub in (p if isinstance(p, (tuple, list)) else (p,)):
                    inner = getattr(sub, "jaxpr", sub)
                    if hasattr(inner, "eqns"):
                        walk(inner)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return counts


def test_the_block_is_the_librarys_own_draw_cut_by_name():
    key = jax.random.PRNGKey(7)
    u = uniform_block(key, {"a": (2, 3), "b": (), "c": (4,)})
    assert {k: v.shape for k, v in u.items()} == {"a": (2, 3), "b": (), "c": (4,)}
    flat = np.asarray(jax.random.uniform(key, (11,), minval=-1.0, maxval=1.0))
    np.testing.assert_array_equal(np.asarray(u["a"]).ravel(), flat[:6])
    np.testing.assert_array_equal(np.asarray(u["b"]), flat[6])
    np.testing.assert_array_equal(np.asarray(u["c"]), flat[7:])
    # a name appended later leaves the numbers of the names before it as they were
    more = uniform_block(key, {"a": (2, 3), "b": (), "c": (4,), "d": (5,)})
    for k in u:
        np.testing.assert_array_equal(np.asarray(more[k]), np.asarray(u[k]))


def test_numbers_fill_the_interval_and_unit_maps_it_to_zero_one():
    u = np.asarray(uniform_block(jax.random.PRNGKey(0), {"x": (20_000,)})["x"])
    assert u.min() >= -1.0 and u.max() < 1.0
    assert abs(u.mean()) < 0.02 and abs(u.var() - 1 / 3) < 0.01  # uniform on [-1, 1): var 1/3
    np.testing.assert_allclose(np.asarray(unit(jnp.array([-1.0, 0.0, 0.5]))), [0.0, 0.5, 0.75])
    z = np.asarray(unit(jnp.asarray(u)))
    assert z.min() >= 0.0 and z.max() < 1.0


def test_uniform_int_maps_the_interval_onto_lo_to_hi_minus_one():
    # unit(u) = 0, 1/4, 1/2, 3/4 and just below 1 over 4 integers from 2: 2, 3, 4, 5 and 5.
    u = jnp.array([-1.0, -0.5, 0.0, 0.5, np.nextafter(np.float32(1.0), np.float32(0.0))])
    np.testing.assert_array_equal(np.asarray(uniform_int(u, 2, 6)), [2, 3, 4, 5, 5])
    # An empty range gives lo; the bounds may be arrays (one per number).
    np.testing.assert_array_equal(np.asarray(uniform_int(jnp.array([0.9, -0.9]), 3, 3)), [3, 3])
    np.testing.assert_array_equal(np.asarray(uniform_int(jnp.array([0.9, 0.9]), 1, jnp.array([2, 11]))), [1, 10])
    # Uniform: each of 7 values about 1/7 of 70,000 draws.
    counts = np.bincount(np.asarray(uniform_int(uniform_block(jax.random.PRNGKey(1), {"x": (70_000,)})["x"], 0, 7)))
    assert len(counts) == 7 and np.all(np.abs(counts - 10_000) < 5 * np.sqrt(10_000))


def test_a_course_hashes_its_key_once():
    table = stack_stages(DEFAULT_STAGES)
    ops = _random_ops(lambda k: build_gates(table.at(2), k), jax.random.PRNGKey(0))
    assert ops["random_bits"] == 1 and ops["random_split"] == 0 and ops["random_fold_in"] == 0, ops


def test_an_episode_start_hashes_its_key_three_times(env):
    # one split (course, the start's numbers, the episode's own key), the course's draw, the start's
    ops = _random_ops(lambda k: env.start(k, 2, 0.0, 3, 1.0), jax.random.PRNGKey(0))
    assert ops["random_split"] == 1 and ops["random_bits"] == 2 and ops["random_fold_in"] == 0, ops


def test_the_benchmarks_episodes_are_harness_1_0s_number_for_number():
    # What the harness drew before training's draws became blocks (commit 2353f9d, CPU): the
    # 10th gate, start and wind of the first held-out random course, Track Alpha's first episode,
    # and a start before gate 3. A change here moves every stored benchmark result.
    from icarus_jax.eval.harness import make_eval_env

    def start(course, seed, gate=0):
        env = make_eval_env(course)
        return jax.jit(lambda k: env.start(k, 0, 0.0, gate, 1.0))(jax.random.PRNGKey(seed))

    close = dict(rtol=1e-6, atol=1e-6)
    r = start("random", 10_000)
    np.testing.assert_allclose(r.race.course.pos[9], [19.098942, -38.950367, 2.4642498], **close)
    np.testing.assert_allclose(r.race.course.start_pos, [-0.0603235, -0.00923185, 2.5867455], **close)
    np.testing.assert_allclose(r.race.course.start_yaw, -0.48791888, **close)
    np.testing.assert_allclose(r.race.wind_mean, [0.94885546, 0.8270008, 0.0], **close)
    np.testing.assert_allclose([r.race.dyn.mass, r.race.dyn.thrust, r.race.dyn.drag],
                               [0.93498915, 0.9201335, 0.96841836], **close)
    a = start("track_alpha", 42)
    np.testing.assert_allclose(a.race.course.start_pos, [7.6400585, -2.2902384, 2.589343], **close)
    np.testing.assert_allclose(a.race.course.start_yaw, 1.2679894, **close)
    np.testing.assert_allclose(a.race.wind_mean, [0.06533328, 0.46247646, 0.0], **close)
    # ... and, independently of any stored value, all 100 benchmark episodes' starts are where
    # the harness says: within 0.2 m per axis of the circle point half a gate gap before gate 1
    # (radius 8 m at 2.5 m, at -18 deg), heading along the circle there (72 deg) within 5 deg,
    # and a horizontal mean wind of at most 0.7 m/s.
    env = make_eval_env("track_alpha")
    s = jax.jit(jax.vmap(lambda k: env.start(k, 0, 0.0, 0, 1.0)))(jax.vmap(jax.random.PRNGKey)(jnp.arange(42, 142)))
    point = np.array([8 * np.cos(-np.pi / 10), 8 * np.sin(-np.pi / 10), 2.5])
    assert np.abs(np.asarray(s.race.course.start_pos) - point).max() <= 0.2 + 1e-5
    assert np.abs(np.asarray(s.race.course.start_yaw) - np.radians(72)).max() <= np.radians(5) + 1e-5
    wind = np.asarray(s.race.wind_mean)
    assert np.linalg.norm(wind, axis=1).max() <= 0.7 + 1e-6 and np.all(wind[:, 2] == 0.0)
    g = start("random", 10_001, gate=3)
    np.testing.assert_allclose(g.qpos[:3], [15.577392, 3.9703016, 2.456191], **close)
    np.testing.assert_allclose(g.qvel[:3], [0.9605019, 1.7658677, -0.02675341], **close)


def test_an_unknown_way_of_drawing_is_refused_by_name():
    from icarus_jax.envs.env import RacingEnv

    with pytest.raises(ValueError, match=r"draws='blocks': must be one of \('block', 'harness_1_0'\)"):
        RacingEnv(draws="blocks")


def test_training_and_the_harness_draw_the_same_distributions():
    # Training's blocks and the harness's number-by-number calls are two ways to draw the same
    # quantities: over 2,048 starts of the generalist stage (turns both ways, flips, climbs,
    # spacing noise, wind, dynamics), from the course start and from before gate 3, every
    # feature's mean agrees within 5 standard errors and its spread within 10%.
    from icarus_jax.envs.env import RacingEnv
    from icarus_jax.envs.stages import GENERALIST_STAGES

    stage = len(GENERALIST_STAGES) - 1
    keys = jax.random.split(jax.random.PRNGKey(11), 2048)

    def features(draws):
        env = RacingEnv(stages=GENERALIST_STAGES, draws=draws)

        def one(key):
            s, along = env.start(key, stage, 0.0, 0, 1.0), env.start(key, stage, 0.0, 3, 1.0)
            c, race = s.race.course, s.race
            u = course_numbers(key, env.table.at(stage), env.max_gates, draws)
            flip_gate = jax.nn.one_hot(u["flip_at"], env.max_gates)  # where the mean turn reverses
            return jnp.concatenate([
                flip_gate, u["flipped"][None].astype(jnp.float32),
                c.pos.reshape(-1), c.yaw, c.size, c.start_pos, c.start_yaw[None], race.wind_mean[:2],
                jnp.linalg.norm(race.wind_mean)[None], jnp.stack([race.dyn.mass, race.dyn.thrust, race.dyn.drag]),
                along.qpos[:3] - along.race.course.pos[2], along.qvel[:3], along.qpos[3:7]])
        return np.asarray(jax.jit(jax.vmap(one))(keys))

    block, harness = features("block"), features("harness_1_0")
    n = len(keys)
    se = np.sqrt((block.var(0) + harness.var(0)) / n)
    np.testing.assert_array_less(np.abs(block.mean(0) - harness.mean(0)), 5 * se + 1e-5)
    np.testing.assert_array_less(np.abs(block.std(0) - harness.std(0)), 0.1 * harness.std(0) + 1e-5)
    assert not np.allclose(block, harness)  # the same distributions, not the same numbers
