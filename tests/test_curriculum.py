"""The curriculum as state: the jitted window and promotion logic against a plain-Python
reference, promotion rules, and the speed scheduler's numbers from the seed."""

from __future__ import annotations

import collections
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icarus_jax.envs.curriculum import (
    difficulty, init_curriculum, scheduled_params, scheduler_progress, success_rate, update_curriculum)
from icarus_jax.envs.drone import MAX_RACE_GATES
from icarus_jax.envs.stages import DEFAULT_STAGES, RAMP_FIELDS, StageConfig, stack_stages, table_field

# The seed: "at 40% success in stage 1, lerp(250, 150, 0.43)": 0.43 = (0.4 - r0) / (0.8 - r0)
# puts the scheduler's zero at a success rate r0 of about 0.1.
R0 = 0.1

# Small windows, so that one step can finish more envs than a window holds.
STAGES = (
    StageConfig(n_gates=3, promotion_window=5, promotion_threshold=0.6),
    StageConfig(n_gates=5, promotion_window=7, promotion_threshold=0.8),
    StageConfig(n_gates=10, promotion_window=4, promotion_threshold=0.7),
)
WINDOWS = [s.promotion_window for s in STAGES]
THRESHOLDS = [s.promotion_threshold for s in STAGES]


class ReferenceCurriculum:
    """The rules in plain Python: a deque of the current stage's last `window` outcomes."""

    def __init__(self, stage: int = 0, filter_stale: bool = False):
        self.stage, self.filter_stale = stage, filter_stale
        self.window = collections.deque(maxlen=WINDOWS[stage])
        self.promotions = self.episodes = self.successes = 0
        self.progress = 0.0

    def rate(self) -> float:
        return sum(self.window) / len(self.window) if self.window else 0.0

    def update(self, done, success, episode_stage=None):
        for i, (d, s) in enumerate(zip(done, success)):
            if not d:
                continue
            self.episodes += 1
            self.successes += int(s)
            if self.filter_stale and episode_stage[i] != self.stage:
                continue  # drawn for an earlier stage: not this stage's outcome
            self.window.append(1.0 if s else 0.0)
        full = len(self.window) == WINDOWS[self.stage]
        threshold = THRESHOLDS[self.stage]
        if full and self.rate() >= threshold - 1e-6 and self.stage < len(STAGES) - 1:
            self.stage += 1
            self.promotions += 1
            self.window = collections.deque(maxlen=WINDOWS[self.stage])
            self.progress = 0.0
        else:
            self.progress = min(max((self.rate() - R0) / (threshold - R0), 0.0), 1.0)


@pytest.fixture(scope="module")
def table():
    return stack_stages(STAGES)


@pytest.fixture(scope="module")
def run_stream(table):
    """Jitted: a stream of (done, success, episode_stage) steps (T, B) through update_curriculum,
    recording stage, window rate, scheduler progress and counters after every step."""

    def run(done, success, episode_stage, filter_stale):
        def body(state, x):
            d, s, e = x
            state = update_curriculum(state, table, d, s, e if filter_stale else None)
            out = (state.stage, success_rate(state, table), state.speed_progress, state.promotions,
                   state.episodes_total, state.successes_total)
            return state, out
        return jax.lax.scan(body, init_curriculum(table), (done, success, episode_stage))[1]

    return jax.jit(run, static_argnums=3)


def _random_stream(seed: int, n_steps: int = 300, n_envs: int = 12):
    rng = np.random.default_rng(seed)
    # Finishing probability changes along the stream: quiet steps, busy ones, and steps where
    # every env finishes at once (12 > any window).
    p_done = rng.choice([0.0, 0.1, 0.3, 1.0], size=(n_steps, 1), p=[0.2, 0.4, 0.25, 0.15])
    done = rng.random((n_steps, n_envs)) < p_done
    p_success = rng.uniform(0.5, 1.0)
    success = rng.random((n_steps, n_envs)) < p_success  # also set for envs that did not finish
    episode_stage = rng.integers(0, 3, (n_steps, n_envs))
    return done, success, episode_stage


