"""Curriculum stages: the seed's StageConfig, the three default stages, and their stacked array form.

Stages are plain frozen dataclasses on the host. `stack_stages` turns a tuple of them into one
`StageTable` of arrays indexed by the stage number inside jit, so a promotion changes data, never
shapes, and never recompiles. StageConfig's fields are the one list: the table has a column per
field, under the same name except the angles it holds in radians (`TABLE_RADIANS`).
"""

from __future__ import annotations

import dataclasses
import enum
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from icarus_jax.errors import field_checker
from icarus_jax.envs.drone import MAX_RACE_GATES


class Layout(enum.IntEnum):
    """Base course layouts. Stored as ints so a stage's layout is data inside jit."""

    STRAIGHT = 0
    SLALOM = 1
    RANDOM = 2
    CIRCLE = 3  # Track Alpha's family: gates evenly spaced on a circle, each facing along it
    TRACK = 4  # a track's gates (envs/tracks.py), given to the env when it is built


@dataclasses.dataclass(frozen=True)
class StageConfig:
    """One curriculum stage: the seed's fields plus noise, wind, smoothing and reward pressure."""

    n_gates: int = 3
    layout: str = "straight"  # "straight" | "slalom" | "random" | "circle" | "track"
    spacing: float = 5.0  # m between consecutive gates (circle: the radius is derived from it)
    lateral_m: float = 0.0  # slalom: the gates' alternating y offset
    max_turn_deg: float = 0.0  # random: the walk's largest turn per gate about the course's mean turn
    turn_bias_deg: float = 0.0  # random: each course's mean turn per gate, uniform +- this (sustained turns)
    turn_flip: float = 0.0  # random: chance that a course's mean turn changes sign at a random gate (S-bends, crossings)
    spacing_noise: float = 0.0  # random: each gate-to-gate step's length, fractional +- on spacing
    climb_m: float = 0.0  # random: each gate's altitude step from the previous, uniform +- (climbs and drops)
    height: float = 2.0  # m, nominal gate-centre altitude
    gate_size: float = 1.0  # m, square aperture side
    # per-reset randomization
    pos_noise_xy: float = 0.3  # m, uniform +-
    pos_noise_z: float = 0.1  # m, uniform +-
    yaw_noise_deg: float = 10.0  # gate yaw, uniform +-
    size_noise: float = 0.0  # m, uniform +- on the aperture
    heading_noise_deg: float = 0.0  # drone's initial yaw about the direction to gate 1
    start_noise_m: float = 0.1  # drone's initial position, uniform +- per axis
    wind_max_mps: float = 0.0  # limit on mean wind plus gusts
    dynamics_noise: float = 0.0  # fractional +- on mass, thrust coefficient and drag (0 = nominal)
    # promotion
    promotion_threshold: float = 0.80
    promotion_window: int = 100
    # control
    action_smoothing_alpha: float = 0.5
    # reward pressure at this stage (the seed's SPEED_STAGE_CONFIGS) ...
    w_forward_speed: float = 0.25
    target_speed: float = 5.0
    w_lateral_drift: float = 0.15
    min_forward_speed: float = 0.5
    # ... and the speed scheduler's entry -> target values within the stage
    gate_time_budget_entry: float = 300.0  # control steps allowed between gates
    gate_time_budget_target: float = 200.0
    w_vel_align_entry: float = 0.3
    w_vel_align_target: float = 0.5
    speed_entry_fraction: float = 0.5  # speed terms start at this fraction of the stage's values

    def validate(self, name: str = "stage") -> None:
        """Raise ConfigError (a ValueError) naming the field and its allowed range."""
        need = field_checker(self, f"{name}.")

        need(1 <= self.n_gates <= MAX_RACE_GATES, "n_gates", f"in [1, {MAX_RACE_GATES}]")
        need(self.layout in {l.name.lower() for l in Layout}, "layout", "straight|slalom|random|circle|track")
        need(self.spacing > 0, "spacing", "> 0")
        need(0 <= self.max_turn_deg <= 180, "max_turn_deg", "in [0, 180] degrees")
        need(0 <= self.turn_bias_deg <= 90, "turn_bias_deg", "in [0, 90] degrees")
        need(0 <= self.turn_flip <= 1, "turn_flip", "in [0, 1]")
        need(0 <= self.spacing_noise <= 0.9, "spacing_noise", "in [0, 0.9]")
        need(0 <= self.climb_m <= 5, "climb_m", "in [0, 5] m")
        need(self.height >= 0.5, "height", ">= 0.5 m")
        need(self.gate_size > 0.3, "gate_size", "> 0.3 m")
        for f in ("pos_noise_xy", "pos_noise_z", "yaw_noise_deg", "size_noise", "heading_noise_deg",
                  "start_noise_m", "wind_max_mps", "dynamics_noise"):
            need(getattr(self, f) >= 0, f, ">= 0")
        need(self.dynamics_noise < 0.5, "dynamics_noise", "in [0, 0.5)")
        need(0 < self.promotion_threshold <= 1, "promotion_threshold", "in (0, 1]")
        need(1 <= self.promotion_window, "promotion_window", ">= 1")
        need(0 < self.action_smoothing_alpha <= 1, "action_smoothing_alpha", "in (0, 1]")
        need(self.target_speed > 0, "target_speed", "> 0")
        need(self.gate_time_budget_entry >= 1, "gate_time_budget_entry", ">= 1 step")
        need(self.gate_time_budget_target >= 1, "gate_time_budget_target", ">= 1 step")


