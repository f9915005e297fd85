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
from icarus_jax.envs.drone import MAX_GATES, DroneParams
from icarus_jax.eval.grade import grade as grade_of
from icarus_jax.eval.harness import MAX_STEPS, N_EPISODES_DEFAULT, SEED_BASE, harness_hash
from icarus_jax.eval.report import results_dict  # report needs EvalResult only for type hints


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
    timing: dict[str, float]  # compile_s (0 when already compiled), run_s
    trajectories: np.ndarray | None = None
    action_mode: str = "ctbr"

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


def summarize(raw: Mapping[str, np.ndarray], *, course: str, seed_base: int, max_steps: int,
              dt_s: float, timing: dict[str, float], action_mode: str = "ctbr") -> EvalResult:
    """Per-episode outcomes and the KPIs from the rollout's raw arrays (host side, float64)."""
    completed = np.asarray(raw["completed"], bool)
    crashed = np.asarray(raw["crashed"], bool) & ~completed
    timed_out = ~completed & ~crashed
    n_eps = completed.shape[0]
    n_gates_ep = np.asarray(raw["n_gates"], np.int64)
    gates_reached = np.asarray(raw["gates_reached"], np.int64)
    gate_step = np.asarray(raw["gate_step"], np.int64)
    slots = np.arange(MAX_GATES)
    passed = (gate_step >= 0) & (slots[None] < n_gates_ep[:, None])
    gate_speed = np.where(passed, np.asarray(raw["gate_speed"], np.float64), np.nan)
    # Times are whole control steps; rounding drops float64 noise such as 2.2800000000000002.
    gate_time = np.where(passed, np.round(gate_step * dt_s, 6), np.nan)
    last = np.clip(n_gates_ep - 1, 0, MAX_GATES - 1)
    lap_time = np.where(completed, np.round(gate_step[np.arange(n_eps), last] * dt_s, 6), np.nan)

    final_pos = np.asarray(raw["final_pos"], np.float64)
    out_of_bounds = np.any(final_pos < raw["bounds_lo"], -1) | np.any(final_pos > raw["bounds_hi"], -1)
    floor = below_floor(final_pos[:, 2], DroneParams().radius_m)  # the eval env's drone
    crash_cause = np.where(~crashed, "", np.where(floor, "floor", np.where(out_of_bounds, "bounds", "gate")))

    n_course = int(n_gates_ep.max())
    reach = np.array([np.mean(gates_reached > g) for g in range(n_course)], np.float64)
    with np.errstate(all="ignore"):
        mean_speed = np.array([_nanstat(np.nanmean, gate_speed[:, g]) for g in range(n_course)])
        max_speed = np.array([_nanstat(np.nanmax, gate_speed[:, g]) for g in range(n_course)])

    completion_rate = float(np.count_nonzero(completed)) / n_eps
    crash_rate = float(np.count_nonzero(crashed)) / n_eps
    any_passage = bool(np.any(passed))
    kpis = {
        "completion_rate": completion_rate,
        "crash_rate": crash_rate,
        "timeout_rate": float(np.count_nonzero(timed_out)) / n_eps,
        "mean_lap_time_s": float(np.mean(lap_time[completed])) if completed.any() else None,
        "best_lap_time_s": float(np.min(lap_time[completed])) if completed.any() else None,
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
    episodes = {
        "seed": seed_base + np.arange(n_eps), "completed": completed, "crashed": crashed,
        "timed_out": timed_out, "crash_cause": crash_cause, "gates_reached": gates_reached,
        "lap_time_s": lap_time, "episode_time_s": np.round(np.asarray(raw["steps"]) * dt_s, 6),
        "steps": np.asarray(raw["steps"], np.int64), "gate_speed_mps": gate_speed,
        "gate_time_s": gate_time, "jerk_mean": np.asarray(raw["jerk_mean"], np.float64),
        "jerk_max": np.asarray(raw["jerk_max"], np.float64),
        "episode_return": np.asarray(raw["episode_return"], np.float64),
        "gate_pos": np.asarray(raw["gate_pos"]), "gate_yaw": np.asarray(raw["gate_yaw"]),
        "gate_size": np.asarray(raw["gate_size"]), "n_gates": n_gates_ep,
        "start_pos": np.asarray(raw["start_pos"]), "start_yaw": np.asarray(raw["start_yaw"]),
    }
    return EvalResult(
        kpis=kpis, per_gate={"reach_rate": reach, "mean_speed_mps": mean_speed, "max_speed_mps": max_speed},
        episodes=episodes, course=course, n_episodes=n_eps, seed_base=seed_base, max_steps=max_steps,
        dt_s=float(dt_s), harness_hash=harness_hash(course, max_steps, action_mode), timing=dict(timing),
        trajectories=None if "qpos" not in raw else np.asarray(raw["qpos"]), action_mode=action_mode)


def _nanstat(fn, x: np.ndarray) -> float:
    return float(fn(x)) if np.any(np.isfinite(x)) else float("nan")