@pytest.mark.parametrize("filter_stale", [False, True])
def test_jitted_window_matches_python_reference(run_stream, filter_stale):
    promotions_seen = 0
    for seed in range(6):
        done, success, episode_stage = _random_stream(seed)
        if filter_stale:
            # Make most finished episodes belong to the stage the reference is in, so the stream
            # still promotes; the rest are stale.
            episode_stage = np.where(np.random.default_rng(seed + 100).random(done.shape) < 0.8, -1,
                                     episode_stage)
        ref = ReferenceCurriculum(filter_stale=filter_stale)
        expected = []
        for d, s, e in zip(done, success, episode_stage):
            e = np.where(e == -1, ref.stage, e)
            ref.update(d, s, e)
            expected.append((ref.stage, ref.rate(), ref.progress, ref.promotions, ref.episodes,
                             ref.successes, e))
        # The jitted run gets the same stage labels the reference saw.
        labels = np.stack([x[6] for x in expected])
        got = [np.asarray(x) for x in run_stream(jnp.asarray(done), jnp.asarray(success),
                                                 jnp.asarray(labels), filter_stale)]
        for t, want in enumerate(expected):
            assert int(got[0][t]) == want[0], (seed, t)
            assert float(got[1][t]) == pytest.approx(want[1], abs=1e-6), (seed, t)
            assert float(got[2][t]) == pytest.approx(want[2], abs=1e-5), (seed, t)
            assert (int(got[3][t]), int(got[4][t]), int(got[5][t])) == want[3:6], (seed, t)
        promotions_seen += expected[-1][3]
    assert promotions_seen >= 6  # the streams do exercise promotion, not just the window


def _step(state, table, outcomes):
    outcomes = np.asarray(outcomes, bool)
    return update_curriculum(state, table, jnp.ones(len(outcomes), bool), jnp.asarray(outcomes))


def test_promotion_only_when_window_is_full(table):
    state = init_curriculum(table)
    for i in range(4):  # 4 successes in a 5-slot window: rate 1.0 but not full
        state = _step(state, table, [True])
        assert int(state.stage) == 0, i
        assert float(success_rate(state, table)) == 1.0
    state = _step(state, table, [True])
    assert int(state.stage) == 1 and int(state.promotions) == 1
    # The window and the speed scheduler start over in the new stage.
    assert float(success_rate(state, table)) == 0.0
    assert int(state.window_count) == 0 and int(state.episodes_in_stage) == 0
    assert float(state.speed_progress) == 0.0
    assert int(state.episodes_total) == 5


def test_promotion_at_the_threshold_not_below(table):
    # Stage 0: window 5, threshold 0.6 -> 3 of 5 promotes, 2 of 5 does not.
    below = _step(init_curriculum(table), table, [True, True, False, False, False])
    assert int(below.stage) == 0
    at = _step(init_curriculum(table), table, [True, False, True, False, True])
    assert int(at.stage) == 1
    # Only the last `window` of many finishers count: 3 failures then 5 successes in one step.
    many = _step(init_curriculum(table), table, [False] * 3 + [True] * 5)
    assert int(many.stage) == 1 and int(many.episodes_total) == 8


def test_no_promotion_past_the_last_stage(table):
    state = init_curriculum(table, start_stage=2)
    for _ in range(5):
        state = _step(state, table, [True] * 6)
    assert int(state.stage) == 2 and int(state.promotions) == 0
    assert float(success_rate(state, table)) == 1.0
    assert float(state.speed_progress) == 1.0  # the scheduler tops out at the target values


def test_stale_outcomes_do_not_fill_the_new_stage_window(table):
    # Promote to stage 1, then 7 stage-0 episodes finish: they must not count for stage 1.
    state = _step(init_curriculum(table), table, [True] * 5)
    assert int(state.stage) == 1
    stale = update_curriculum(state, table, jnp.ones(7, bool), jnp.ones(7, bool),
                              episode_stage=jnp.zeros(7, jnp.int32))
    assert int(stale.stage) == 1 and int(stale.window_count) == 0
    assert int(stale.episodes_total) == 12  # still counted as episodes
    fresh = update_curriculum(state, table, jnp.ones(7, bool), jnp.ones(7, bool),
                              episode_stage=jnp.ones(7, jnp.int32))
    assert int(fresh.stage) == 2


