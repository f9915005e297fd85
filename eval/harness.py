"""The Track Alpha harness: every evaluation episode as one `vmap` inside one `jit`, KPIs and JSON.

Track Alpha is the seed's fixed benchmark: 10 gates on a circle of radius 8 m at 2.5 m, aperture
1.2 m, at most 2000 control steps, deterministic actions, episode i seeded with
`jax.random.PRNGKey(42 + i)`. What a seed varies, fixed forever with the key:

- the start position: uniform +-0.2 m per axis around the circle point half a gate gap before
  gate 1 (`start_noise_m`);
- the start heading: the direction to gate 1, uniform +-5 deg (`heading_noise_deg`);
- the wind: a mean of up to 0.7 m/s in a random horizontal direction plus Ornstein-Uhlenbeck
  gusts, the sum capped at 1 m/s (`wind_max_mps`; see `envs.env`).

The gates themselves, the drone's dynamics and the policy's actions never vary. An episode ends
when the lap is complete (all 10 gates in order), on a crash (gate frame, floor, out of bounds)
or by timing out: 2000 steps, or 300 steps (6 s) without passing the next gate.

Held-out course families for generalization (`--course NAME`):

- "random": 10-gate courses drawn from the last default curriculum stage with its randomization
  (gate jitter, size noise, heading noise, mean wind up to 0.7 x its 3 m/s limit plus gusts, mass,
  thrust and drag each within +-10%), episode i from `PRNGKey(10_000 + i)`;
- "random_max": the same courses (the same seeds draw the same gates and starts) with the
  randomization at its maximum: mass, thrust and drag each at 1 +- the stage's dynamics_noise
  (the side of nominal the ordinary draw fell on, so all eight corners occur), and the mean wind
  at the stage's 3 m/s limit in the ordinary draw's direction, gusts on top, the sum capped at the
  limit as in every episode.

Training draws its courses from split PRNG keys, never from these integer seeds; checkpoint
selection uses its own seeds (`icarus_jax.eval.selection`), disjoint from both families.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from icarus_jax.envs.course import (
    TRACK_ALPHA_GATE_SIZE_M, TRACK_ALPHA_HEIGHT_M, TRACK_ALPHA_N_GATES, TRACK_ALPHA_RADIUS_M, below_floor)
from icarus_jax.envs.drone import MAX_GATES, DroneParams, DynamicsScale
from icarus_jax.envs.env import RacingEnv
from icarus_jax.envs.wrappers import FreezeOnDone
from icarus_jax.envs.stages import DEFAULT_STAGES, StageConfig
from icarus_jax.eval.grade import grade as grade_of

HARNESS_VERSION = "1.0"
N_EPISODES_DEFAULT = 100
SEED_BASE = 42  # episode i uses seed 42 + i
N_GATES = TRACK_ALPHA_N_GATES
RADIUS_M = TRACK_ALPHA_RADIUS_M
HEIGHT_M = TRACK_ALPHA_HEIGHT_M
GATE_SIZE_M = TRACK_ALPHA_GATE_SIZE_M
MAX_STEPS = 2000
GATE_TIME_BUDGET_STEPS = 300  # a stall longer than this between gates times the episode out
RANDOM_SEED_BASE = 10_000  # held-out seeds of the generalization course families
COURSES = ("track_alpha", "random", "random_max")

PolicyFn = Callable[[Any, jax.Array], jax.Array]  # (params, obs (73,)) -> action (4,) in [-1, 1]

# The circle layout derives its radius from the gate spacing: spacing = 2 R sin(pi / n).
TRACK_ALPHA_STAGE = StageConfig(
    n_gates=N_GATES, layout="circle", spacing=2.0 * RADIUS_M * math.sin(math.pi / N_GATES),
    height=HEIGHT_M, gate_size=GATE_SIZE_M,
    pos_noise_xy=0.0, pos_noise_z=0.0, yaw_noise_deg=0.0, size_noise=0.0,  # the gates are fixed
    heading_noise_deg=5.0, start_noise_m=0.2, wind_max_mps=1.0, dynamics_noise=0.0,
    # A fixed time limit between gates (no speed scheduler in evaluation).
    gate_time_budget_entry=float(GATE_TIME_BUDGET_STEPS),
    gate_time_budget_target=float(GATE_TIME_BUDGET_STEPS),
)
RANDOM_COURSE_STAGE = DEFAULT_STAGES[-1]


def course_stage(course: str) -> StageConfig:
    """The single stage an evaluation env is built from."""
    if course == "track_alpha":
        return TRACK_ALPHA_STAGE
    if course in ("random", "random_max"):
        return RANDOM_COURSE_STAGE
    raise ValueError(f"course={course!r}: must be one of {', '.join(COURSES)}")


def default_seed_base(course: str) -> int:
    course_stage(course)  # validates the name
    return SEED_BASE if course == "track_alpha" else RANDOM_SEED_BASE


class MaxRandomizationEnv(RacingEnv):
    """The "random_max" family: every episode's draw pushed to the limits of its stage.

    The course, start and directions are the ordinary draw's (the same seed gives the same course
    as "random"); the mass, thrust and drag multipliers go to 1 +- dynamics_noise on the side of 1
    they were drawn on, and the mean wind to the stage's wind limit in its drawn direction.
    """

    def start(self, key, stage, speed_progress=0.0):
        start = super().start(key, stage, speed_progress)
        race = start.race
        row = self.table.at(race.episode_stage)

        def extreme(scale):
            return 1.0 + jnp.where(scale >= 1.0, 1.0, -1.0) * row.dynamics_noise

        wind = race.wind_mean
        speed = jnp.linalg.norm(wind)
        direction = jnp.where(speed > 0.0, wind / jnp.maximum(speed, 1e-9), jnp.array([1.0, 0.0, 0.0]))
        dyn = DynamicsScale(mass=extreme(race.dyn.mass), thrust=extreme(race.dyn.thrust),
                            drag=extreme(race.dyn.drag))
        # Dynamics and wind do not enter the first observation, so it stays as drawn.
        return start.replace(race=race.replace(dyn=dyn, wind_mean=row.wind_max_mps * direction))


@functools.lru_cache(maxsize=8)
def make_eval_env(course: str = "track_alpha", max_steps: int = MAX_STEPS, action_mode: str = "ctbr",
                  drone: DroneParams = DroneParams()) -> RacingEnv:
    """The evaluation env: one stage, one episode per env (the rollout freezes finished ones)."""
    env_class = MaxRandomizationEnv if course == "random_max" else RacingEnv
    return env_class(stages=(course_stage(course),), action_mode=action_mode,
                     max_episode_steps=max_steps, drone=drone)


def harness_hash(course: str = "track_alpha", max_steps: int = MAX_STEPS, action_mode: str = "ctbr",
                 drone: DroneParams = DroneParams()) -> str:
    """A short hash of everything that defines the benchmark (stage, limits, drone, version)."""
    spec = {"version": HARNESS_VERSION, "course": course, "max_steps": max_steps,
            "action_mode": action_mode, "stage": dataclasses.asdict(course_stage(course)),
            "drone": dataclasses.asdict(drone)}
    return _hash_json(spec)


def config_hash(config: Any) -> str | None:
    """A short sha256 of a config (dataclass, mapping or anything JSON can print); None for None."""
    if config is None:
        return None
    return _hash_json(_jsonable_config(config))


def _jsonable_config(config: Any) -> Any:
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return dataclasses.asdict(config)
    return config


def _hash_json(obj: Any) -> str:
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# -- the compiled rollout -------------------------------------------------------------------


def _rollout_fn(env: RacingEnv, policy_fn: PolicyFn, max_steps: int, record: bool):
    """A pure function (params, seeds (E,)) -> raw per-episode arrays; jitted by the caller."""
    step = jax.vmap(FreezeOnDone(env).step)  # a finished episode holds its terminal state

    def rollout(params, seeds):
        keys = jax.vmap(jax.random.PRNGKey)(seeds)
        state0 = jax.vmap(env.reset)(keys)
        act = jax.vmap(policy_fn, in_axes=(None, 0))

        def body(state, _):
            state = step(state, act(params, state.obs))
            return state, (state.pipeline_state.qpos[:, :7] if record else None)

        final, qpos = jax.lax.scan(body, state0, None, length=max_steps)
        done, outcome = final.done > 0, final.info["outcome"]
        course = state0.info["race"].course
        out = {
            "done": done, "crashed": outcome.crashed & done, "completed": outcome.success & done,
            "timed_out": (outcome.timed_out & done) | ~done,
            "gates_reached": outcome.gates_passed, "steps": outcome.episode_steps,
            "gate_speed": outcome.gate_speed, "gate_step": outcome.gate_step,
            "jerk_mean": outcome.jerk_mean, "jerk_max": outcome.jerk_max,
            "episode_return": outcome.episode_return, "final_pos": final.pipeline_state.qpos[:, :3],
            "gate_pos": course.pos, "gate_yaw": course.yaw, "gate_size": course.size,
            "n_gates": course.n_gates, "start_pos": course.start_pos, "start_yaw": course.start_yaw,
            "bounds_lo": course.bounds_lo, "bounds_hi": course.bounds_hi,
        }
        if record:
            q0 = state0.pipeline_state.qpos[:, :7]
            out["qpos"] = jnp.concatenate([q0[None], qpos], 0).swapaxes(0, 1)  # (E, T + 1, 7)
        return out

    return rollout


_COMPILED: dict[tuple, Any] = {}  # compiled evaluators, so repeated evaluations never re-trace


def _signature(tree: Any) -> tuple:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple(jax.typeof(leaf) for leaf in leaves)


def _compiled_rollout(policy_fn: PolicyFn, params: Any, seeds: jax.Array, course: str,
                      max_steps: int, action_mode: str, record: bool) -> tuple[Any, float]:
    """The compiled evaluator for this policy and shapes, compiling on first use; (fn, compile_s)."""
    key = (policy_fn, course, max_steps, action_mode, record, seeds.shape, _signature(params))
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    env = make_eval_env(course, max_steps, action_mode)
    t0 = time.perf_counter()
    compiled = jax.jit(_rollout_fn(env, policy_fn, max_steps, record)).lower(params, seeds).compile()
    _COMPILED[key] = compiled
    return compiled, time.perf_counter() - t0


# -- results ----------------------------------------------------------------------------------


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
        """The results document without checkpoint or config (see `results_dict`)."""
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


def evaluate(policy_fn: PolicyFn, params: Any = None, *, episodes: int = N_EPISODES_DEFAULT,
             course: str = "track_alpha", max_steps: int = MAX_STEPS, seed_base: int | None = None,
             action_mode: str = "ctbr", trajectories: bool = False) -> EvalResult:
    """Score a deterministic policy: all episodes in one compiled, vmapped rollout.

    `policy_fn(params, obs)` maps one 73-dim observation to one action (4,) in [-1, 1]; it must
    be deterministic (the policy's mean action). `params` is passed into the compiled call as an
    argument, so scoring a new checkpoint of the same shapes does not recompile. `max_steps`
    shorter than 2000 is for tests and quick looks: it is no longer the benchmark (the KPIs say so
    in `benchmark`). `action_mode` must match the policy's ("ctbr" or "motors").
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: must be >= 1")
    if max_steps < 1:
        raise ValueError(f"max_steps={max_steps}: must be >= 1")
    seed_base = default_seed_base(course) if seed_base is None else int(seed_base)
    env = make_eval_env(course, max_steps, action_mode)
    seeds = seed_base + jnp.arange(episodes, dtype=jnp.uint32)
    # One device and concrete arrays, so the compiled call sees the inputs it was compiled for
    # (parameters may arrive as NumPy arrays, Python floats or replicated over a mesh).
    params = jax.device_put(params, jax.devices()[0])
    fn, compile_s = _compiled_rollout(policy_fn, params, seeds, course, max_steps, action_mode, trajectories)
    t0 = time.perf_counter()
    raw = jax.device_get(fn(params, seeds))
    run_s = time.perf_counter() - t0
    return summarize(raw, course=course, seed_base=seed_base, max_steps=max_steps, dt_s=env.dt,
                     timing={"compile_s": compile_s, "run_s": run_s}, action_mode=action_mode)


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


# -- files ------------------------------------------------------------------------------------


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
    per_episode = [
        {"episode": i, "seed": ep["seed"][i], "completed": ep["completed"][i],
         "crashed": ep["crashed"][i], "timed_out": ep["timed_out"][i],
         "crash_cause": ep["crash_cause"][i] or None, "gates_reached": ep["gates_reached"][i],
         "lap_time_s": ep["lap_time_s"][i], "episode_time_s": ep["episode_time_s"][i],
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
        "config_hash": config_hash(config),
        "config": _jsonable_config(config),
        "eval": {"course": result.course, "episodes": result.n_episodes, "seed_base": result.seed_base,
                 "max_steps": result.max_steps, "dt_s": result.dt_s, "deterministic": True,
                 "action_mode": result.action_mode,
                 "stage": dataclasses.asdict(course_stage(result.course))},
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
        ("max gate speed", num(k["max_gate_speed_mps"], ".2f", " m/s")),
        ("mean gates reached", f"{k['mean_gates_reached']:.2f}"),
        ("mean / max jerk", f"{k['mean_jerk']:.4f} / {k['max_jerk']:.4f}"),
        ("per-gate reach", " ".join(f"{r:.0%}" for r in result.per_gate["reach_rate"])),
        ("grade", k["grade"]),
    ]
    if not k["benchmark"]:
        rows.append(("note", "not the full benchmark (100 Track Alpha seeds from 42, 2000 steps)"))
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)
