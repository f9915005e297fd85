"""The KPIs and grade of an evaluation: per-episode outcomes and the summary, from the rollout's arrays.

`summarize` works on the host in float64 (rates are exact counts over episodes); `EvalResult`
holds what it returns and, as a read-only mapping, is the results document (`eval.report`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from typing import Any

import numpy as np

from icarus_jax.envs.course import below_floor
from icarus_jax.envs.drone import DroneParams
from icarus_jax.eval.grade import grade as grade_of
from icarus_jax.eval.harness import (
    MAX_STEPS, N_EPISODES_DEFAULT, SEED_BASE, EvalCourse, course_name, course_track, harness_hash, lap_bound,
    resolve_course, track_info)
from icarus_jax.eval.report import results_dict


@dataclasses.dataclass(frozen=True, eq=False)
class EvalResult(Mapping):
    """What `evaluate` returns: host-side numbers only.

    `episodes` holds per-episode arrays (leading axis = episode), `kpis` the summary,
    `trajectories` (if recorded) qpos per step `(E, T + 1, 7)` with the start at index 0.
    As a read-only mapping it is the results document (`results_dict`), so `dict(result)` is
    JSON-ready and `result["kpis"]` works as in the JSON file.
    """

    kpis: dict[str, Any]
    per_gate: dict[str, np.ndarray]  # reach_rate, mean_speed_mps, max_speed_mps: (n_gates,)
    episodes: dict[str, np.ndarray]
    course: str
    n_episodes: int
    seed_base: int
    max_steps: int
    dt_s: float
    harness_hash: str
    timing: dict[str, float]  # compile_s (0 when already compiled), run_s, steps_run (eval.rollout)
    trajectories: np.ndarray | None = None
    action_mode: str = "ctbr"
    track: dict[str, Any] | None = None  # name, hash, laps, gates per lap of a track course
    course_spec: Any = None  # what was evaluated: a family name or an envs.tracks.Track

    @functools.cached_property
    def document(self) -> dict[str, Any]:
        """The results document without checkpoint or config (see `eval.report.results_dict`)."""
        return results_dict(self)

    def __getitem__(self, key: str) -> Any:
        return self.document[key]

    def __iter__(self):
        return iter(self.document)

    def __len__(self) -> int:
        return len(self.document)

    @property
    def positions(self) -> np.ndarray | None:
        """(E, T + 1, 3) drone positions per control step, m (None unless recorded)."""
        return None if self.trajectories is None else self.trajectories[..., :3]


def summarize(raw: Mapping[str, np.ndarray], *, course: EvalCourse, seed_base: int, max_steps: int,
              dt_s: float, timing: dict[str, float], action_mode: str = "ctbr") -> EvalResult:
    """Per-episode outcomes and the KPIs from the rollout's raw arrays (host side, float64).

    On a track: per-lap times (a lap ends at its last gate; lap 1 includes the start from rest),
    `mean_lap_time_s` the mean lap (race time / laps), and the lap-time bound beside them."""
    course = resolve_course(course)
    track = course_track(course)
    completed = np.asarray(raw["completed"], bool)
    crashed = np.asarray(raw["crashed"], bool) & ~completed
    timed_out = ~completed & ~crashed
    n_eps = completed.shape[0]
    n_gates_ep = np.asarray(raw["n_gates"], np.int64)
    gates_reached = np.asarray(raw["gates_reached"], np.int64)
    gate_step = np.asarray(raw["gate_step"], np.int64)
    slots = np.arange(gate_step.shape[1])
    passed = (gate_step >= 0) & (slots[None] < n_gates_ep[:, None])
    gate_speed = np.where(passed, np.asarray(raw["gate_speed"], np.float64), np.nan)
    # Times are whole control steps; rounding drops float64 noise such as 2.2800000000000002.
    gate_time = np.where(passed, np.round(gate_step * dt_s, 6), np.nan)
    laps = track.laps if track is not None else 1
    last_of_lap = np.clip((n_gates_ep // laps)[:, None] * np.arange(1, laps + 1) - 1, 0, len(slots) - 1)
    lap_end = np.take_along_axis(gate_step, last_of_lap, 1)  # (E, laps) step each lap ended, -1 if not yet
    ended = np.cumprod(lap_end >= 0, -1) > 0
    since = np.diff(np.concatenate([np.zeros((n_eps, 1), np.int64), lap_end], -1), axis=-1)
    lap_times = np.where(ended, np.round(since * dt_s, 6), np.nan)  # lap 1 from the start, at rest
    race_time = np.where(completed, np.round(lap_end[:, -1] * dt_s, 6), np.nan)
    lap_time = race_time if laps == 1 else np.round(race_time / laps, 6)

    crash_cause = _crash_cause(raw, crashed)
    per_gate = _per_gate(gates_reached, gate_speed, int(n_gates_ep.max()))

    completion_rate = float(np.count_nonzero(completed)) / n_eps
    crash_rate = float(np.count_nonzero(crashed)) / n_eps
    any_passage = bool(np.any(passed))
    kpis = {
        "completion_rate": completion_rate,
        "crash_rate": crash_rate,
        "timeout_rate": float(np.count_nonzero(timed_out)) / n_eps,
        "mean_lap_time_s": float(np.mean(lap_time[completed])) if completed.any() else None,
        "best_lap_time_s": (float(np.min(lap_times[completed] if laps > 1 else lap_time[completed]))
                            if completed.any() else None),
        "max_gate_speed_mps": float(np.nanmax(gate_speed)) if any_passage else None,
        "mean_gate_speed_mps": float(np.nanmean(gate_speed)) if any_passage else None,
        "mean_gates_reached": float(np.mean(gates_reached)),
        "mean_jerk": float(np.mean(raw["jerk_mean"])),
        "max_jerk": float(np.max(raw["jerk_max"])),
        "grade": grade_of(completion_rate, crash_rate),
        "episodes": n_eps,
        "benchmark": course == "track_alpha" and max_steps == MAX_STEPS and seed_base == SEED_BASE
        and n_eps == N_EPISODES_DEFAULT,
    }
    bound = lap_bound(course)
    if bound is not None:
        kpis["lap_time_bound_s"] = bound["race_s"] / laps  # the point-mass bound (eval/bounds.py)
    if laps > 1:
        with np.errstate(all="ignore"):
            kpis["laps"] = laps
            kpis["mean_race_time_s"] = float(np.mean(race_time[completed])) if completed.any() else None
            kpis["mean_lap_times_s"] = [_nanstat(np.nanmean, lap_times[completed, k]) if completed.any() else None
                                        for k in range(laps)]
            kpis["race_time_bound_s"] = bound["race_s"]
            kpis["lap_times_bound_s"] = bound["lap_s"]
    episodes = {
        "seed": seed_base + np.arange(n_eps), "completed": completed, "crashed": crashed,
        "timed_out": timed_out, "crash_cause": crash_cause, "gates_reached": gates_reached,
        "lap_time_s": lap_time, "lap_times_s": lap_times, "episode_time_s": np.round(np.asarray(raw["steps"]) * dt_s, 6),
        "steps": np.asarray(raw["steps"], np.int64), "gate_speed_mps": gate_speed,
        "gate_time_s": gate_time, "jerk_mean": np.asarray(raw["jerk_mean"], np.float64),
        "jerk_max": np.asarray(raw["jerk_max"], np.float64),
        "episode_return": np.asarray(raw["episode_return"], np.float64),
        "gate_pos": np.asarray(raw["gate_pos"]), "gate_yaw": np.asarray(raw["gate_yaw"]),
        "gate_size": np.asarray(raw["gate_size"]), "n_gates": n_gates_ep,
        "start_pos": np.asarray(raw["start_pos"]), "start_yaw": np.asarray(raw["start_yaw"]),
    }
    return EvalResult(
        kpis=kpis, per_gate=per_gate,
        episodes=episodes, course=course_name(course), n_episodes=n_eps, seed_base=seed_base, max_steps=max_steps,
        dt_s=float(dt_s), harness_hash=harness_hash(course, max_steps, action_mode), timing=dict(timing),
        trajectories=None if "qpos" not in raw else np.asarray(raw["qpos"]), action_mode=action_mode,
        track=track_info(course) if not isinstance(course, str) else None, course_spec=course)


def _crash_cause(raw: Mapping[str, np.ndarray], crashed: np.ndarray) -> np.ndarray:
    """"floor", "bounds" or "gate" per crashed episode ("" for the others), from the final position."""
    final_pos = np.asarray(raw["final_pos"], np.float64)
    out_of_bounds = np.any(final_pos < raw["bounds_lo"], -1) | np.any(final_pos > raw["bounds_hi"], -1)
    floor = below_floor(final_pos[:, 2], DroneParams().radius_m)  # the eval env's drone
    return np.where(~crashed, "", np.where(floor, "floor", np.where(out_of_bounds, "bounds", "gate")))


def _per_gate(gates_reached: np.ndarray, gate_speed: np.ndarray, n_course: int) -> dict[str, np.ndarray]:
    """Per gate of the course: the fraction of episodes that reached it, the mean and max speed."""
    reach = np.array([np.mean(gates_reached > g) for g in range(n_course)], np.float64)
    with np.errstate(all="ignore"):
        mean_speed = np.array([_nanstat(np.nanmean, gate_speed[:, g]) for g in range(n_course)])
        max_speed = np.array([_nanstat(np.nanmax, gate_speed[:, g]) for g in range(n_course)])
    return {"reach_rate": reach, "mean_speed_mps": mean_speed, "max_speed_mps": max_speed}


def _nanstat(fn, x: np.ndarray) -> float:
    return float(fn(x)) if np.any(np.isfinite(x)) else float("nan")
