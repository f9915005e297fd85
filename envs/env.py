"""The racing env with Brax's interface: `reset(key) -> State`, `step(State, action) -> State`.

One env is one drone flying one episode on one course; `jax.vmap` batches it. The env itself
never resets: a finished episode keeps stepping until a wrapper (envs/wrappers.py) starts the
next one, in training from a pool of fresh starts drawn for the curriculum's current stage, in
evaluation by freezing the terminal state.

What `State.info` holds:
- `speed_progress` (float32), an input: the speed scheduler's position within the stage, written
  by the trainer (through the auto-reset wrapper's `refresh`) and read at every step;
- `race`: the env's own live state (`RaceState`) of the episode now running;
- `outcome`: the `EpisodeOutcome` of the step just taken (gates passed, crash, time-out, lap,
  times, return, jerk, the episode's stage, truncation), before any reset;
- Brax's own names, derived from the outcome (envs/outcome.py `brax_info`), which
  `brax.training.agents.ppo.train` reads: `truncation` (the episode step limit only; a gate-time-
  budget expiry is a failure, a termination), `steps`, `episode_done` and `episode_metrics`.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from flax import struct
from mujoco import mjx

from icarus_jax.envs.course import Course, build_gates, course_events
from icarus_jax.envs.curriculum import scheduled_params
from icarus_jax.envs.draws import check_draws, start_numbers
from icarus_jax.envs.drone import (
    MAX_GATES, MAX_RACE_GATES, ActionMode, Drone, DroneParams, DynamicsScale, quat_to_mat, yaw_to_quat)
from icarus_jax.envs.observation import OBS_SIZE, observe
from icarus_jax.envs.outcome import EpisodeOutcome, brax_info
from icarus_jax.envs.rewards import REWARD_TERMS, RewardParams, shape_reward
from icarus_jax.envs.smoothing import JerkStats, ema_filter, step_jerk, update_jerk
from icarus_jax.envs.stages import DEFAULT_STAGES, Layout, StageConfig, stack_stages
from icarus_jax.envs.tracks import Track, to_course

ACTION_SIZE = 4
GUST_TAU_S = 1.0  # Ornstein-Uhlenbeck correlation time of gusts
GUST_SIGMA_FRACTION = 0.3  # gust standard deviation as a fraction of the stage's wind limit
MEAN_WIND_FRACTION = 0.7  # mean wind is drawn up to this fraction of the limit
LIMITS_STREAM = 0x11D175  # folded into a start's key for its at-the-limits draw (RacingEnv.limits_fraction)
# A start before a later gate k (`start(..., start_gate=k)`): the drone on the segment from gate
# k-1 to gate k, this fraction of the way along it (uniform), moving toward gate k at up to this
# fraction of the stage's target speed, level, facing gate k (the stage's heading noise on top).
ALONG_SEGMENT_FRACTION = (0.1, 0.6)
ALONG_SPEED_FRACTION = 0.5


@struct.dataclass
class RaceState:
    """Everything one episode carries besides the MJX data."""

    course: Course
    episode_stage: jax.Array  # () int32 stage this course was drawn for
    difficulty: jax.Array  # () float32 the stage's difficulty ramp the course was drawn at (1: its own)
    start_gate: jax.Array  # () int32 the gate the episode started before (0: the course start)
    motor_thrust: jax.Array  # (4,) N, after the motor lag
    wind_mean: jax.Array  # (3,) m/s
    gust: jax.Array  # (3,) m/s
    dyn: DynamicsScale
    prev_raw: jax.Array  # (4,) last raw policy action
    prev_applied: jax.Array  # (4,) last applied (smoothed) action
    prev_prev_applied: jax.Array  # (4,)
    gates_passed: jax.Array  # () int32
    steps: jax.Array  # () int32 control steps this episode
    steps_since_gate: jax.Array  # () int32
    episode_return: jax.Array  # ()
    jerk: JerkStats
    gate_speed: jax.Array  # (max_gates,) m/s at each gate passage (0 until passed)
    gate_step: jax.Array  # (max_gates,) int32 control step of each passage (-1 until passed)
    key: jax.Array


@struct.dataclass
class EpisodeStart:
    """What a new episode starts from: the drone at rest at the course's start, its first
    observation and its RaceState (course, wind, dynamics). The auto-reset wrapper keeps a pool of
    these and puts one into a finished env (data fields other than qpos and qvel restart at zero)."""

    qpos: jax.Array  # (7,) position m, quaternion w-x-y-z
    qvel: jax.Array  # (6,) linear m/s (world), angular rad/s (body)
    obs: jax.Array  # (OBS_SIZE,)
    race: RaceState


def required_gates(stages: tuple[StageConfig, ...], track: Track | None = None) -> int:
    """The gate slots an env of these stages (and track) holds: MAX_GATES at least, so the default
    curriculum's shapes (and its random draws) never change, more for long races."""
    return max([MAX_GATES, *(s.n_gates for s in stages)] + ([track.n_race_gates] if track is not None else []))