def test_default_stages_promotion_rules_are_the_seeds():
    assert [s.n_gates for s in DEFAULT_STAGES] == [3, 5, 10]
    assert [s.promotion_threshold for s in DEFAULT_STAGES] == [0.8, 0.8, 0.7]
    assert [s.promotion_window for s in DEFAULT_STAGES] == [100, 100, 100]


def test_speed_scheduler_seed_example_at_40_percent_in_stage_1():
    table = stack_stages(DEFAULT_STAGES)
    stage = jnp.int32(1)
    progress = scheduler_progress(jnp.float32(0.4), table.promotion_threshold[stage])
    assert float(progress) == pytest.approx(0.43, abs=0.005)
    p = scheduled_params(table, stage, progress)
    assert float(p.gate_time_budget) == pytest.approx(207.0, abs=1.0)  # lerp(250, 150, 0.43)
    assert float(p.w_vel_align) == pytest.approx(0.53, abs=0.005)  # lerp(0.4, 0.7, 0.43)
    # Entry values at progress 0, targets at 1.
    entry, target = scheduled_params(table, stage, 0.0), scheduled_params(table, stage, 1.0)
    assert float(entry.gate_time_budget) == 250.0 and float(target.gate_time_budget) == 150.0
    assert float(entry.w_vel_align) == pytest.approx(0.4) and float(target.w_vel_align) == pytest.approx(0.7)
    # The speed terms reach the seed's SPEED_STAGE_CONFIGS for stage 1 at the target.
    assert float(target.w_forward_speed) == pytest.approx(0.5)
    assert float(target.target_speed) == pytest.approx(7.5)
    assert float(target.w_lateral_drift) == pytest.approx(0.3)
    assert float(target.min_forward_speed) == pytest.approx(0.8)


def test_speed_scheduler_follows_the_window_and_resets_on_promotion():
    table = stack_stages(DEFAULT_STAGES)
    state = init_curriculum(table, start_stage=1)
    outcomes = np.zeros(100, bool)
    outcomes[np.random.default_rng(0).permutation(100)[:40]] = True  # 40% over a full window
    state = _step(state, table, outcomes)
    assert int(state.stage) == 1
    p = scheduled_params(table, state.stage, state.speed_progress)
    assert float(p.gate_time_budget) == pytest.approx(207.0, abs=1.0)
    assert float(p.w_vel_align) == pytest.approx(0.53, abs=0.005)
    # 80 successes in the next 100: promoted to stage 2, scheduler back at stage 2's entry values.
    state = _step(state, table, np.arange(100) < 80)
    assert int(state.stage) == 2 and float(state.speed_progress) == 0.0
    p = scheduled_params(table, state.stage, state.speed_progress)
    s2 = DEFAULT_STAGES[2]
    assert float(p.gate_time_budget) == pytest.approx(s2.gate_time_budget_entry)
    assert float(p.w_vel_align) == pytest.approx(s2.w_vel_align_entry)


def test_stage_configs_validate_their_fields():
    with pytest.raises(ValueError, match="n_gates"):
        stack_stages((dataclasses.replace(DEFAULT_STAGES[0], n_gates=MAX_RACE_GATES + 1),))
    with pytest.raises(ValueError, match="promotion_threshold"):
        stack_stages((dataclasses.replace(DEFAULT_STAGES[0], promotion_threshold=1.5),))


