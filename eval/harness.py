"""What the Track Alpha benchmark is: its constants, course families, eval envs and hash.

The harness is split by job: this module defines the benchmark; `eval.rollout` flies a policy
through it (`evaluate`: every episode as one `vmap` inside one `jit`), `eval.kpis` turns the
rollout's arrays into KPIs and a grade, `eval.report` writes the JSON, trajectories and KPI table.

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

Any other race track (`--track NAME_OR_FILE`, an `envs.tracks.Track`) is evaluated the same way:
its gates fixed, the start, heading and wind varied per seed as on Track Alpha (seeds 42 + i),
2000 steps per 10 race gates, the same KPIs and grades, marked `benchmark: false` with the track's
name and hash. A track that is Track Alpha (the built-in file, or any with its gates) is the
benchmark itself: one definition, `envs.course.track_alpha()`.

Training draws its courses from split PRNG keys, never from these integer seeds; checkpoint
selection uses its own seeds (`icarus_jax.eval.selection`), disjoint from both families. A key
becomes an episode's numbers here as in harness 1.0, one `jax.random` call per number
(`envs.draws`, "harness_1_0"); training draws each course and start as one block instead (the
same distributions, other numbers, fewer hashes to compile).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from collections.abc import Callable
from typing import Any

import jax

from icarus_jax.envs.course import (
    TRACK_ALPHA_GATE_SIZE_M, TRACK_ALPHA_HEIGHT_M, TRACK_ALPHA_N_GATES, TRACK_ALPHA_RADIUS_M)
from icarus_jax.envs.drone import DroneParams
from icarus_jax.envs.env import RacingEnv
from icarus_jax.envs.stages import SEED_STAGES, StageConfig
from icarus_jax.envs.tracks import Track, TrackNoise, is_track_alpha, load_track, track_hash, track_stage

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
RANDOM_COURSE_STAGE = SEED_STAGES[-1]  # the seed's last stage, whatever training's stages are
# Any other track is evaluated with Track Alpha's per-seed randomization (its gates fixed).
TRACK_EVAL_NOISE = TrackNoise(start_m=TRACK_ALPHA_STAGE.start_noise_m,
                              heading_deg=TRACK_ALPHA_STAGE.heading_noise_deg,
                              wind_mps=TRACK_ALPHA_STAGE.wind_max_mps)

EvalCourse = str | Track  # a course family of COURSES, or a race track


def resolve_course(course: EvalCourse) -> EvalCourse:
    """A family name (checked), or a Track; a track that is Track Alpha becomes "track_alpha"."""
    if isinstance(course, Track):
        return "track_alpha" if is_track_alpha(course) else course
    if course not in COURSES:
        raise ValueError(f"course={course!r}: must be one of {', '.join(COURSES)}")
    return course


def course_name(course: EvalCourse) -> str:
    return course.name if isinstance(course, Track) else course


def course_stage(course: EvalCourse) -> StageConfig:
    """The single stage an evaluation env is built from."""
    course = resolve_course(course)
    if isinstance(course, Track):
        return track_stage(course, TRACK_ALPHA_STAGE, TRACK_EVAL_NOISE)
    if course == "track_alpha":
        return TRACK_ALPHA_STAGE
    return RANDOM_COURSE_STAGE


def default_seed_base(course: EvalCourse) -> int:
    course = resolve_course(course)
    return RANDOM_SEED_BASE if course in ("random", "random_max") else SEED_BASE


def default_max_steps(course: EvalCourse) -> int:
    """2000 control steps (40 s) per 10 gates of the race: Track Alpha's 2000, longer races more."""
    course = resolve_course(course)
    if isinstance(course, Track):
        return MAX_STEPS * -(-course.n_race_gates // N_GATES)
    return MAX_STEPS


def course_track(course: EvalCourse) -> Track | None:
    """The race track of an evaluation course (Track Alpha's built-in file for the benchmark)."""
    course = resolve_course(course)
    if isinstance(course, Track):
        return course
    return load_track("track_alpha") if course == "track_alpha" else None


def track_info(course: EvalCourse) -> dict[str, Any] | None:
    """What the results JSON says about a track course (None for the random families)."""
    track = course_track(course)
    if track is None:
        return None
    return {"name": track.name, "hash": track_hash(track), "laps": track.laps,
            "gates_per_lap": len(track.gates), "source": track.source}


@functools.lru_cache(maxsize=32)
def lap_bound(course: EvalCourse, drone: DroneParams = DroneParams()) -> dict[str, Any] | None:
    """The point-mass lap-time bound (eval/bounds.py) of a track course; None for the random families.

    Computed once per track and process (~1 s for 10 gates, ~7 s for 32)."""
    track = course_track(course)
    if track is None:
        return None
    from icarus_jax.eval.bounds import race_bound
    bound = race_bound(track, drone)
    return {"race_s": bound["race_s"], "lap_s": bound["lap_s"], "through": bound["through"]}


@functools.lru_cache(maxsize=8)
def make_eval_env(course: EvalCourse = "track_alpha", max_steps: int = MAX_STEPS, action_mode: str = "ctbr",
                  drone: DroneParams = DroneParams()) -> RacingEnv:
    """The evaluation env: one stage, one episode per env (the rollout freezes finished ones)."""
    course = resolve_course(course)
    track = course if isinstance(course, Track) else None
    # The benchmark's episodes are harness 1.0's, number for number (`envs.draws`). "random_max"
    # is "random" with every start at the stage's limits (`envs.env.at_limits`): the same courses,
    # starts and directions, the multipliers and the mean wind pushed to the ends of their ranges.
    return RacingEnv(stages=(course_stage(course),), action_mode=action_mode, max_episode_steps=max_steps,
                     drone=drone, track=track, draws="harness_1_0",
                     limits_fraction=1.0 if course == "random_max" else 0.0)


def harness_hash(course: EvalCourse = "track_alpha", max_steps: int = MAX_STEPS, action_mode: str = "ctbr",
                 drone: DroneParams = DroneParams()) -> str:
    """A short hash of everything that defines the benchmark (stage, limits, drone, version; a
    track's gates through its hash). Track Alpha's is unchanged since harness 1.0."""
    course = resolve_course(course)
    spec = {"version": HARNESS_VERSION, "course": course_name(course), "max_steps": max_steps,
            "action_mode": action_mode, "stage": _stage_spec(course_stage(course)),
            "drone": dataclasses.asdict(drone)}
    if isinstance(course, Track):
        spec["track"] = track_hash(course)
    return _hash_json(spec)


def _stage_spec(stage: StageConfig) -> dict[str, Any]:
    """The stage as harness 1.0 hashed it: one `lateral` field (slalom metres or random degrees)
    where StageConfig now has `lateral_m` and `max_turn_deg`, so renaming fields moves no hash."""
    spec = dataclasses.asdict(stage)
    lateral_m, max_turn_deg = spec.pop("lateral_m"), spec.pop("max_turn_deg")
    spec["lateral"] = max_turn_deg if stage.layout == "random" else lateral_m
    for name in _FIELDS_SINCE_1_0:  # fields added after 1.0 enter the hash only when they are used
        if spec[name] == _STAGE_DEFAULTS[name]:
            del spec[name]
    return spec


_FIELDS_SINCE_1_0 = ("turn_bias_deg", "turn_flip", "spacing_noise", "climb_m")
_STAGE_DEFAULTS = {f.name: f.default for f in dataclasses.fields(StageConfig)}


def _hash_json(obj: Any) -> str:
    # The benchmark's identity, not a config's (icarus_jax.config.config_hash names configs):
    # 16 hex digits of compact JSON, unchanged since harness 1.0 so stored results still match.
    text = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]