# The seed's three stages: 3 straight gates with little noise; 5 slalom gates with +-0.5 m jitter,
# +-15 deg heading noise and 2 m/s gusts; 10 random gates with full randomization (70% to promote).
SEED_STAGES: tuple[StageConfig, ...] = (
    StageConfig(
        n_gates=3, layout="straight", spacing=5.0, height=2.0, gate_size=1.0,
        pos_noise_xy=0.3, pos_noise_z=0.1, yaw_noise_deg=10.0,
        w_forward_speed=0.25, target_speed=5.0, w_lateral_drift=0.15, min_forward_speed=0.5,
        gate_time_budget_entry=300.0, gate_time_budget_target=200.0,
        w_vel_align_entry=0.3, w_vel_align_target=0.4,
    ),
    StageConfig(
        n_gates=5, layout="slalom", spacing=5.0, lateral_m=1.5, height=2.0, gate_size=1.0,
        pos_noise_xy=0.5, pos_noise_z=0.2, yaw_noise_deg=15.0, size_noise=0.1,
        heading_noise_deg=15.0, wind_max_mps=2.0,
        w_forward_speed=0.50, target_speed=7.5, w_lateral_drift=0.30, min_forward_speed=0.8,
        gate_time_budget_entry=250.0, gate_time_budget_target=150.0,
        w_vel_align_entry=0.4, w_vel_align_target=0.7,
    ),
    StageConfig(
        n_gates=10, layout="random", spacing=5.0, max_turn_deg=40.0, height=2.5, gate_size=1.2,
        pos_noise_xy=0.5, pos_noise_z=0.3, yaw_noise_deg=15.0, size_noise=0.1,
        heading_noise_deg=20.0, wind_max_mps=3.0, dynamics_noise=0.1,
        promotion_threshold=0.70,
        w_forward_speed=0.85, target_speed=10.0, w_lateral_drift=0.55, min_forward_speed=1.0,
        gate_time_budget_entry=200.0, gate_time_budget_target=120.0,
        w_vel_align_entry=0.5, w_vel_align_target=0.8,
    ),
)


# The "default" stage set is the seed's three stages (the smoke preset's; the default preset trains
# "generalist", below, on a GPU and on a CPU). `TURN_STAGES` ("turns") add sustained turns to the last
# stage: each course turns by a mean of up to 36 deg a gate (Track Alpha's turn), the seed's
# +-40 deg on top. With the in-stage ramp and starts along the course, the seed's stages gave
# Track Alpha S on 3 of 3 CPU seeds as the turns did, sooner and with fewer demotions, and flew
# the held-out random courses better (89% against 41% of laps for seed 2): BENCHMARKS.md.
DEFAULT_STAGES: tuple[StageConfig, ...] = SEED_STAGES
TURN_STAGES: tuple[StageConfig, ...] = SEED_STAGES[:2] + (dataclasses.replace(SEED_STAGES[2], turn_bias_deg=36.0),)

# `GENERALIST_STAGES` ("generalist"): the seed's three stages, then a fourth whose courses hold what
# race tracks hold: sustained turns both ways (a mean turn of up to 60 deg a gate, the seed's +-40
# deg walk on top) that reverse on half the courses (S-bends, and figure-8 crossings where the turns
# are sharp), climbs and drops of up to 0.7 m a gate, gates 3.5-6.5 m apart and apertures of
# 0.8-1.4 m, with the last stage's noise, wind, dynamics and speed pressure. Its courses are drawn,
# never the built-in tracks or Track Alpha themselves: those stay the test of what it learns.
GENERALIST_STAGES: tuple[StageConfig, ...] = SEED_STAGES + (dataclasses.replace(
    SEED_STAGES[2], turn_bias_deg=60.0, turn_flip=0.5, spacing_noise=0.3, climb_m=0.7,
    gate_size=1.1, size_noise=0.3),)


