"""The batched env: Brax's interface, the physics model, auto-reset, episode ends, NaN safety,
no recompiles, stress.

Most checks read the shared scripted rollout (tests/conftest.py `scripted`): 8 envs, each given
one thing to do, in one compiled scan. The expectations come from physics and the issue's rules,
e.g. a drone with its motors off reaches the floor after sqrt(2 h / g).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from icarus_jax.envs.drone import MAX_GATES, mj_model
from icarus_jax.envs.outcome import EpisodeOutcome
from icarus_jax.envs.wrappers import pool_reuse

G = 9.81
DT = 0.02  # 50 Hz control

REQUIRED_OUTCOME = ("gates_passed", "next_gate", "n_gates", "crashed", "timed_out", "truncated",
                    "lap_complete", "success", "episode_time_s", "episode_steps", "episode_return",
                    "jerk_mean", "jerk_max", "episode_stage")
BRAX_INFO = ("truncation", "steps", "episode_done")


def _first(flags: np.ndarray) -> int:
    """Index of the first True, or -1."""
    hits = np.flatnonzero(flags)
    return int(hits[0]) if hits.size else -1


# -- interface -------------------------------------------------------------------------------

def test_state_has_brax_fields_and_required_info(env, scripted):
    for state in (scripted["initial"], scripted["final"]):
        for field in ("pipeline_state", "obs", "reward", "done", "metrics", "info"):
            assert hasattr(state, field)
        outcome = state.info["outcome"]
        assert isinstance(outcome, EpisodeOutcome)
        for key in REQUIRED_OUTCOME:
            assert getattr(outcome, key).shape == (8,), key
        assert outcome.gate_speed.shape == outcome.gate_step.shape == (8, MAX_GATES)
        for key in BRAX_INFO + ("speed_progress",):
            assert state.info[key].shape == (8,), key
        assert set(state.info["episode_metrics"]) == {"sum_reward", "length"}
        assert state.obs.shape == (8, env.observation_size)
        assert state.reward.shape == (8,) and state.done.shape == (8,)
    assert env.observation_size == 73 and env.action_size == 4
    assert env.dt == pytest.approx(DT)


def test_reset_vmapped_over_keys_gives_different_courses(scripted):
    state = scripted["initial"]
    course = state.info["race"].course
    pos = np.asarray(course.pos[:, :3]).reshape(8, -1)
    assert len({tuple(np.round(p, 5)) for p in pos}) == 8
    assert len({tuple(np.round(p, 5)) for p in np.asarray(state.pipeline_state.qpos[:, :3])}) == 8


def test_physics_model_is_the_drone_alone(env):
    # One free body with four rotor sites and four motors; the gates are course arrays, not bodies.
    model = env.drone.model
    assert (model.nbody, model.njnt, model.nsite, model.nu) == (2, 1, 4, 4)
    assert model.nmocap == 0 and model.ngeom == 0
    assert env._data0.mocap_pos.shape == (0, 3)
    # The render model adds the gates (mocap bodies), the floor and the drone's geoms around the
    # same drone: its mass, inertia and motors are the physics model's.
    physics, render = mj_model(env.params), mj_model(env.params, render=True)
    assert render.nmocap == MAX_GATES and render.ngeom > 0
    np.testing.assert_array_equal(render.body_mass[1], physics.body_mass[1])
    np.testing.assert_array_equal(render.body_inertia[1], physics.body_inertia[1])
    np.testing.assert_array_equal(render.actuator_gear, physics.actuator_gear)
    np.testing.assert_array_equal(render.site_pos, physics.site_pos)
    assert render.nq == physics.nq == 7


def test_stage_change_reaches_resets_without_recompiling(scripted, rollout, refresh, trace_counts):
    assert trace_counts["rollout"] == 1  # the scripted run traced the shared rollout once
    # Continue from the run's own output (its avals must be stable) with a pool refreshed for
    # another stage and scheduler progress, as the training step does once per iteration.
    state = refresh(scripted["final"], 2, 0.3)
    np.testing.assert_allclose(np.asarray(state.info["speed_progress"]), 0.3)
    actions = jnp.zeros(scripted["actions"].shape).at[:, :, 0].set(-1.0)  # the same shape
    final, rec = rollout(state, actions)
    assert trace_counts["rollout"] == 1
    # The new stage took effect as data: every reset in this run drew a 10-gate stage-2 course.
    done = np.asarray(rec["done"]) > 0
    assert done.any()
    np.testing.assert_array_equal(np.asarray(rec["reset_n_gates"])[done], 10)
    np.testing.assert_array_equal(np.asarray(rec["reset_episode_stage"])[done], 2)
    # Fresh starts: none of them is one the first run handed out.
    before = {tuple(np.round(p, 5)) for p in scripted["records"]["reset_start_pos"][scripted["records"]["done"] > 0]}
    after = {tuple(np.round(p, 5)) for p in np.asarray(rec["reset_start_pos"])[done]}
    assert not before & after


# -- episode ends ----------------------------------------------------------------------------

def test_motors_off_hits_the_floor_as_a_crash(scripted):
    rec, script = scripted["records"], scripted["script"]
    for name in ("fall", "fall_too"):
        i = script[name]
        t = _first(rec["done"][:, i] > 0)
        assert t >= 0
        assert rec["crashed"][t, i] and not rec["timed_out"][t, i]
        assert rec["truncation"][t, i] == 0.0  # a crash is a termination: no bootstrap
        assert rec["gates_passed"][t, i] == 0
        # Free fall from rest: the centre reaches the floor after sqrt(2 z0 / g); the crash must
        # come between reaching one drone radius above it and the floor itself (+ motor spin-down).
        z0 = float(scripted["initial"].pipeline_state.qpos[i, 2])
        t_s = (t + 1) * DT
        assert math.sqrt(2 * (z0 - 0.12) / G) - DT <= t_s <= math.sqrt(2 * z0 / G) + 0.06, (t_s, z0)
        # The crash penalty is the only reward on that step.
        assert rec["reward"][t, i] == pytest.approx(rec["reward/crash"][t, i])
        assert rec["reward/crash"][t, i] < -1.0


def test_auto_reset_takes_the_pools_starts_in_order(scripted):
    rec, script, initial = scripted["records"], scripted["script"], scripted["initial"]
    pool = initial.info["reset_pool"]  # 8 stage-1 starts, drawn before the run (no refresh in it)
    size = pool.starts.obs.shape[0]
    starts = jax.tree_util.tree_map(np.asarray, pool.starts)
    done = rec["done"] > 0
    steps, envs = np.nonzero(done)  # the finishers in time order, within a step in batch order
    assert len(steps) > size  # more resets than starts: the pool wraps around
    for k, (t, i) in enumerate(zip(steps, envs)):
        j = k % size  # the k-th env to finish takes entry k mod P
        np.testing.assert_array_equal(rec["reset_start_pos"][t, i], starts.race.course.start_pos[j])
        np.testing.assert_array_equal(rec["reset_gate_pos"][t, i], starts.race.course.pos[j])
        assert rec["reset_episode_stage"][t, i] == scripted["stage"] and rec["reset_n_gates"][t, i] == 5
        assert rec["race_steps"][t, i] == 0
        # The drone is put back at the new course's start, at rest, and observes the new episode;
        # the old episode's last observation is kept for bootstrapping.
        np.testing.assert_allclose(rec["qpos"][t, i, :3], rec["reset_start_pos"][t, i], atol=1e-6)
        np.testing.assert_allclose(rec["qvel"][t, i], 0.0, atol=1e-6)
        np.testing.assert_array_equal(rec["obs"][t, i], starts.obs[j])
        assert not np.allclose(rec["obs"][t, i], rec["final_obs"][t, i])
    # The outcome is the episode that ended: the initial stage-0 course (3 gates), then stage 1's.
    for i in (script["fall"], script["fall_too"]):
        ends = np.flatnonzero(done[:, i])
        assert len(ends) >= 3  # falls every ~0.6 s
        np.testing.assert_array_equal(rec["n_gates"][ends, i], [3] + [5] * (len(ends) - 1))
        np.testing.assert_array_equal(rec["episode_stage"][ends, i], [0] + [1] * (len(ends) - 1))
    # The pool's starts are distinct draws, and the resets beyond them are counted as reuse.
    assert len({tuple(np.round(p, 5)) for p in starts.race.course.start_pos}) == size
    assert rec["pool_used"][-1] == len(steps)
    used, reused = pool_reuse(scripted["final"])
    assert int(used) == len(steps) and int(reused) == len(steps) - size


def _budget_end(env) -> int:
    """0-based index of the step on which a hovering stage-0 episode at full scheduler progress
    times out: episode step floor(budget) + 1, the first with more steps since the last gate
    (here: the start) than the target budget."""
    return int(math.floor(env.stages[0].gate_time_budget_target))


def test_gate_time_budget_ends_episode_as_termination(env, scripted):
    rec, script = scripted["records"], scripted["script"]
    n_steps = rec["done"].shape[0]
    stage0 = env.stages[0]
    assert stage0.gate_time_budget_target < n_steps - 1 < stage0.gate_time_budget_entry
    i = script["hover_timeout"]
    t = _first(rec["done"][:, i] > 0)
    # Stage 0 at full scheduler progress allows its target budget (200 steps) since the last
    # gate; the episode ends on the first step beyond it, the 201st.
    assert t == _budget_end(env)
    assert rec["timed_out"][t, i] and not rec["crashed"][t, i]
    # A budget expiry is a failure of the task, not a time limit: nothing bootstraps it.
    assert rec["truncation"][t, i] == 0.0
    assert rec["episode_time_s"][t, i] == pytest.approx((t + 1) * DT)
    assert rec["reward/crash"][t, i] == 0.0
    # ... and it costs what a zero-speed crash before the first gate would: the full 10.
    assert rec["reward/stall"][t, i] == pytest.approx(-10.0, rel=1e-5)
    assert (rec["reward/stall"][:t, i] == 0.0).all()
    # Hovering in still air holds the altitude meanwhile.
    z = rec["qpos"][:t, i, 2]
    assert np.ptp(z) < 0.03
    # At scheduler progress 0 the budget is stage 0's entry value (300 steps): no end here.
    assert not (rec["done"][:, script["hover_entry_budget"]] > 0).any()


def test_flying_through_gate_centre_passes_it(scripted):
    rec, script, initial = scripted["records"], scripted["script"], scripted["initial"]
    i = script["through_gate"]
    t = _first(rec["gates_passed"][:, i] >= 1)
    assert t >= 0 and not rec["crashed"][t, i]
    distance = float(jnp.linalg.norm(initial.info["race"].course.pos[i, 0] - initial.pipeline_state.qpos[i, :3]))
    # Launched at 6 m/s, drag slows it a little: it gets there between d/6 and d/5 seconds.
    speed = scripted["launch_speed_mps"]
    assert distance / speed <= (t + 1) * DT <= distance / (speed - 1.0) + DT
    assert rec["reward/gate_pass"][t, i] > 0.0
    assert np.all(rec["reward/gate_pass"][:t, i] == 0.0)


def test_flying_into_the_frame_crashes(env, scripted):
    rec, script, initial = scripted["records"], scripted["script"], scripted["initial"]
    i = script["into_frame"]
    t = _first(rec["done"][:, i] > 0)
    assert t >= 0
    assert rec["crashed"][t, i] and rec["gates_passed"][t, i] == 0
    distance = float(jnp.linalg.norm(initial.info["race"].course.pos[i, 0] - initial.pipeline_state.qpos[i, :3]))
    speed = scripted["launch_speed_mps"]
    # Within the drone's radius of the bar, a little before the gate plane.
    assert (distance - 0.5) / speed <= (t + 1) * DT <= distance / (speed - 1.0) + DT
    # The seed's penalty at ~5.5 m/s with no gates passed: base * (1 + speed_scale * 5.5 / 10).
    p = env.reward_params
    want = p.base_crash_penalty * max(1 + p.crash_speed_scale * 0.55, p.min_penalty_fraction)
    assert rec["reward/crash"][t, i] == pytest.approx(-want, rel=0.03)


def test_nan_actions_do_not_poison_the_state(env, scripted):
    rec, script = scripted["records"], scripted["script"]
    i = script["nan_action"]
    for k in ("qpos", "qvel", "obs", "reward", "applied"):
        assert np.all(np.isfinite(rec[k][:, i])), k
    # A NaN is read as "no command": the applied action stays exactly zero (hover) ...
    np.testing.assert_array_equal(rec["applied"][:, i], 0.0)
    # ... so there is no crash and the altitude holds until the gate time budget runs out.
    end = _budget_end(env)
    assert not rec["crashed"][:, i].any()
    assert _first(rec["done"][:, i] > 0) == end and rec["timed_out"][end, i]
    assert np.ptp(rec["qpos"][:end, i, 2]) < 0.03


# -- batches ---------------------------------------------------------------------------------

def test_256_envs_1000_random_steps_stay_finite(random_rollout_256):
    r = random_rollout_256
    assert r["state_finite"] and r["reward_finite"]
    assert np.all(r["obs_finite"] == r["n_envs"] * r["n_steps"])
    final = r["final"]
    assert np.all(np.isfinite(np.asarray(final.pipeline_state.qpos)))
    assert np.all(np.isfinite(np.asarray(final.obs)))
    # Random actions end episodes often: auto-reset ran many times, into all three stages.
    assert r["episodes"] > r["n_envs"]
    assert r["crashes"] > 0
    assert r["stages_seen"].all()


@pytest.mark.timeout(240, method="thread")  # a deadlock inside XLA cannot be interrupted by a signal
def test_stress_large_batch_does_not_hang(env, reset_batch, random_rollout):
    # MJX on jax 0.10 CPU can deadlock in LAPACK's Cholesky at large batches with a dense
    # Jacobian; the MJCF asks for a sparse one. Check the compiled model has it, then step a big batch.
    assert env.drone.model.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
    assert reset_batch.obs.shape[0] == 4096
    final, stats = random_rollout(reset_batch, jax.random.PRNGKey(6), 1, 20)
    assert bool(stats["state_finite"])
    assert np.all(np.isfinite(np.asarray(final.obs)))


def test_episode_step_limit_is_a_truncation(short_step):
    # The step limit of training is a time limit: the episode could have gone on, so its value
    # bootstraps (truncation 1), unlike a budget expiry or a crash.
    short, step = short_step
    state = short.reset(jax.random.PRNGKey(3))
    for _ in range(3):
        assert float(state.done) == 0.0
        state = step(state, jnp.zeros(4))
    outcome = state.info["outcome"]
    assert float(state.done) == 1.0 and bool(outcome.timed_out) and bool(outcome.truncated)
    assert not bool(outcome.crashed)
    assert float(state.info["truncation"]) == 1.0


# -- starts before a later gate ----------------------------------------------------------------

def test_a_start_before_gate_k_lies_on_the_segment_to_it_and_counts_gates_from_k(env, reset_batch, rollout):
    from icarus_jax.envs.env import ALONG_SEGMENT_FRACTION, ALONG_SPEED_FRACTION
    from icarus_jax.envs.observation import OBS_LAYOUT
    from icarus_jax.envs.wrappers import POOL_KEY

    n, stage = 8, 0  # 3 straight gates 5 m apart
    start_gates = jnp.asarray([0, 1, 2, 2, 1, 2, 0, 2], jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(21), n)
    starts = jax.jit(jax.vmap(lambda k, g: env.start(k, stage, 1.0, g)))(keys, start_gates)
    course = jax.tree_util.tree_map(np.asarray, starts.race.course)
    pos, vel = np.asarray(starts.qpos[:, :3]), np.asarray(starts.qvel[:, :3])
    row = env.stages[stage]
    lo, hi = ALONG_SEGMENT_FRACTION
    for i, k in enumerate(np.asarray(start_gates)):
        assert int(starts.race.gates_passed[i]) == k and int(starts.race.start_gate[i]) == k
        obs = np.asarray(starts.obs[i])
        assert obs[OBS_LAYOUT["progress"][0]] == pytest.approx(k / 3)
        if k == 0:  # the course's own start, at rest
            np.testing.assert_allclose(pos[i], course.start_pos[i], atol=1e-6)
            np.testing.assert_array_equal(vel[i], 0.0)
            continue
        a, b = course.pos[i, k - 1], course.pos[i, k]
        # Along the segment from gate k-1 to gate k, within the start noise of it.
        u = np.dot(pos[i] - a, b - a) / np.dot(b - a, b - a)
        assert lo - 0.1 <= u <= hi + 0.1, u
        off_line = np.linalg.norm(pos[i] - (a + u * (b - a)))
        assert off_line <= np.sqrt(3) * row.start_noise_m + 1e-5
        # Moving toward gate k, no faster than half the stage's target speed; the observation's
        # next gate is gate k.
        speed = np.linalg.norm(vel[i])
        assert speed <= ALONG_SPEED_FRACTION * row.target_speed + 1e-5
        if speed > 1e-3:
            assert np.dot(vel[i] / speed, (b - pos[i]) / np.linalg.norm(b - pos[i])) == pytest.approx(1.0, abs=1e-5)
        assert obs[OBS_LAYOUT["gate_dist"][0]] * 10 == pytest.approx(np.linalg.norm(b - pos[i]), rel=1e-4)

    # Fly the starts before the last gate straight through it at 6 m/s: one gate passed is a
    # complete lap of the 3-gate course, with gates 0 and 1 never timed.
    state = jax.vmap(lambda s: env.state_from_start(s, 1.0))(starts)
    pool = reset_batch.info[POOL_KEY]
    qvel = np.array(state.pipeline_state.qvel)
    for i in range(n):
        target = course.pos[i, int(start_gates[i])]
        qvel[i, :3] = 6.0 * (target - pos[i]) / np.linalg.norm(target - pos[i])
    state = state.replace(pipeline_state=state.pipeline_state.replace(qvel=jnp.asarray(qvel)),
                          info={**state.info, "final_obs": state.obs, POOL_KEY: pool})
    _, rec = rollout(state, jnp.zeros((SCRIPT_STEPS_FOR_ALONG, n, 4)))
    for i in np.flatnonzero(np.asarray(start_gates) == 2):
        t = _first(np.asarray(rec["done"])[:, i] > 0)
        assert t >= 0 and rec["success"][t, i] and rec["lap_complete"][t, i], i
        assert rec["gates_passed"][t, i] == 3
        distance = np.linalg.norm(course.pos[i, 2] - pos[i])
        assert distance / 6.0 <= (t + 1) * DT <= distance / 5.0 + DT


SCRIPT_STEPS_FOR_ALONG = 210  # the shared rollout's length (one compile)
