"""Action smoothing: the seed's EMA filter, its effect on jerk against AR(1) theory, and the
per-episode jerk statistics the env reports."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icarus_jax.envs.smoothing import JerkStats, ema_filter, step_jerk, update_jerk
from icarus_jax.envs.stages import DEFAULT_STAGES


def test_ema_filter_blends_with_the_previous_action():
    raw, prev = jnp.asarray([1.0, 0.0, -1.0, 0.5]), jnp.asarray([0.0, 1.0, 1.0, 0.5])
    np.testing.assert_allclose(ema_filter(raw, prev, 0.5, jnp.bool_(False)), [0.5, 0.5, 0.0, 0.5])
    np.testing.assert_allclose(ema_filter(raw, prev, 0.25, jnp.bool_(False)), [0.25, 0.75, 0.5, 0.5])
    np.testing.assert_allclose(ema_filter(raw, prev, 1.0, jnp.bool_(False)), raw)  # alpha 1: off
    # The first action of an episode passes through (the seed: no previous action yet).
    np.testing.assert_allclose(ema_filter(raw, prev, 0.5, jnp.bool_(True)), raw)


def test_jerk_stats_mean_max_count():
    stats = JerkStats.zero()
    for jerk, valid in ((9.0, False), (1.0, True), (3.0, True), (2.0, True)):
        stats = update_jerk(stats, jnp.float32(jerk), jnp.bool_(valid))
    assert int(stats.count) == 3
    assert float(stats.mean) == pytest.approx(2.0)
    assert float(stats.peak) == pytest.approx(3.0)
    assert float(JerkStats.zero().mean) == 0.0  # no division by zero before two actions
    # Jerk is the Euclidean norm of the second difference: |(1,0,0,0) - 2 (0,1,0,0) + 0| = sqrt 5.
    got = step_jerk(jnp.asarray([1.0, 0, 0, 0]), jnp.asarray([0.0, 1, 0, 0]), jnp.zeros(4))
    assert float(got) == pytest.approx(math.sqrt(5.0))


def _ar1_rms_second_difference_ratio(alpha: float) -> float:
    """RMS of the second difference of y_t = alpha x_t + (1 - alpha) y_{t-1} over that of x,
    for white x. The filtered second difference has impulse response alpha, alpha (b - 2),
    alpha b^(k-2) (b - 1)^2 (k >= 2) with b = 1 - alpha; white x's has 1, -2, 1 (power 6)."""
    b = 1.0 - alpha
    power = alpha**2 * (1.0 + (b - 2.0) ** 2 + (b - 1.0) ** 4 / (1.0 - b * b))
    return math.sqrt(power / 6.0)


@pytest.fixture(scope="module")
def filtered_random_policy():
    """20,000 steps of an i.i.d. uniform policy in [-1, 1]^4 through the EMA at alpha 0.5."""
    raw = jax.random.uniform(jax.random.PRNGKey(0), (20_000, 4), minval=-1.0, maxval=1.0)

    @jax.jit
    def smooth(raw):
        def body(prev, x):
            t, a = x
            y = ema_filter(a, prev, 0.5, t == 0)
            return y, y
        return jax.lax.scan(body, jnp.zeros(4), (jnp.arange(raw.shape[0]), raw))[1]

    return np.asarray(raw), np.asarray(smooth(raw))


def test_ema_cuts_jerk_of_random_policy_as_ar1_theory_predicts(filtered_random_policy):
    raw, smooth = filtered_random_policy
    d2_raw, d2_smooth = np.diff(raw, 2, axis=0), np.diff(smooth, 2, axis=0)
    rms_cut = 1.0 - np.sqrt(np.mean(d2_smooth**2) / np.mean(d2_raw**2))
    theory = 1.0 - _ar1_rms_second_difference_ratio(0.5)
    assert theory == pytest.approx(0.627, abs=0.001)  # the hand value, ~60%
    assert rms_cut > 0.5
    assert rms_cut == pytest.approx(theory, abs=0.02)
    # The env's jerk measure (mean Euclidean norm of the second difference) falls as much.
    jerk = jax.vmap(step_jerk)
    mean_raw = float(jnp.mean(jerk(raw[2:], raw[1:-1], raw[:-2])))
    mean_smooth = float(jnp.mean(jerk(smooth[2:], smooth[1:-1], smooth[:-2])))
    assert 1.0 - mean_smooth / mean_raw > 0.5


def test_env_reports_per_episode_jerk_of_the_applied_action(scripted):
    rec, i = scripted["records"], scripted["script"]["random"]
    raw = scripted["actions"][:, i]
    alpha = DEFAULT_STAGES[0].action_smoothing_alpha
    assert alpha == 0.5  # the seed's default
    done = np.flatnonzero(rec["done"][:, i] > 0)
    end = int(done[0]) if done.size else len(raw) - 1  # the first episode's last step
    assert end >= 5
    # An independent EMA and jerk over the first episode.
    applied = np.zeros_like(raw)
    applied[0] = raw[0]
    for t in range(1, len(raw)):
        applied[t] = alpha * raw[t] + (1 - alpha) * applied[t - 1]
    np.testing.assert_allclose(rec["applied"][:end, i], applied[:end], atol=1e-5)
    jerks = np.linalg.norm(applied[2:] - 2 * applied[1:-1] + applied[:-2], axis=1)  # jerks[t-2] at step t
    for t in range(2, end + 1):
        np.testing.assert_allclose(rec["jerk_mean"][t, i], jerks[: t - 1].mean(), rtol=1e-4)
        np.testing.assert_allclose(rec["jerk_max"][t, i], jerks[: t - 1].max(), rtol=1e-4)
    np.testing.assert_allclose(rec["jerk_mean"][:2, i], 0.0)  # no jerk before the third action
    # The episode's smoothed jerk is well under the raw policy's.
    raw_jerk = np.linalg.norm(raw[2:] - 2 * raw[1:-1] + raw[:-2], axis=1)[: end - 1].mean()
    assert rec["jerk_mean"][end, i] < 0.6 * raw_jerk
