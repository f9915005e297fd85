"""The evaluation's files and text: the versioned results JSON, the trajectories .npz, the KPI table.

The JSON's format is harness 1.0's (`HARNESS_VERSION`); `config_hash` is the one config hash,
`icarus_jax.config.config_hash`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any

import numpy as np

from icarus_jax.config import config_hash, jsonable_config
from icarus_jax.eval.harness import HARNESS_VERSION, course_stage

# What these functions take: an `eval.kpis.EvalResult` (named here without importing it, since
# eval.kpis imports this module to build its results document).
EvalResult = Any


def _clean(x: Any) -> Any:
    """Numpy and non-finite floats to strict JSON (NaN -> null)."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.str_):
        return str(x)
    return x


def results_dict(result: EvalResult, checkpoint: str | os.PathLike | None = None,
                 config: Any = None) -> dict[str, Any]:
    """The versioned results document (what `write_results` writes)."""
    ep = result.episodes
    multi_lap = ep["lap_times_s"].shape[1] > 1
    per_episode = [
        {"episode": i, "seed": ep["seed"][i], "completed": ep["completed"][i],
         "crashed": ep["crashed"][i], "timed_out": ep["timed_out"][i],
         "crash_cause": ep["crash_cause"][i] or None, "gates_reached": ep["gates_reached"][i],
         "lap_time_s": ep["lap_time_s"][i], **({"lap_times_s": ep["lap_times_s"][i]} if multi_lap else {}),
         "episode_time_s": ep["episode_time_s"][i],
         "gate_speed_mps": ep["gate_speed_mps"][i][: ep["n_gates"][i]],
         "gate_time_s": ep["gate_time_s"][i][: ep["n_gates"][i]],
         "jerk_mean": ep["jerk_mean"][i], "jerk_max": ep["jerk_max"][i]}
        for i in range(result.n_episodes)
    ]
    per_gate = [
        {"gate": g + 1, "reach_rate": result.per_gate["reach_rate"][g],
         "mean_speed_mps": result.per_gate["mean_speed_mps"][g],
         "max_speed_mps": result.per_gate["max_speed_mps"][g]}
        for g in range(len(result.per_gate["reach_rate"]))
    ]
    doc = {
        "harness_version": HARNESS_VERSION,
        "harness_hash": result.harness_hash,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "checkpoint": None if checkpoint is None else os.fspath(checkpoint),
        "config_hash": None if config is None else config_hash(config),
        "config": jsonable_config(config),
        "eval": {"course": result.course, "episodes": result.n_episodes, "seed_base": result.seed_base,
                 "max_steps": result.max_steps, "dt_s": result.dt_s, "deterministic": True,
                 "action_mode": result.action_mode,
                 "stage": dataclasses.asdict(course_stage(result.course_spec or result.course)),
                 **({"track": result.track} if result.track is not None else {})},
        "kpis": result.kpis,
        "timing": result.timing,
        "per_gate": per_gate,
        "episodes": per_episode,
    }
    return _clean(doc)


def write_results(result: EvalResult, path: str | os.PathLike, checkpoint: str | os.PathLike | None = None,
                  config: Any = None) -> str:
    """Write the versioned results JSON (strict JSON: missing values are null); returns the path."""
    doc = results_dict(result, checkpoint, config)
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(doc, f, indent=1, ensure_ascii=False, allow_nan=False, default=str)
        f.write("\n")
    os.replace(tmp, path)  # a reader never sees half a file
    return path


