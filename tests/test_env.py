"""The batched env: Brax's interface, auto-reset, episode ends, NaN safety, no recompiles, stress.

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

from icarus_jax.envs.env import set_curriculum

G = 9.81
DT = 0.02  # 50 Hz control

REQUIRED_INFO = ("gates_passed", "next_gate", "crashed", "timed_out", "lap_complete", "episode_time_s")


def _first(flags: np.ndarray) -> int:
    """Index of the first True, or -1."""
    hits = np.flatnonzero(flags)
    return int(hits[0]) if hits.size else -1


# -- interface -------------------------------------------------------------------------------

def test_state_has_brax_fields_and_required_info(env, scripted):
    for state in (scripted["initial"], scripted["final"]):
        for field in ("pipeline_state", "obs", "reward", "done", "metrics", "info"):
            assert hasattr(state, field)
        for key in REQUIRED_INFO + ("stage", "truncation", "jerk_mean", "jerk_max"):
            assert key in state.info, key
            assert state.info[key].shape == (8,), key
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
    # The gates are mocap bodies: each env's gate poses live in its own MJX data.
    np.testing.assert_allclose(np.asarray(state.pipeline_state.mocap_pos), np.asarray(course.pos))


def test_info_stage_changes_do_not_recompile(env, scripted, rollout, trace_counts):
    assert trace_counts["rollout"] == 1  # the scripted run traced the shared rollout once
    # Continue from the run's own output (its avals must be stable) with another stage and
    # scheduler progress written by the trainer's path.
    state = set_curriculum(scripted["final"], 2, 0.3)
    actions = jnp.zeros(scripted["actions"].shape).at[:, :, 0].set(-1.0)  # the same shape
    final, rec = rollout(state, actions)
    assert trace_counts["rollout"] == 1
    # The new stage took effect as data: every reset in this run drew a 10-gate stage-2 course.
    done = np.asarray(rec["done"]) > 0
    assert done.any()
    np.testing.assert_array_equal(np.asarray(rec["reset_n_gates"])[done], 10)
    np.testing.assert_array_equal(np.asarray(rec["reset_episode_stage"])[done], 2)


# -- episode ends ----------------------------------------------------------------------------

def test_motors_off_hits_the_floor_as_a_crash(scripted):
    rec, script = scripted["records"], scripted["script"]
    for name in ("fall_stage1", "fall_stage2"):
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


def test_auto_reset_builds_a_new_course_for_info_stage(scripted):
    rec, script, initial = scripted["records"], scripted["script"], scripted["initial"]
    course0 = initial.info["race"].course
    for name, stage, n_gates in (("fall_stage1", 1, 5), ("fall_stage2", 2, 10)):
        i = script[name]
        resets = np.flatnonzero(rec["done"][:, i] > 0)
        assert len(resets) >= 3  # falls every ~0.6 s
        for t in resets:
            assert rec["n_gates"][t, i] == (3 if t == resets[0] else n_gates)  # the episode that ended
            assert rec["reset_n_gates"][t, i] == n_gates  # the one that starts
            assert rec["reset_episode_stage"][t, i] == stage
            assert rec["race_steps"][t, i] == 0
            # The drone is put back at the new course's start, at rest.
            np.testing.assert_allclose(rec["qpos"][t, i, :3], rec["reset_start_pos"][t, i], atol=1e-6)
            np.testing.assert_allclose(rec["qvel"][t, i], 0.0, atol=1e-6)
            # The observation is the new episode's; the old one is kept for bootstrapping.
            assert not np.allclose(rec["obs"][t, i], rec["final_obs"][t, i])
        # Every reset draws a fresh course: no replay of the first state or of an earlier reset.
        starts = [tuple(np.round(rec["reset_start_pos"][t, i], 5)) for t in resets]
        starts.append(tuple(np.round(np.asarray(initial.info["race"].course.start_pos[i]), 5)))
        assert len(set(starts)) == len(starts)
        gates = [tuple(np.round(rec["reset_gate_pos"][t, i, 0], 5)) for t in resets]
        gates.append(tuple(np.round(np.asarray(course0.pos[i, 0]), 5)))
        assert len(set(gates)) == len(gates)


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
def test_stress_large_batch_does_not_hang(env, reset_pool, random_rollout):
    # MJX on jax 0.10 CPU can deadlock in LAPACK's Cholesky at large batches with a dense
    # Jacobian; the MJCF asks for a sparse one. Check the compiled model has it, then step a big batch.
    assert env.drone.model.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
    assert reset_pool.obs.shape[0] == 4096
    final, stats = random_rollout(reset_pool, jax.random.PRNGKey(6), 20)
    assert bool(stats["state_finite"])
    assert np.all(np.isfinite(np.asarray(final.obs)))


def test_episode_step_limit_is_a_truncation():
    # The step limit of training is a time limit: the episode could have gone on, so its value
    # bootstraps (truncation 1), unlike a budget expiry or a crash.
    from icarus_jax.envs import make_env

    short = make_env(max_episode_steps=3)
    step = jax.jit(short.step)
    state = short.reset(jax.random.PRNGKey(3))
    for _ in range(3):
        assert float(state.done) == 0.0
        state = step(state, jnp.zeros(4))
    assert float(state.done) == 1.0 and bool(state.info["timed_out"])
    assert not bool(state.info["crashed"])
    assert float(state.info["truncation"]) == 1.0