class RacingEnv(Env):
    """Gate racing for one MJX quadrotor, one episode. Build with `make_env`.

    `track` (an `envs.tracks.Track`) is what stages of layout "track" race (each reset draws it
    anew with the stage's noise); every course holds `max_gates` slots, a static shape chosen here
    from the stages and the track (`required_gates`).
    """

    def __init__(self, stages: tuple[StageConfig, ...] = DEFAULT_STAGES,
                 action_mode: ActionMode | str = ActionMode.CTBR,
                 drone: DroneParams = DroneParams(), reward: RewardParams = RewardParams(),
                 max_episode_steps: int = 1000, track: Track | None = None, max_gates: int | None = None,
                 draws: str = "block", limits_fraction: float = 0.0):
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps={max_episode_steps}: must be >= 1")
        if not 0.0 <= limits_fraction <= 1.0:
            raise ValueError(f"limits_fraction={limits_fraction}: must be in [0, 1]")
        # The share of episode starts whose dynamics and mean wind are moved to the stage's limits
        # (`at_limits`); 0 draws every start as the seed's uniform randomization does.
        self.limits_fraction = float(limits_fraction)
        check_draws(draws)
        self.draws = draws  # how a key becomes a start's random numbers (`envs.draws`)
        self.stages = tuple(stages)
        self.table = stack_stages(self.stages)
        needed = required_gates(self.stages, track)
        self.max_gates = needed if max_gates is None else int(max_gates)
        if not needed <= self.max_gates <= MAX_RACE_GATES:
            raise ValueError(f"max_gates={self.max_gates}: must be in [{needed}, {MAX_RACE_GATES}] "
                             "for these stages and track")
        track_stages = [i for i, s in enumerate(self.stages) if s.layout == Layout.TRACK.name.lower()]
        if track_stages and track is None:
            raise ValueError(f"stages[{track_stages[0]}] races a track: make_env(..., track=...)")
        for i in track_stages:
            if self.stages[i].n_gates != track.n_race_gates:
                raise ValueError(f"stages[{i}].n_gates={self.stages[i].n_gates}: the track "
                                 f"{track.name!r} races {track.n_race_gates} gates")
        self.track = track if track_stages else None
        self.track_course = None
        if self.track is not None:
            self.track_course = to_course(self.track, self.max_gates)
        self.drone = Drone(drone, ActionMode(action_mode))
        self.params = drone
        self.reward_params = reward
        self.max_episode_steps = int(max_episode_steps)
        self._data0 = mjx.make_data(self.drone.model)

    # -- Brax's Env interface ------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return OBS_SIZE

    @property
    def action_size(self) -> int:
        return ACTION_SIZE

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self.params.control_dt_s

    def reset(self, rng: jax.Array, stage: jax.Array | int = 0,
              speed_progress: jax.Array | float = 0.0) -> State:
        """A new episode on a fresh course of `stage`, the scheduler at `speed_progress`."""
        return self.state_from_start(self.start(rng, stage, speed_progress), speed_progress)

    def step(self, state: State, action: jax.Array) -> State:
        """One control step of the episode in `state` (stepping on past its end if it has ended)."""
        data, race, obs, reward, outcome, terms = self._advance(state, action)
        info = {**state.info, "race": race, "outcome": outcome, **brax_info(outcome)}
        metrics = {f"reward/{k}": v for k, v in terms.items()}
        return State(pipeline_state=data, obs=obs, reward=reward,
                     done=outcome.done.astype(jnp.float32), metrics=metrics, info=info)

    # -- episode starts ------------------------------------------------------------------
    def start(self, key: jax.Array, stage: jax.Array | int, speed_progress: jax.Array | float = 0.0,
              start_gate: jax.Array | int = 0, difficulty: jax.Array | float = 1.0) -> EpisodeStart:
        """A fresh episode start of `stage`: its course, wind, dynamics and first observation.

        `difficulty` (0..1) moves the stage's geometry, noise and wind from the previous stage's
        values to its own (`StageTable.ramped`). `start_gate` k >= 1 starts the episode before
        gate k instead of at the course start: gates 0..k-1 count as passed, the drone flies
        between gate k-1 and gate k toward gate k (ALONG_SEGMENT_FRACTION, ALONG_SPEED_FRACTION);
        k is clipped to the course's last gate.
        """
        stage = jnp.asarray(stage, jnp.int32)
        difficulty = jnp.asarray(difficulty, jnp.float32)
        k_course, u, k_next = start_numbers(key, ALONG_SEGMENT_FRACTION, self.draws)
        row = self.table.ramped(stage, difficulty)
        course = build_gates(row, k_course, self.max_gates, self.track_course,
                             len(self.track.gates) if self.track is not None else 1, self.draws)
        angle = u["wind_angle"]
        magnitude = u["wind"] * row.wind_max_mps * MEAN_WIND_FRACTION
        wind_mean = magnitude * jnp.stack([jnp.cos(angle), jnp.sin(angle), 0.0])
        dyn_noise = u["dynamics"] * row.dynamics_noise
        dyn = DynamicsScale(mass=1.0 + dyn_noise[0], thrust=1.0 + dyn_noise[1], drag=1.0 + dyn_noise[2])
        if self.limits_fraction > 0.0:  # static: without it the draws are number for number as before
            extreme = jax.random.uniform(jax.random.fold_in(key, LIMITS_STREAM)) < self.limits_fraction
            lim_dyn, lim_wind = at_limits(dyn, wind_mean, row.dynamics_noise, row.wind_max_mps)
            dyn = jax.tree_util.tree_map(lambda a, b: jnp.where(extreme, b, a), dyn, lim_dyn)
            wind_mean = jnp.where(extreme, lim_wind, wind_mean)
        start_gate = jnp.clip(jnp.asarray(start_gate, jnp.int32), 0, course.n_gates - 1)
        pos, yaw, vel = self._along_course(u, course, row, start_gate)
        qpos = jnp.concatenate([pos, yaw_to_quat(yaw)])
        qvel = jnp.zeros_like(self._data0.qvel).at[:3].set(vel)
        # float32, not a weak Python-float type: the state must keep one aval through `step`, or
        # a jitted step fed its own output traces and compiles a second time.
        hover = jnp.full((4,), self.params.hover_motor_thrust_n, jnp.float32)
        zeros4 = jnp.zeros((4,))
        race = RaceState(
            course=course, episode_stage=stage, difficulty=difficulty, start_gate=start_gate,
            motor_thrust=hover, wind_mean=wind_mean,
            gust=jnp.zeros((3,)), dyn=dyn, prev_raw=zeros4, prev_applied=zeros4,
            prev_prev_applied=zeros4, gates_passed=start_gate,
            steps=jnp.zeros((), jnp.int32), steps_since_gate=jnp.zeros((), jnp.int32),
            episode_return=jnp.zeros(()), jerk=JerkStats.zero(), gate_speed=jnp.zeros((self.max_gates,)),
            gate_step=jnp.full((self.max_gates,), -1, jnp.int32), key=k_next)
        budget = scheduled_params(self.table, stage, speed_progress).gate_time_budget
        obs = self._observe(self._data0.replace(qpos=qpos, qvel=qvel), race, budget)
        return EpisodeStart(qpos=qpos, qvel=qvel, obs=obs, race=race)

    def _along_course(self, u: dict, course: Course, row, start_gate: jax.Array):
        """(position, yaw, world velocity) of a start before gate `start_gate`: the course's own
        start for 0, else a point on the segment from the previous gate, moving toward the gate.
        `u`: the start's random numbers (`envs.draws.start_numbers`)."""
        prev_gate = course.pos[jnp.maximum(start_gate - 1, 0)]
        gate = course.pos[start_gate]
        jitter = u["along_pos"] * row.start_noise_m
        pos = prev_gate + u["along"] * (gate - prev_gate) + jitter
        to_gate = gate - pos
        direction = to_gate / jnp.maximum(jnp.linalg.norm(to_gate), 1e-6)
        speed = u["along_speed"] * ALONG_SPEED_FRACTION * row.target_speed
        yaw = jnp.arctan2(direction[1], direction[0]) + u["along_heading"] * row.heading_noise_rad
        along = start_gate > 0
        return (jnp.where(along, pos, course.start_pos), jnp.where(along, yaw, course.start_yaw),
                jnp.where(along, speed * direction, 0.0))

    def state_from_start(self, start: EpisodeStart, speed_progress: jax.Array | float = 0.0) -> State:
        """The Brax State of an episode about to take its first step from `start`."""
        data = self.restart_data(self._data0, start)
        race = start.race
        outcome = EpisodeOutcome.start(race.course.n_gates, race.episode_stage, self.max_gates,
                                       race.start_gate, race.difficulty)
        info = {"speed_progress": jnp.asarray(speed_progress, jnp.float32), "race": start.race,
                "outcome": outcome, **brax_info(outcome)}
        zero = jnp.zeros((), jnp.float32)
        metrics = {f"reward/{k}": zero for k in REWARD_TERMS}
        return State(pipeline_state=data, obs=start.obs, reward=zero, done=zero, metrics=metrics, info=info)

    def restart_data(self, data: mjx.Data, start: EpisodeStart) -> mjx.Data:
        """`data` put back at `start`: pose and velocity from it, controls, applied forces and
        time at zero. Everything else MJX derives from qpos and qvel at the next step."""
        return data.replace(qpos=start.qpos, qvel=start.qvel, ctrl=self._data0.ctrl,
                            xfrc_applied=self._data0.xfrc_applied, time=self._data0.time)

    # -- internals -----------------------------------------------------------------------
    def _observe(self, data: mjx.Data, race: RaceState, budget: jax.Array) -> jax.Array:
        qpos, qvel = data.qpos, data.qvel
        return observe(
            pos=qpos[:3], vel=qvel[:3], rot=quat_to_mat(qpos[3:7]), body_rate=qvel[3:6],
            course=race.course, next_gate=race.gates_passed, prev_raw_action=race.prev_raw,
            prev_applied_action=race.prev_applied,
            motor_thrust_frac=race.motor_thrust / self.params.max_motor_thrust_n,
            steps_since_gate=race.steps_since_gate, gate_time_budget=budget, steps=race.steps)

    def _advance(self, state: State, action: jax.Array):
        """One control step of one episode, before any reset."""
        p, table = self.params, self.table
        data: mjx.Data = state.pipeline_state
        race: RaceState = state.info["race"]
        course = race.course
        row = table.ramped(race.episode_stage, race.difficulty)
        sched = scheduled_params(table, race.episode_stage, state.info["speed_progress"])
        key, k_gust = jax.random.split(race.key)

        raw = jnp.clip(jnp.nan_to_num(action), -1.0, 1.0)
        first = race.steps == 0
        applied = ema_filter(raw, race.prev_applied, row.action_smoothing_alpha, first)
        prev = jnp.where(first, applied, race.prev_applied)
        prev_prev = jnp.where(race.steps < 2, prev, race.prev_prev_applied)

        # Gusts: an Ornstein-Uhlenbeck process around the episode's mean wind, capped at the limit.
        dt = p.control_dt_s
        sigma = GUST_SIGMA_FRACTION * row.wind_max_mps
        gust = race.gust * (1.0 - dt / GUST_TAU_S) + sigma * jnp.sqrt(2.0 * dt / GUST_TAU_S) * (
            jax.random.normal(k_gust, (3,)) * jnp.array([1.0, 1.0, 0.3]))
        wind = race.wind_mean + gust
        wind_norm = jnp.linalg.norm(wind)
        wind = wind * jnp.minimum(1.0, row.wind_max_mps / jnp.maximum(wind_norm, 1e-6))

        p0 = data.qpos[:3]
        data, thrust = self.drone.control_step(data, race.motor_thrust, applied, wind, race.dyn)
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        # A non-finite physics state ends the episode as a crash and is replaced by a sane one.
        data = data.replace(qpos=jnp.where(finite, data.qpos, state.pipeline_state.qpos),
                            qvel=jnp.where(finite, data.qvel, 0.0))
        thrust = jnp.where(jnp.isfinite(thrust), thrust, 0.0)
        p1, vel = data.qpos[:3], data.qvel[:3]
        rot = quat_to_mat(data.qpos[3:7])

        next_gate = race.gates_passed
        events = course_events(course, next_gate, p0, p1, p.radius_m)
        passed = events.passed_next
        gates_passed = race.gates_passed + passed.astype(jnp.int32)
        lap_complete = gates_passed >= course.n_gates
        crashed = events.crashed_frame | events.crashed_floor | events.out_of_bounds | ~finite
        steps = race.steps + 1
        steps_since_gate = jnp.where(passed, 0, race.steps_since_gate + 1)
        # The gate time budget is part of the task (it is in the observation and the speed
        # scheduler tightens it): its expiry is a failure, a termination. Only the episode step
        # limit is a time limit whose value bootstraps (Brax's `truncation`).
        running = (~crashed) & (~lap_complete)
        budget_expired = running & (steps_since_gate > sched.gate_time_budget)
        time_limit = running & ~budget_expired & (steps >= self.max_episode_steps)
        timed_out = budget_expired | time_limit
        success = lap_complete & ~crashed

        g = jnp.clip(next_gate, 0, self.max_gates - 1)
        g_after = jnp.clip(gates_passed, 0, self.max_gates - 1)
        gate_pos = course.pos[g]
        reward, terms = shape_reward(
            self.reward_params, sched, dt_s=dt, passed=passed.astype(jnp.float32),
            is_last=(gates_passed >= course.n_gates).astype(jnp.float32),
            crashed=crashed.astype(jnp.float32), stalled=budget_expired.astype(jnp.float32),
            terminal=(crashed | success | budget_expired).astype(jnp.float32),
            gates_passed_before=race.gates_passed,
            n_gates=course.n_gates, prev_dist=jnp.linalg.norm(gate_pos - p0),
            dist=jnp.linalg.norm(gate_pos - p1), prev_drone_pos=p0, drone_pos=p1, velocity=vel,
            prev_body_x_world=quat_to_mat(state.pipeline_state.qpos[3:7])[:, 0], body_x_world=rot[:, 0],
            gate_pos=gate_pos, gate_yaw=course.yaw[g], gate_size=course.size[g],
            next_gate_pos=course.pos[g_after], next_gate_yaw=course.yaw[g_after],
            next_gate_size=course.size[g_after], action=applied, prev_action=prev, prev_prev_action=prev_prev)
        reward = jnp.nan_to_num(reward)

        speed = jnp.linalg.norm(vel)
        jerk = update_jerk(race.jerk, step_jerk(applied, prev, prev_prev), race.steps >= 2)
        race = race.replace(
            motor_thrust=thrust, gust=gust, prev_raw=raw, prev_applied=applied, prev_prev_applied=prev,
            gates_passed=gates_passed, steps=steps, steps_since_gate=steps_since_gate,
            episode_return=race.episode_return + reward, jerk=jerk,
            gate_speed=jnp.where(passed & (jnp.arange(self.max_gates) == next_gate), speed, race.gate_speed),
            gate_step=jnp.where(passed & (jnp.arange(self.max_gates) == next_gate), steps, race.gate_step),
            key=key)
        obs = self._observe(data, race, sched.gate_time_budget)
        obs = jnp.where(jnp.isfinite(obs), obs, 0.0)
        outcome = EpisodeOutcome(
            gates_passed=gates_passed, n_gates=course.n_gates, crashed=crashed, timed_out=timed_out,
            truncated=time_limit, lap_complete=lap_complete, success=success, episode_steps=steps,
            episode_time_s=(steps * dt).astype(jnp.float32), episode_return=race.episode_return,
            jerk_mean=jerk.mean, jerk_max=jerk.peak, episode_stage=race.episode_stage,
            episode_difficulty=race.difficulty, start_gate=race.start_gate,
            gate_speed=race.gate_speed, gate_step=race.gate_step)
        return data, race, obs, reward, outcome, terms


def at_limits(dyn: DynamicsScale, wind_mean: jax.Array, dynamics_noise, wind_max_mps) -> tuple[DynamicsScale, jax.Array]:
    """Dynamics and mean wind pushed to a stage's limits: each multiplier to 1 +- dynamics_noise on
    the side of 1 it was drawn on, the mean wind to the stage's wind limit in its drawn direction
    (the `random_max` evaluation's conditions, and training's with `limits_fraction`)."""
    def extreme(scale):
        return 1.0 + jnp.where(scale >= 1.0, 1.0, -1.0) * dynamics_noise

    speed = jnp.linalg.norm(wind_mean)
    direction = jnp.where(speed > 0.0, wind_mean / jnp.maximum(speed, 1e-9), jnp.array([1.0, 0.0, 0.0]))
    return (DynamicsScale(mass=extreme(dyn.mass), thrust=extreme(dyn.thrust), drag=extreme(dyn.drag)),
            wind_max_mps * direction)


def make_env(**kwargs: Any) -> RacingEnv:
    """Build the racing env (MJX model put on the device once); the keywords and their defaults
    are RacingEnv's (`track`, `max_gates`: see there)."""
    return RacingEnv(**kwargs)