# -- the batch-independent rule: one test per iteration over a widened window, and demotion ------
class ReferenceIterationCurriculum:
    """The iteration rule in plain Python: the current stage's outcomes in time order into a deque
    of max(stage window, min_window); promotion or demotion tested once per iteration."""

    def __init__(self, min_window: int, demotion_threshold: float, patience: float):
        self.min_window, self.demotion_threshold, self.patience = min_window, demotion_threshold, patience
        self.stage = self.promotions = self.demotions = self.in_stage = 0
        self.window = collections.deque(maxlen=self.size())

    def size(self) -> int:
        return max(WINDOWS[self.stage], self.min_window)

    def rate(self) -> float:
        return sum(self.window) / len(self.window) if self.window else 0.0

    def iteration(self, done, success, episode_stage):  # (T, B) arrays, time-major
        for t in range(done.shape[0]):
            for b in range(done.shape[1]):
                if done[t, b] and episode_stage[t, b] == self.stage:
                    self.window.append(1.0 if success[t, b] else 0.0)
                    self.in_stage += 1
        w = self.size()
        full = len(self.window) == w
        if full and self.rate() >= THRESHOLDS[self.stage] - 1e-6 and self.stage < len(STAGES) - 1:
            self.stage, self.promotions = self.stage + 1, self.promotions + 1
        elif (self.stage > 0 and self.in_stage >= max(int(np.ceil(self.patience * w)), w)
              and self.rate() < self.demotion_threshold):
            self.stage, self.demotions = self.stage - 1, self.demotions + 1
        else:
            return
        self.window, self.in_stage = collections.deque(maxlen=self.size()), 0