def write_trajectories(result: EvalResult, path: str | os.PathLike) -> str:
    """An .npz of every episode's positions per step, gate poses and outcomes, for independent checks.

    Arrays: positions (E, T + 1, 3) m with the start at index 0 and the terminal position repeated
    once an episode has ended; quats (E, T + 1, 4) w-x-y-z; gate_pos (E, 10, 3); gate_yaw and
    gate_size (E, 10); n_gates, steps, gates_reached, completed, crashed, timed_out, lap_time_s,
    seed (E,); dt_s and harness_version.
    """
    if result.trajectories is None:
        raise ValueError("this result has no trajectories: evaluate(..., trajectories=True)")
    ep = result.episodes
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    np.savez_compressed(
        path, positions=result.trajectories[..., :3], quats=result.trajectories[..., 3:7],
        gate_pos=ep["gate_pos"], gate_yaw=ep["gate_yaw"], gate_size=ep["gate_size"],
        n_gates=ep["n_gates"], steps=ep["steps"], gates_reached=ep["gates_reached"],
        completed=ep["completed"], crashed=ep["crashed"], timed_out=ep["timed_out"],
        lap_time_s=ep["lap_time_s"], seed=ep["seed"], start_pos=ep["start_pos"],
        dt_s=np.float64(result.dt_s), course=np.str_(result.course),
        harness_version=np.str_(HARNESS_VERSION))
    return path if path.endswith(".npz") else path + ".npz"


def load_trajectories(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The arrays of a `write_trajectories` file."""
    with np.load(os.fspath(path)) as f:
        return {k: f[k] for k in f.files}


def results_path_for(checkpoint: str | os.PathLike, course: str = "track_alpha") -> str:
    """Where the results JSON of a checkpoint goes: inside a checkpoint directory, beside a file."""
    checkpoint = os.fspath(checkpoint).rstrip(os.sep)
    name = f"eval_{course}_v{HARNESS_VERSION}.json"
    if os.path.isdir(checkpoint):
        return os.path.join(checkpoint, name)
    return os.path.splitext(checkpoint)[0] + "." + name


def kpi_table(result: EvalResult) -> str:
    """The KPI table as plain text."""
    k = result.kpis

    def num(v, fmt, unit):
        return "-" if v is None else format(v, fmt) + unit

    rows = [
        ("course", f"{result.course} ({result.n_episodes} episodes, seeds {result.seed_base}.."
                   f"{result.seed_base + result.n_episodes - 1}, {result.max_steps} steps)"),
        ("completion rate", f"{k['completion_rate']:.1%}"),
        ("crash rate", f"{k['crash_rate']:.1%}"),
        ("timeout rate", f"{k['timeout_rate']:.1%}"),
        ("mean lap time", num(k["mean_lap_time_s"], ".2f", " s")),
        ("best lap time", num(k["best_lap_time_s"], ".2f", " s")),
        *([("lap time bound", num(k["lap_time_bound_s"], ".2f", " s (point mass at the drone's thrust limit)"))]
          if "lap_time_bound_s" in k else []),
        *([("laps (mean)", " ".join(num(t, ".2f", " s") for t in k["mean_lap_times_s"])
            + f", race {num(k['mean_race_time_s'], '.2f', ' s')}"),
           ("laps (bound)", " ".join(num(t, ".2f", " s") for t in k["lap_times_bound_s"])
            + f", race {num(k['race_time_bound_s'], '.2f', ' s')}")] if k.get("laps", 1) > 1 else []),
        ("max gate speed", num(k["max_gate_speed_mps"], ".2f", " m/s")),
        ("mean gates reached", f"{k['mean_gates_reached']:.2f}"),
        ("mean / max jerk", f"{k['mean_jerk']:.4f} / {k['max_jerk']:.4f}"),
        ("per-gate reach", " ".join(f"{r:.0%}" for r in result.per_gate["reach_rate"])),
        ("grade", k["grade"]),
    ]
    if result.track is not None:
        t = result.track
        laps = f"{t['laps']} lap{'s' if t['laps'] != 1 else ''}"
        rows.insert(1, ("track", f"{t['name']} ({t['gates_per_lap']} gates x {laps}, hash {t['hash']}, "
                                 f"{t['source']})"))
        rows.append(("note", "not the benchmark: a track other than Track Alpha"))
    elif not k["benchmark"]:
        rows.append(("note", "not the full benchmark (100 Track Alpha seeds from 42, 2000 steps)"))
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)
