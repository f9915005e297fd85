"""The racing env with Brax's interface: `reset(key) -> State`, `step(State, action) -> State`.

One env is one drone on one course; `jax.vmap` batches it. Finished episodes reset themselves
inside `step` with a fresh course drawn for `state.info["stage"]` (the trainer writes the
curriculum's stage there), so auto-reset follows promotions and never replays a cached start.

What `State.info` holds:
- inputs written by the trainer: `stage` (int32, the stage the next reset draws for) and
  `speed_progress` (float32, the speed scheduler's position within the stage);
- the outcome of the step just taken, before any auto-reset: `gates_passed`, `next_gate`,
  `n_gates`, `crashed`, `timed_out` (the gate time budget expired, or the episode step limit
  was reached), `lap_complete`, `success`, `episode_time_s`, `episode_steps`, `episode_return`,
  `jerk_mean`, `jerk_max`, `episode_stage`, `truncation` (Brax's name for a time limit whose
  value bootstraps: the episode step limit only; a budget expiry is a failure, a termination)
  and `final_obs` (the observation before the reset, for bootstrapping);
- `race`: the env's own live state (`RaceState`) of the episode now running;
- Brax's own names, which `brax.training.agents.ppo.train` and its evaluator read when the env is
  wrapped in `VmapWrapper` only: `steps` (episode steps, float), `episode_done` and
  `episode_metrics` (`sum_reward`, `length`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from flax import struct
from mujoco import mjx

from icarus_jax.envs.course import Course, build_gates, course_events
from icarus_jax.envs.curriculum import scheduled_params
from icarus_jax.envs.drone import (
    MAX_GATES, ActionMode, Drone, DroneParams, DynamicsScale, quat_to_mat, yaw_to_quat)
from icarus_jax.envs.observation import OBS_SIZE, observe
from icarus_jax.envs.rewards import REWARD_TERMS, RewardParams, shape_reward
from icarus_jax.envs.smoothing import JerkStats, ema_filter, step_jerk, update_jerk
from icarus_jax.envs.stages import DEFAULT_STAGES, StageConfig, stack_stages

ACTION_SIZE = 4
GUST_TAU_S = 1.0  # Ornstein-Uhlenbeck correlation time of gusts
GUST_SIGMA_FRACTION = 0.3  # gust standard deviation as a fraction of the stage's wind limit
MEAN_WIND_FRACTION = 0.7  # mean wind is drawn up to this fraction of the limit


@struct.dataclass
class RaceState:
    """Everything one episode carries besides the MJX data."""

    course: Course
    episode_stage: jax.Array  # () int32 stage this course was drawn for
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
    gate_speed: jax.Array  # (MAX_GATES,) m/s at each gate passage (0 until passed)
    gate_step: jax.Array  # (MAX_GATES,) int32 control step of each passage (-1 until passed)
    key: jax.Array


class RacingEnv(Env):
    """Gate racing for one MJX quadrotor. Build with `make_env`."""

    def __init__(self, stages: tuple[StageConfig, ...] = DEFAULT_STAGES,
                 action_mode: ActionMode | str = ActionMode.CTBR,
                 drone: DroneParams = DroneParams(), reward: RewardParams = RewardParams(),
                 max_episode_steps: int = 1000, auto_reset: bool = True):
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps={max_episode_steps}: must be >= 1")
        self.stages = tuple(stages)
        self.table = stack_stages(self.stages)
        self.drone = Drone(drone, ActionMode(action_mode))
        self.params = drone
        self.reward_params = reward
        self.max_episode_steps = int(max_episode_steps)
        self.auto_reset = auto_reset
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

    def reset(self, rng: jax.Array, stage: jax.Array | int = 0) -> State:
        """A new episode on a fresh course of `stage`."""
        stage = jnp.asarray(stage, jnp.int32)
        data, race = self._new_episode(rng, stage)
        obs = self._observe(data, race)
        zero_f, zero_b = jnp.zeros(()), jnp.zeros((), bool)
        info = {
            "stage": stage, "speed_progress": jnp.zeros((), jnp.float32), "race": race,
            "gates_passed": jnp.zeros((), jnp.int32), "next_gate": jnp.zeros((), jnp.int32),
            "n_gates": race.course.n_gates, "crashed": zero_b, "timed_out": zero_b,
            "lap_complete": zero_b, "success": zero_b, "episode_time_s": zero_f,
            "episode_steps": jnp.zeros((), jnp.int32), "episode_return": zero_f,
            "jerk_mean": zero_f, "jerk_max": zero_f, "episode_stage": stage,
            "truncation": zero_f, "final_obs": obs,
            "steps": zero_f, "episode_done": zero_f,
            "episode_metrics": {"sum_reward": zero_f, "length": zero_f},
        }
        metrics = {f"reward/{k}": zero_f for k in REWARD_TERMS}
        return State(pipeline_state=data, obs=obs, reward=zero_f, done=zero_f, metrics=metrics, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        data, race, obs, reward, done, info, terms = self._advance(state, action)
        if self.auto_reset:
            key_reset, key = jax.random.split(race.key)
            new_data, new_race = self._new_episode(key_reset, state.info["stage"])
            race = race.replace(key=key)
            new_budget = scheduled_params(self.table, state.info["stage"],
                                          state.info["speed_progress"]).gate_time_budget
            new_obs = self._observe(new_data, new_race, new_budget)
            pick = lambda a, b: jnp.where(done, a, b)  # noqa: E731
            data = data.replace(
                qpos=pick(new_data.qpos, data.qpos), qvel=pick(new_data.qvel, data.qvel),
                mocap_pos=pick(new_data.mocap_pos, data.mocap_pos),
                mocap_quat=pick(new_data.mocap_quat, data.mocap_quat),
                ctrl=pick(new_data.ctrl, data.ctrl), time=pick(new_data.time, data.time),
                xfrc_applied=pick(new_data.xfrc_applied, data.xfrc_applied))
            race = jax.tree_util.tree_map(pick, new_race, race)
            obs_next = pick(new_obs, obs)
        else:
            obs_next = obs
        info = {**info, "stage": state.info["stage"], "speed_progress": state.info["speed_progress"],
                "race": race, "final_obs": obs}
        metrics = {f"reward/{k}": v for k, v in terms.items()}
        return State(pipeline_state=data, obs=obs_next, reward=reward, done=done.astype(jnp.float32),
                     metrics=metrics, info=info)

    # -- internals -----------------------------------------------------------------------
    def _new_episode(self, key: jax.Array, stage: jax.Array,
                     course: Course | None = None) -> tuple[mjx.Data, RaceState]:
        k_course, k_wind_dir, k_wind_mag, k_dyn, k_next = jax.random.split(key, 5)
        row = self.table.at(stage)
        if course is None:
            course = build_gates(row, k_course)
        angle = jax.random.uniform(k_wind_dir, (), minval=-jnp.pi, maxval=jnp.pi)
        magnitude = jax.random.uniform(k_wind_mag, ()) * row.wind_max_mps * MEAN_WIND_FRACTION
        wind_mean = magnitude * jnp.stack([jnp.cos(angle), jnp.sin(angle), 0.0])
        dyn_noise = jax.random.uniform(k_dyn, (3,), minval=-1.0, maxval=1.0) * row.dynamics_noise
        dyn = DynamicsScale(mass=1.0 + dyn_noise[0], thrust=1.0 + dyn_noise[1], drag=1.0 + dyn_noise[2])
        qpos = jnp.concatenate([course.start_pos, yaw_to_quat(course.start_yaw)])
        data = self._data0.replace(
            qpos=qpos, qvel=jnp.zeros_like(self._data0.qvel),
            mocap_pos=course.pos, mocap_quat=jax.vmap(yaw_to_quat)(course.yaw))
        # float32, not a weak Python-float type: the state must keep one aval through `step`, or
        # a jitted step fed its own output traces and compiles a second time.
        hover = jnp.full((4,), self.params.hover_motor_thrust_n, jnp.float32)
        zeros4 = jnp.zeros((4,))
        race = RaceState(
            course=course, episode_stage=stage, motor_thrust=hover, wind_mean=wind_mean,
            gust=jnp.zeros((3,)), dyn=dyn, prev_raw=zeros4, prev_applied=zeros4,
            prev_prev_applied=zeros4, gates_passed=jnp.zeros((), jnp.int32),
            steps=jnp.zeros((), jnp.int32), steps_since_gate=jnp.zeros((), jnp.int32),
            episode_return=jnp.zeros(()), jerk=JerkStats.zero(), gate_speed=jnp.zeros((MAX_GATES,)),
            gate_step=jnp.full((MAX_GATES,), -1, jnp.int32), key=k_next)
        return data, race

    def _observe(self, data: mjx.Data, race: RaceState, budget: jax.Array | None = None) -> jax.Array:
        if budget is None:
            budget = self.table.gate_time_budget_entry[race.episode_stage]
        return observe(
            pos=data.qpos[:3], vel=data.qvel[:3], rot=quat_to_mat(data.qpos[3:7]),
            body_rate=data.qvel[3:6], course=race.course, next_gate=race.gates_passed,
            prev_raw_action=race.prev_raw, prev_applied_action=race.prev_applied,
            motor_thrust_frac=race.motor_thrust / self.params.max_motor_thrust_n,
            steps_since_gate=race.steps_since_gate, gate_time_budget=budget, steps=race.steps)

    def _advance(self, state: State, action: jax.Array):
        """One control step of one episode, before any reset."""
        p, table = self.params, self.table
        data: mjx.Data = state.pipeline_state
        race: RaceState = state.info["race"]
        course = race.course
        row = table.at(race.episode_stage)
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
        done = crashed | success | timed_out

        g = jnp.clip(next_gate, 0, MAX_GATES - 1)
        gate_pos = course.pos[g]
        reward, terms = shape_reward(
            self.reward_params, sched, dt_s=dt, passed=passed.astype(jnp.float32),
            is_last=(gates_passed >= course.n_gates).astype(jnp.float32),
            crashed=crashed.astype(jnp.float32), gates_passed_before=race.gates_passed,
            n_gates=course.n_gates, prev_dist=jnp.linalg.norm(gate_pos - p0),
            dist=jnp.linalg.norm(gate_pos - p1), drone_pos=p1, velocity=vel, body_x_world=rot[:, 0],
            gate_pos=gate_pos, gate_yaw=course.yaw[g], gate_size=course.size[g], action=applied,
            prev_action=prev, prev_prev_action=prev_prev)
        reward = jnp.nan_to_num(reward)

        speed = jnp.linalg.norm(vel)
        jerk = update_jerk(race.jerk, step_jerk(applied, prev, prev_prev), race.steps >= 2)
        race = race.replace(
            motor_thrust=thrust, gust=gust, prev_raw=raw, prev_applied=applied, prev_prev_applied=prev,
            gates_passed=gates_passed, steps=steps, steps_since_gate=steps_since_gate,
            episode_return=race.episode_return + reward, jerk=jerk,
            gate_speed=jnp.where(passed & (jnp.arange(MAX_GATES) == next_gate), speed, race.gate_speed),
            gate_step=jnp.where(passed & (jnp.arange(MAX_GATES) == next_gate), steps, race.gate_step),
            key=key)
        obs = self._observe(data, race, sched.gate_time_budget)
        obs = jnp.where(jnp.isfinite(obs), obs, 0.0)
        info = {
            "gates_passed": gates_passed, "next_gate": jnp.minimum(gates_passed, course.n_gates - 1),
            "n_gates": course.n_gates, "crashed": crashed, "timed_out": timed_out,
            "lap_complete": lap_complete, "success": success,
            "episode_time_s": (steps * dt).astype(jnp.float32),
            "episode_steps": steps, "episode_return": race.episode_return, "jerk_mean": jerk.mean,
            "jerk_max": jerk.peak, "episode_stage": race.episode_stage,
            "truncation": time_limit.astype(jnp.float32),
            "steps": steps.astype(jnp.float32), "episode_done": done.astype(jnp.float32),
            "episode_metrics": {"sum_reward": race.episode_return, "length": steps.astype(jnp.float32)},
        }
        return data, race, obs, reward, done, info, terms


def make_env(stages: tuple[StageConfig, ...] = DEFAULT_STAGES, action_mode: ActionMode | str = "ctbr",
             drone: DroneParams = DroneParams(), reward: RewardParams = RewardParams(),
             max_episode_steps: int = 1000, auto_reset: bool = True) -> RacingEnv:
    """Build the racing env (MJX model put on the device once)."""
    return RacingEnv(stages=stages, action_mode=action_mode, drone=drone, reward=reward,
                     max_episode_steps=max_episode_steps, auto_reset=auto_reset)


def set_curriculum(state: State, stage: jax.Array, speed_progress: jax.Array) -> State:
    """Write the curriculum's stage and scheduler progress into a (batched) state's info."""
    info = dict(state.info)
    info["stage"] = jnp.broadcast_to(jnp.asarray(stage, jnp.int32), info["stage"].shape)
    info["speed_progress"] = jnp.broadcast_to(
        jnp.asarray(speed_progress, jnp.float32), info["speed_progress"].shape)
    return state.replace(info=info)