def test_iteration_rule_matches_the_reference():
    from icarus_jax.envs.curriculum import widen_windows

    min_window, demotion_threshold, patience = 9, 0.35, 1.5
    table = widen_windows(stack_stages(STAGES), min_window)
    assert [int(w) for w in table.promotion_window] == [9, 9, 9]  # max(5, 9), max(7, 9), max(4, 9)

    @jax.jit
    def run(done, success, episode_stage):  # (I, T, B): one curriculum update per iteration
        def body(state, x):
            d, s, e = (a.reshape(-1) for a in x)
            state = update_curriculum(state, table, d, s, e, demotion_threshold=demotion_threshold,
                                      demotion_patience=patience)
            return state, (state.stage, state.promotions, state.demotions, success_rate(state, table))
        return jax.lax.scan(body, init_curriculum(table), (done, success, episode_stage))[1]

    rng = np.random.default_rng(3)
    n_it, T, B = 120, 4, 6
    done = rng.random((n_it, T, B)) < 0.3
    # Success probability switches between phases of mastery and of collapse, so the stream both
    # promotes and demotes; 10% of episodes carry another stage's label (mixed in or stale).
    p_success = np.repeat(rng.choice([0.05, 0.95], size=n_it // 10), 10)[:, None, None]
    success = rng.random((n_it, T, B)) < p_success
    ref = ReferenceIterationCurriculum(min_window, demotion_threshold, patience)
    labels, expected = np.zeros((n_it, T, B), np.int32), []
    for i in range(n_it):
        other = rng.random((T, B)) < 0.1
        labels[i] = np.where(other, (ref.stage + 1) % 3, ref.stage)
        ref.iteration(done[i], success[i], labels[i])
        expected.append((ref.stage, ref.promotions, ref.demotions, ref.rate()))
    got = [np.asarray(x) for x in run(jnp.asarray(done), jnp.asarray(success), jnp.asarray(labels))]
    for i, want in enumerate(expected):
        assert (int(got[0][i]), int(got[1][i]), int(got[2][i])) == want[:3], i
        assert float(got[3][i]) == pytest.approx(want[3], abs=1e-6), i
    assert expected[-1][1] >= 3 and expected[-1][2] >= 2  # both rules were exercised


def test_demotion_counted_by_hand(table):
    # Stage 1: window 7, threshold 0.8. Demotion below 0.3 once 2 windows (14) of its own
    # episodes are in: 7 failures are not enough, 14 are; a rate of 3/7 = 0.43 never demotes.
    kw = dict(demotion_threshold=0.3, demotion_patience=2.0)
    start = init_curriculum(table, start_stage=1)
    ones = jnp.ones(7, bool)
    state = update_curriculum(start, table, ones, jnp.zeros(7, bool), **kw)
    assert int(state.stage) == 1 and int(state.episodes_in_stage) == 7
    state = update_curriculum(state, table, ones, jnp.zeros(7, bool), **kw)
    assert int(state.stage) == 0 and int(state.demotions) == 1 and int(state.promotions) == 0
    assert int(state.window_count) == 0 and int(state.episodes_in_stage) == 0
    assert float(state.speed_progress) == 0.0  # the scheduler starts stage 0 at its entry values
    three = jnp.asarray([True, False, True, False, True, False, False])
    state = start
    for _ in range(5):
        state = update_curriculum(state, table, ones, three, **kw)
    assert int(state.stage) == 1 and int(state.demotions) == 0
    # 2 of 7 (0.29) is below: demoted once 14 episodes are in.
    two = jnp.asarray([True, False, True, False, False, False, False])
    state = update_curriculum(update_curriculum(start, table, ones, two, **kw), table, ones, two, **kw)
    assert int(state.stage) == 0 and int(state.demotions) == 1
    # Stage 0 never demotes; threshold 0 (the default) never demotes.
    zero = update_curriculum(init_curriculum(table), table, jnp.ones(20, bool), jnp.zeros(20, bool), **kw)
    assert int(zero.stage) == 0 and int(zero.demotions) == 0
    off = start
    for _ in range(4):
        off = update_curriculum(off, table, ones, jnp.zeros(7, bool))
    assert int(off.stage) == 1


def test_mixed_in_episodes_never_fill_the_window(table):
    # At stage 2, 5 episodes of stages 0 and 1 (mixed in) succeed and 4 of stage 2 fail: only the
    # 4 count (window 4, threshold 0.7: no promotion past the last stage; rate 0).
    state = init_curriculum(table, start_stage=2)
    stages = jnp.asarray([0, 1, 2, 0, 2, 1, 2, 0, 2])
    success = stages < 2
    state = update_curriculum(state, table, jnp.ones(9, bool), success, episode_stage=stages)
    assert int(state.window_count) == 4 and float(success_rate(state, table)) == 0.0
    assert int(state.episodes_total) == 9 and int(state.successes_total) == 5


def test_iteration_rule_does_not_promote_a_70_percent_stage_by_chance():
    # 2048 envs finish ~41 episodes a step: the seed's rule (window 100, tested every step) sees a
    # fresh 100-episode window every 2-3 steps and passes 0.8 by chance (P ~ 0.017 each); a window
    # of the batch's size (2048 outcomes), tested once an iteration, has P ~ 1e-25.
    # bench/promotion_rule.py's synthetic stream (stage 0's threshold 0.8 and window 100, true
    # success 0.7, episodes ending with probability 1/50 a step) through the real update_curriculum.
    from bench.promotion_rule import premature_promotions

    step = premature_promotions("step", 2048, 16, success=0.7, episode_steps=50, seed=0)
    iteration = premature_promotions("iteration", 2048, 16, success=0.7, episode_steps=50, seed=0)
    assert step >= 2, step
    assert iteration == 0


def test_stage_mix_draws_earlier_stages_for_a_fraction_of_the_pool(env):
    from icarus_jax.envs.wrappers import AutoResetWrapper

    n = 400
    mixed_draw = jax.jit(AutoResetWrapper(env, n, stage_mix=0.25)._draw)
    plain_draw = jax.jit(AutoResetWrapper(env, n)._draw)
    key = jax.random.PRNGKey(11)
    gates = np.asarray([s.n_gates for s in DEFAULT_STAGES])
    for stage in (0, 2):
        pool, plain = mixed_draw(key, stage, 0.5), plain_draw(key, stage, 0.5)
        drawn = np.asarray(pool.starts.race.episode_stage)
        assert int(pool.stage) == stage
        # Each start's course is the one of the stage it is labelled with.
        np.testing.assert_array_equal(np.asarray(pool.starts.race.course.n_gates), gates[drawn])
        if stage == 0:  # nothing earlier to mix in
            assert (drawn == 0).all()
        else:  # 25% +- 4 sd of a binomial(400) from stages 0 and 1, about half each
            earlier = drawn < stage
            assert abs(earlier.mean() - 0.25) < 4 * np.sqrt(0.25 * 0.75 / n), earlier.mean()
            assert 0.3 < np.mean(drawn[earlier] == 0) < 0.7
        # The other starts are those of a pool without mixing (the same keys; float32 rounding
        # apart, as the stage becomes a per-start array).
        keep = drawn == stage
        np.testing.assert_allclose(np.asarray(pool.starts.race.course.pos)[keep],
                                   np.asarray(plain.starts.race.course.pos)[keep], atol=1e-5)
        np.testing.assert_allclose(np.asarray(pool.starts.obs)[keep], np.asarray(plain.starts.obs)[keep], atol=1e-6)


# -- the stage table: one column per StageConfig field ------------------------------------------


def test_stage_table_stacks_every_field_in_its_table_unit():
    from icarus_jax.envs.stages import table_field
    stages = (StageConfig(layout="slalom", lateral_m=1.5, yaw_noise_deg=90.0, heading_noise_deg=180.0),
              StageConfig(n_gates=10, layout="random", max_turn_deg=40.0, promotion_window=7))
    table = stack_stages(stages)
    columns = {f.name for f in dataclasses.fields(table)}
    assert columns == {table_field(f.name) for f in dataclasses.fields(StageConfig)}
    # Angles the table holds are radians under a _rad name; degrees stay only for max_turn_deg.
    assert {"yaw_noise_rad", "heading_noise_rad", "max_turn_deg"} <= columns
    assert not {"yaw_noise_deg", "heading_noise_deg", "lateral"} & columns
    np.testing.assert_allclose(table.yaw_noise_rad, [np.pi / 2, np.radians(10.0)], rtol=1e-7)
    np.testing.assert_allclose(table.heading_noise_rad, [np.pi, 0.0], rtol=1e-7)
    assert table.layout.tolist() == [1, 2]  # Layout.SLALOM, Layout.RANDOM
    assert table.lateral_m.tolist() == [1.5, 0.0] and table.max_turn_deg.tolist() == [0.0, 40.0]
    assert table.n_gates.tolist() == [3, 10] and table.promotion_window.tolist() == [100, 7]
    ints = {"n_gates", "layout", "promotion_window"}
    for name in columns:
        assert getattr(table, name).dtype == (jnp.int32 if name in ints else jnp.float32), name
    assert table.at(1).max_turn_deg == 40.0 and table.n_stages == 2


def test_a_negative_start_stage_counts_from_the_last_stage():
    from icarus_jax.config import PRESETS
    from icarus_jax.envs.curriculum import start_stage_index
    from icarus_jax.errors import ConfigError
    from icarus_jax.train.loop import validated
    assert [start_stage_index(s, 4) for s in (-1, -4, 0, 3)] == [3, 0, 0, 3]
    for bad in (4, -5):
        with pytest.raises(ValueError, match=rf"^start_stage={bad}: must be in \[-4, 3\]$"):
            start_stage_index(bad, 4)
    # With --track the last stage is the track's: the seed's three stages, then index 3.
    smoke = dataclasses.replace(PRESETS["smoke"], track="figure8")
    assert validated(dataclasses.replace(smoke, start_stage=-1)).start_stage == -1
    with pytest.raises(ConfigError, match=r"^start_stage=-5: must be in \[-4, 3\] \(the stages of stages='default' and the track's; -1 is the last\)$"):
        validated(dataclasses.replace(smoke, start_stage=-5))


def test_stages_for_checks_the_fields_that_depend_on_the_stage_set():
    from icarus_jax.config import TrainConfig
    from icarus_jax.envs.stages import stages_for
    from icarus_jax.errors import ConfigError
    from icarus_jax.config import PRESETS, resolve_for_backend
    from icarus_jax.envs.stages import GENERALIST_STAGES
    # The default preset trains the generalist set on a GPU and on a CPU.
    assert stages_for(TrainConfig()) == GENERALIST_STAGES
    assert stages_for(resolve_for_backend(PRESETS["default"], "default", "cpu", set())) == GENERALIST_STAGES
    with pytest.raises(ConfigError, match=r"^stages='moon': must be one of \['default', 'generalist', 'seed', 'stage0', 'turns'\]$"):
        stages_for(TrainConfig(stages="moon"))
    # The last default stage promotes at 0.7: demotion must stay below every stage's threshold.
    TrainConfig(demotion_threshold=0.75).validate()  # the core alone knows no stages
    with pytest.raises(ConfigError, match=r"^demotion_threshold=0.75: must be in \[0, 0.7\)"):
        stages_for(TrainConfig(demotion_threshold=0.75))
    with pytest.raises(ConfigError, match=r"^stages\[0\]\.max_turn_deg=200\.0: must be in \[0, 180\]"):
        stack_stages((StageConfig(max_turn_deg=200.0),))


# -- the difficulty ramp inside a stage ------------------------------------------------------


def test_ramp_climbs_rung_by_rung_and_promotes_only_from_the_stages_own_values(table):
    # Stage 1: window 7, threshold 0.8; 2 rungs: difficulty 0, 0.5, 1. Stage 0 has no ramp.
    rungs = 2
    state = init_curriculum(table, ramp_rungs=rungs)
    assert int(state.rung) == rungs and float(difficulty(state, rungs)) == 1.0
    ones = jnp.ones(7, bool)
    state = update_curriculum(state, table, jnp.ones(5, bool), jnp.ones(5, bool), ramp_rungs=rungs)
    assert int(state.stage) == 1 and int(state.rung) == 0 and float(difficulty(state, rungs)) == 0.0
    seen = []
    for _ in range(3):  # each full window of successes at the current rung's difficulty moves on
        d = jnp.full(7, difficulty(state, rungs))
        state = update_curriculum(state, table, ones, ones, episode_stage=jnp.ones(7, jnp.int32),
                                  start_gate=jnp.zeros(7, jnp.int32), episode_difficulty=d, ramp_rungs=rungs)
        seen.append((int(state.stage), int(state.rung), float(difficulty(state, rungs))))
        assert int(state.window_count) == 0 and float(state.speed_progress) == 0.0
    assert seen == [(1, 1, 0.5), (1, 2, 1.0), (2, 0, 0.0)]
    assert int(state.promotions) == 2  # 0 -> 1 and 1 -> 2; the rungs are not promotions


def test_only_course_start_episodes_of_the_current_rung_fill_the_window(table):
    rungs = 2
    state = init_curriculum(table, start_stage=1, ramp_rungs=rungs)  # rung 0, difficulty 0
    # 9 successes: 3 started before a later gate, 2 drawn at another rung (stale), 4 count.
    start_gate = jnp.asarray([0, 2, 0, 1, 0, 0, 3, 0, 0])
    diff = jnp.asarray([0.0, 0.0, 0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    state = update_curriculum(state, table, jnp.ones(9, bool), jnp.ones(9, bool),
                              episode_stage=jnp.ones(9, jnp.int32), start_gate=start_gate,
                              episode_difficulty=diff, ramp_rungs=rungs)
    assert int(state.window_count) == 4 and int(state.rung) == 0
    assert int(state.episodes_total) == 9  # every finished episode is still counted overall


def test_demotion_goes_back_to_the_lower_stages_own_values(table):
    rungs = 3
    state = init_curriculum(table, start_stage=2, ramp_rungs=rungs)
    for _ in range(2):  # stage 2: window 4; below 0.3 for 2 windows
        state = update_curriculum(state, table, jnp.ones(4, bool), jnp.zeros(4, bool), ramp_rungs=rungs,
                                  demotion_threshold=0.3, demotion_patience=2.0)
    assert int(state.stage) == 1 and int(state.rung) == rungs and float(difficulty(state, rungs)) == 1.0


def test_ramped_row_moves_from_the_previous_stage_to_its_own():
    stages = (StageConfig(n_gates=3, pos_noise_xy=0.3, heading_noise_deg=0.0, wind_max_mps=0.0, gate_size=1.0),
              StageConfig(n_gates=5, layout="slalom", lateral_m=1.5, pos_noise_xy=0.5, heading_noise_deg=15.0,
                          wind_max_mps=2.0, gate_size=0.8, target_speed=7.5))
    table = stack_stages(stages)
    for d, lateral, noise, heading_deg, wind in ((0.0, 0.0, 0.3, 0.0, 0.0), (0.5, 0.75, 0.4, 7.5, 1.0),
                                                 (1.0, 1.5, 0.5, 15.0, 2.0)):
        row = table.ramped(jnp.int32(1), d)
        assert float(row.lateral_m) == pytest.approx(lateral, abs=1e-6)
        assert float(row.pos_noise_xy) == pytest.approx(noise, abs=1e-6)
        assert float(row.heading_noise_rad) == pytest.approx(np.radians(heading_deg), abs=1e-6)
        assert float(row.wind_max_mps) == pytest.approx(wind, abs=1e-6)
        # What the ramp does not move is the stage's own from the start.
        assert int(row.n_gates) == 5 and int(row.layout) == 1
        assert float(row.gate_size) == pytest.approx(0.8) and float(row.target_speed) == 7.5
    # At 1 the row is exactly the stage's; stage 0 has nothing before it.
    own, full = table.at(1), table.ramped(jnp.int32(1), 1.0)
    for name in (table_field(f) for f in RAMP_FIELDS):
        assert float(getattr(full, name)) == float(getattr(own, name)), name
        assert float(getattr(table.ramped(jnp.int32(0), 0.0), name)) == float(getattr(table.at(0), name)), name


def test_start_along_puts_a_fraction_of_the_pool_before_later_gates(env):
    from icarus_jax.envs.wrappers import AutoResetWrapper

    n = 400
    draw = jax.jit(AutoResetWrapper(env, n, start_along=0.5)._draw)
    plain = jax.jit(AutoResetWrapper(env, n)._draw)(jax.random.PRNGKey(5), 2, 0.5)
    assert (np.asarray(plain.starts.race.start_gate) == 0).all()
    for stage, n_gates in ((0, 3), (2, 10)):
        pool = draw(jax.random.PRNGKey(5), stage, 0.5)
        gate = np.asarray(pool.starts.race.start_gate)
        along = gate > 0
        assert abs(along.mean() - 0.5) < 4 * np.sqrt(0.25 / n), along.mean()  # binomial(400, 0.5)
        # Uniform over gates 1 .. n-1: every one of them is drawn, none past the last.
        assert set(gate[along]) == set(range(1, n_gates))
        np.testing.assert_array_equal(np.asarray(pool.starts.race.gates_passed), gate)
        # The courses are those of the same keys without along-course starts.
        if stage == 2:
            np.testing.assert_allclose(np.asarray(pool.starts.race.course.pos),
                                       np.asarray(plain.starts.race.course.pos), atol=1e-5)


def test_a_ramp_threshold_climbs_lower_rungs_sooner_but_promotes_only_at_the_stages_own(table):
    # Stage 1 (window 7, threshold 0.8), 2 rungs climbed at 0.5: 4 of 7 (0.57) climbs rung 0 and
    # rung 1, but at the stage's own values (rung 2) 4 of 7 does not promote; 6 of 7 (0.86) does.
    rungs, kw = 2, dict(ramp_rungs=2, ramp_threshold=0.5)
    state = init_curriculum(table, start_stage=1, ramp_rungs=rungs)
    ones, four = jnp.ones(7, bool), jnp.asarray([1, 1, 1, 1, 0, 0, 0], bool)
    for want in (1, 2, 2):
        state = update_curriculum(state, table, ones, four, **kw)
        assert (int(state.stage), int(state.rung)) == (1, want)
    state = update_curriculum(state, table, ones, jnp.asarray([1, 1, 1, 1, 1, 1, 0], bool), **kw)
    assert (int(state.stage), int(state.rung)) == (2, 0)