# StageConfig fields the table holds in radians, as `<name>_rad`: converted on the host in float64.
# (max_turn_deg stays in degrees: the course converts it inside jit, in float32, as it always has;
# a float64 conversion here would move random courses by a float32 ulp.)
TABLE_RADIANS = ("yaw_noise_deg", "heading_noise_deg")


# The fields a stage's difficulty ramp moves from the previous stage's values to its own (its
# course geometry, noise and wind); the others (gate count, layout, spacing, height, aperture,
# promotion, smoothing, reward pressure) are the stage's own from its first episode.
RAMP_FIELDS = ("lateral_m", "max_turn_deg", "turn_bias_deg", "turn_flip", "spacing_noise", "climb_m",
               "pos_noise_xy", "pos_noise_z", "yaw_noise_deg", "size_noise", "heading_noise_deg",
               "start_noise_m", "wind_max_mps", "dynamics_noise")


def table_field(name: str) -> str:
    """The StageTable column of a StageConfig field."""
    return name[: -len("_deg")] + "_rad" if name in TABLE_RADIANS else name


def _column(stages: tuple[StageConfig, ...], field: dataclasses.Field) -> jax.Array:
    values: list[Any] = [getattr(s, field.name) for s in stages]
    if field.name == "layout":
        values = [Layout[v.upper()].value for v in values]
    elif field.name in TABLE_RADIANS:
        values = [v * math.pi / 180 for v in values]
    integral = field.type in ("int", "str", int, str)  # counts, and the layout's number
    # Converted on the host: a conversion on the device compiles a program for each column's shape.
    return jax.device_put(np.asarray(values, np.int32 if integral else np.float32))


@struct.dataclass
class StageTable:
    """Every stage's numbers stacked along a leading stage axis: arrays of shape (n_stages,), one
    per StageConfig field (`table_field` names it)."""

    __annotations__ = {table_field(f.name): "jax.Array" for f in dataclasses.fields(StageConfig)}

    @property
    def n_stages(self) -> int:
        return self.n_gates.shape[0]

    def at(self, stage: jax.Array) -> "StageTable":
        """The row of one stage (a traced int is fine): every field becomes a scalar."""
        return jax.tree_util.tree_map(lambda x: x[stage], self)

    def ramped(self, stage: jax.Array, difficulty: jax.Array | float = 1.0) -> "StageTable":
        """The row of `stage` with its RAMP_FIELDS moved `difficulty` (0..1) of the way from the
        previous stage's values to its own: 0 is the previous stage's geometry, noise and wind on
        this stage's course, 1 is exactly the stage's own row (stage 0 has no previous stage)."""
        row = self.at(stage)
        prev = self.at(jnp.maximum(stage - 1, 0))
        difficulty = jnp.asarray(difficulty, jnp.float32)
        own = difficulty >= 1.0  # exactly the stage's values, not a lerp's rounding of them
        moved = {f: jnp.where(own, getattr(row, f), getattr(prev, f) + (getattr(row, f) - getattr(prev, f)) * difficulty)
                 for f in (table_field(name) for name in RAMP_FIELDS)}
        return row.replace(**moved)


def stack_stages(stages: tuple[StageConfig, ...]) -> StageTable:
    """Validate the stages and stack them into a StageTable."""
    if not stages:
        raise ValueError("stages: need at least one stage")
    for i, s in enumerate(stages):
        s.validate(f"stages[{i}]")
    return StageTable(**{table_field(f.name): _column(stages, f) for f in dataclasses.fields(StageConfig)})


# Named stage sets a config can pick (`TrainConfig.stages`).
STAGE_SETS: dict[str, tuple[StageConfig, ...]] = {
    "default": DEFAULT_STAGES,
    "seed": SEED_STAGES,
    "stage0": SEED_STAGES[:1],  # only the first stage: quick learning checks
    "turns": TURN_STAGES,
    "generalist": GENERALIST_STAGES,
}


def stages_for(config: Any) -> tuple[StageConfig, ...]:
    """The stage set a TrainConfig names, after checking the fields that depend on it (ConfigError
    naming the field): the set's name, and a demotion threshold below every promotion threshold."""
    need = field_checker(config)
    need(config.stages in STAGE_SETS, "stages", f"one of {sorted(STAGE_SETS)}")
    stages = STAGE_SETS[config.stages]
    lowest = min(s.promotion_threshold for s in stages)
    need(0 <= config.demotion_threshold < lowest, "demotion_threshold",
         f"in [0, {lowest}) (below every stage's promotion threshold; 0 disables)")
    return stages
