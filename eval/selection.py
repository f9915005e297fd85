"""Choosing the best checkpoint on validation episodes that the benchmark never sees.

Training keeps `best/` by its scores on validation episodes: Track Alpha from other seeds than the
benchmark's, and random courses of the last stage from other seeds than the held-out families'.
The periodic evaluation still runs the benchmark (100 Track Alpha seeds from 42) for the logs and
records it beside the validation scores; it never takes part in the choice.

Seeds, episode i of a set with `n` episodes (n <= 10_000, TrainConfig's limit on eval_episodes):

| set                   | seeds                 | disjoint from                                   |
|-----------------------|-----------------------|-------------------------------------------------|
| benchmark             | 42 + i                | (Track Alpha, 100 episodes)                     |
| validation, Alpha     | 100_000 + i           | the benchmark's 42..10_041 at any episode count |
| validation, random    | 200_000 + i           | held-out "random"/"random_max" 10_000 + i       |
|                       |                       | (10_000..19_999 for up to 10,000 episodes)      |

The validation Track Alpha set has as many episodes as the benchmark, so it reuses the
benchmark's compiled rollout (only the seeds differ): one evaluation compiles two rollouts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from icarus_jax.eval import harness, rollout
from icarus_jax.eval.kpis import EvalResult
from icarus_jax.eval.grade import grade as grade_of
from icarus_jax.eval.grade import rank_key

VALIDATION_SEED_BASE = {"track_alpha": 100_000, "random": 200_000}
TRACK_VALIDATION_SEED_BASE = VALIDATION_SEED_BASE["track_alpha"]  # a run trained for a track: its seeds
SELECTION_RULE = ("eval.grade.rank_key of the pooled validation KPIs: the grade and completion rate "
                  "of all validation episodes together, then the mean lap time on the first set "
                  "(Track Alpha's validation seeds, or the run's track's)")


@dataclasses.dataclass(frozen=True)
class EpisodeSet:
    """Episodes `seed_base + i`, i < episodes, on one course family of the harness or a track."""

    course: harness.EvalCourse
    seed_base: int
    episodes: int

    def describe(self) -> dict[str, Any]:
        track = harness.track_info(self.course) if not isinstance(self.course, str) else None
        return {"course": harness.course_name(self.course), "seed_base": self.seed_base,
                "episodes": self.episodes, "seeds": f"{self.seed_base}..{self.seed_base + self.episodes - 1}",
                **({"track": track} if track else {})}


def validation_sets(episodes: int, track: harness.EvalCourse | None = None) -> tuple[EpisodeSet, ...]:
    """The validation sets of `episodes` episodes each: Track Alpha first, then random courses; for
    a run trained for a track (other than Track Alpha), that track's validation seeds alone."""
    if track is not None and harness.resolve_course(track) != "track_alpha":
        return (EpisodeSet(harness.resolve_course(track), TRACK_VALIDATION_SEED_BASE, episodes),)
    return tuple(EpisodeSet(course, base, episodes) for course, base in VALIDATION_SEED_BASE.items())


def pooled_kpis(results: Sequence[EvalResult]) -> dict[str, Any]:
    """One KPI dict over several validation results, for `rank_key`: rates over all episodes,
    grade of those rates, and the Track Alpha set's mean lap time (laps of different courses do
    not average into one number)."""
    n = sum(r.n_episodes for r in results)
    completed = sum(int(np.count_nonzero(r.episodes["completed"])) for r in results)
    crashed = sum(int(np.count_nonzero(r.episodes["crashed"])) for r in results)
    laps = [r for r in results if r.course != "random"][:1]  # Track Alpha's set, or the run's track's
    completion, crash = completed / n, crashed / n
    return {"completion_rate": completion, "crash_rate": crash, "timeout_rate": (n - completed - crashed) / n,
            "mean_lap_time_s": laps[0].kpis["mean_lap_time_s"] if laps else None,
            "grade": grade_of(completion, crash), "episodes": n}


def validate(policy_fn: harness.PolicyFn, params: Any, *, episodes: int, action_mode: str = "ctbr",
             max_steps: int = harness.MAX_STEPS) -> dict[str, Any]:
    """Score a policy on the validation sets; the `validation` section of an evaluation document.

    `max_steps` shorter than the benchmark's 2000 is for tests."""
    sets = validation_sets(episodes)
    results = [rollout.evaluate(policy_fn, params, episodes=s.episodes, course=s.course,
                                seed_base=s.seed_base, action_mode=action_mode, max_steps=max_steps)
               for s in sets]
    return {
        "rule": SELECTION_RULE,
        "kpis": pooled_kpis(results),
        "sets": [{**s.describe(), "harness_hash": r.harness_hash, "kpis": r.kpis, "timing": r.timing}
                 for s, r in zip(sets, results)],
    }


def evaluate_for_selection(policy_fn: harness.PolicyFn, params: Any, *,
                           episodes: int = harness.N_EPISODES_DEFAULT, action_mode: str = "ctbr",
                           max_steps: int = harness.MAX_STEPS) -> dict[str, Any]:
    """The benchmark's results document (for the logs) with the validation scores that choose
    checkpoints under `validation`."""
    benchmark = rollout.evaluate(policy_fn, params, episodes=episodes, action_mode=action_mode,
                                 max_steps=max_steps)
    validation = validate(policy_fn, params, episodes=episodes, action_mode=action_mode, max_steps=max_steps)
    return {**dict(benchmark), "validation": validation}


def selection_key(doc: Mapping[str, Any]) -> tuple:
    """The key `best/` is chosen by (smaller is better): `rank_key` of the validation KPIs.

    A document without a validation section (a custom evaluator's, or a `best/eval.json` written
    before validation existed) is ranked by its own `kpis`.
    """
    validation = doc.get("validation")
    return rank_key(validation["kpis"] if validation else doc["kpis"])
