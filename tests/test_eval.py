"""Tests of the Track Alpha harness: grade thresholds, one compiled call, the scripted pilot checked
against an independent recount of its saved trajectories, do-nothing and fly-into-the-floor policies,
results files, pictures, video and the CLI.

CPU budget: two compiled evaluators are shared by every test here (the scripted pilot on 8 seeds,
and a constant-action policy on all 100 seeds), with episodes cut short where the property allows.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icarus_jax.envs.course import track_alpha
from icarus_jax.envs.drone import DroneParams
from icarus_jax.eval import cli, harness, video
from icarus_jax.eval.grade import GRADE_STRINGS, grade, grade_letter, rank_key
from icarus_jax.eval.pilot import TRACK_ALPHA_GAINS, as_arrays, scripted_policy

PILOT_EPISODES = 8
PILOT_STEPS = 300  # a scripted lap takes ~225 steps (4.5 s at 50 Hz)
CONSTANT_STEPS = 320  # past the 300-step gate time budget, so a hover times out by it


# -- grade ------------------------------------------------------------------------------------

SEED_GRADES = {  # the seed's strings, verbatim
    "S": "S — Competition-ready 🏆", "A": "A — Strong ✅", "B": "B — Decent, needs tuning 🔧",
    "C": "C — Learning 📈", "D": "D — Early stage 🌱",
}


@pytest.mark.parametrize("completed, crashed, expected", [
    # S: completion >= 0.90 and crash <= 0.10
    (90, 10, "S"), (100, 0, "S"), (90, 11, "A"), (89, 10, "A"), (91, 9, "S"),
    # A: completion >= 0.70 and crash <= 0.25
    (70, 25, "A"), (70, 26, "B"), (69, 25, "B"), (71, 24, "A"), (95, 25, "A"), (90, 26, "B"),
    # B: completion >= 0.45 and crash <= 0.45
    (45, 45, "B"), (45, 46, "C"), (44, 45, "C"), (46, 44, "B"), (50, 50, "C"),
    # C: completion >= 0.20, whatever the crash rate
    (20, 80, "C"), (19, 0, "D"), (21, 79, "C"), (20, 0, "C"),
    # D
    (0, 0, "D"), (0, 100, "D"), (10, 5, "D"),
])
def test_grade_at_and_around_every_threshold(completed, crashed, expected):
    # Rates as the harness computes them: counts over 100 episodes, in float64.
    text = grade(completed / 100, crashed / 100)
    assert text == SEED_GRADES[expected]
    assert grade_letter(completed / 100, crashed / 100) == expected


def test_grade_strings_and_thresholds_are_the_seeds():
    assert GRADE_STRINGS == SEED_GRADES
    eps = 1e-9
    assert grade(0.90, 0.10)[0] == "S" and grade(0.90 - eps, 0.10)[0] == "A"
    assert grade(0.90, 0.10 + eps)[0] == "A"
    assert grade(0.70, 0.25)[0] == "A" and grade(0.70 - eps, 0.0)[0] == "B"
    assert grade(0.70, 0.25 + eps)[0] == "B"
    assert grade(0.45, 0.45)[0] == "B" and grade(0.45 - eps, 0.0)[0] == "C"
    assert grade(0.45, 0.45 + eps)[0] == "C"
    assert grade(0.20, 1.0)[0] == "C" and grade(0.20 - eps, 0.0)[0] == "D"


def test_rank_key_orders_grade_then_completion_then_lap_time():
    def k(g, c, lap):
        return rank_key({"grade": SEED_GRADES[g], "completion_rate": c, "mean_lap_time_s": lap})
    ordered = [k("S", 0.95, 5.0), k("S", 0.95, 6.0), k("S", 0.91, 4.0), k("A", 1.0, 3.0),
               k("A", 1.0, None), k("D", 0.0, None)]
    assert ordered == sorted(ordered)


# -- shared evaluations ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def pilot():
    """The scripted pilot on the first 8 Track Alpha seeds, with trajectories (one compile)."""
    return harness.evaluate(scripted_policy, as_arrays(TRACK_ALPHA_GAINS), episodes=PILOT_EPISODES,
                            max_steps=PILOT_STEPS, trajectories=True)


TRACES = {"constant": 0}


def constant_policy(params, obs):
    """Collective `params`, zero body rates: 0 hovers (does nothing), -1 cuts the motors."""
    TRACES["constant"] += 1  # Python runs this only while JAX traces
    return jnp.stack([params, 0.0, 0.0, 0.0]) + 0.0 * obs[:4]


@pytest.fixture(scope="module")
def constant_results():
    """Hover and motors-off over all 100 Track Alpha seeds: one compile serves both."""
    compiled_before = len(harness._COMPILED)
    hover = harness.evaluate(constant_policy, jnp.float32(0.0), max_steps=CONSTANT_STEPS)
    floor = harness.evaluate(constant_policy, jnp.float32(-1.0), max_steps=CONSTANT_STEPS)
    return {"hover": hover, "floor": floor, "traces": TRACES["constant"],
            "compiled": len(harness._COMPILED) - compiled_before}


# -- one compiled call ----------------------------------------------------------------------------

def test_all_100_episodes_run_in_one_compiled_call(constant_results):
    hover, floor = constant_results["hover"], constant_results["floor"]
    assert hover.n_episodes == floor.n_episodes == harness.N_EPISODES_DEFAULT == 100
    # One trace and one executable for 100 episodes, reused for new parameter values.
    assert constant_results["traces"] == 1
    assert constant_results["compiled"] == 1
    assert hover.timing["compile_s"] > 0.0 and floor.timing["compile_s"] == 0.0
    np.testing.assert_array_equal(hover.episodes["seed"], 42 + np.arange(100))


def test_new_gains_reuse_the_compiled_pilot(pilot):
    faster = as_arrays(TRACK_ALPHA_GAINS.replace(cruise_speed_mps=10.0))
    before = len(harness._COMPILED)
    again = harness.evaluate(scripted_policy, faster, episodes=PILOT_EPISODES, max_steps=PILOT_STEPS,
                             trajectories=True)
    assert again.timing["compile_s"] == 0.0 and len(harness._COMPILED) == before
    assert again.kpis["mean_lap_time_s"] != pilot.kpis["mean_lap_time_s"]


# -- the course and its seeds -----------------------------------------------------------------------

def test_every_seed_flies_exactly_track_alpha(pilot):
    ref = track_alpha()
    ep = pilot.episodes
    for i in range(PILOT_EPISODES):
        np.testing.assert_allclose(ep["gate_pos"][i], np.asarray(ref.pos), atol=1e-5)
        np.testing.assert_allclose(ep["gate_yaw"][i], np.asarray(ref.yaw), atol=1e-6)
        np.testing.assert_allclose(ep["gate_size"][i], np.asarray(ref.size), atol=1e-7)
        assert ep["n_gates"][i] == harness.N_GATES == 10
    radius = np.linalg.norm(ep["gate_pos"][0, :, :2], axis=-1)
    np.testing.assert_allclose(radius, harness.RADIUS_M, atol=1e-5)
    np.testing.assert_allclose(ep["gate_pos"][0, :, 2], harness.HEIGHT_M)
    # What a seed varies: start position within +-0.2 m per axis, heading within +-5 degrees.
    offset = ep["start_pos"] - np.asarray(ref.start_pos)
    assert np.all(np.abs(offset) <= 0.2 + 1e-6) and np.ptp(offset[:, 0]) > 0.01
    dyaw = np.angle(np.exp(1j * (ep["start_yaw"] - float(ref.start_yaw))))
    assert np.all(np.abs(dyaw) <= math.radians(5.0) + 1e-6)


# -- the scripted pilot ----------------------------------------------------------------------------------

def test_scripted_pilot_completes_track_alpha(pilot):
    k = pilot.kpis
    assert k["completion_rate"] >= 0.75 and k["crash_rate"] <= 0.125
    assert 3.0 < k["mean_lap_time_s"] < 8.0  # ~4.5 s with the default gains
    assert k["max_gate_speed_mps"] > 5.0
    assert pilot.per_gate["reach_rate"][0] == 1.0
    ep = pilot.episodes
    done = ep["completed"]
    np.testing.assert_array_equal(ep["gates_reached"][done], 10)
    np.testing.assert_allclose(ep["lap_time_s"][done], ep["gate_time_s"][done, 9])
    assert np.all(np.isfinite(ep["gate_speed_mps"][done]))
    assert np.all(ep["completed"] ^ ep["crashed"] ^ ep["timed_out"])  # exactly one outcome each


def _recount_gates(positions, steps, gate_pos, gate_yaw, gate_size, n_gates, radius_m):
    """Gates passed in order, from positions alone: a forward crossing of the next gate's plane
    with the crossing point inside the aperture (less the drone's radius)."""
    passed = 0
    for t in range(int(steps)):
        if passed == n_gates:
            break
        c, yaw, half = gate_pos[passed], gate_yaw[passed], gate_size[passed] / 2
        normal = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        side = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        d0, d1 = np.dot(positions[t] - c, normal), np.dot(positions[t + 1] - c, normal)
        if d0 < 0.0 <= d1:
            hit = positions[t] + (d0 / (d0 - d1)) * (positions[t + 1] - positions[t]) - c
            if max(abs(np.dot(hit, side)), abs(hit[2])) <= half - radius_m:
                passed += 1
    return passed


def test_gate_counts_agree_with_an_independent_recount(pilot, tmp_path):
    path = harness.write_trajectories(pilot, tmp_path / "alpha.npz")
    saved = harness.load_trajectories(path)
    assert saved["positions"].shape == (PILOT_EPISODES, PILOT_STEPS + 1, 3)
    np.testing.assert_allclose(saved["positions"][:, 0], saved["start_pos"], atol=1e-6)
    radius = DroneParams().radius_m
    for i in range(PILOT_EPISODES):
        recount = _recount_gates(saved["positions"][i], saved["steps"][i], saved["gate_pos"][i],
                                 saved["gate_yaw"][i], saved["gate_size"][i], int(saved["n_gates"][i]), radius)
        assert recount == saved["gates_reached"][i] == pilot.episodes["gates_reached"][i], i
        # a completed episode ends on the step that crossed the last gate
        if saved["completed"][i]:
            assert saved["lap_time_s"][i] == pytest.approx(saved["steps"][i] * saved["dt_s"])


# -- policies that should fail ---------------------------------------------------------------------------

def test_doing_nothing_times_out_with_grade_d(constant_results):
    hover = constant_results["hover"]
    k = hover.kpis
    assert k["completion_rate"] == 0.0 and k["crash_rate"] == 0.0 and k["timeout_rate"] == 1.0
    assert k["grade"] == SEED_GRADES["D"] and k["mean_lap_time_s"] is None
    assert k["max_gate_speed_mps"] is None
    # ended by the gate time budget (300 steps without a gate), before the step limit
    np.testing.assert_array_equal(hover.episodes["steps"], harness.GATE_TIME_BUDGET_STEPS + 1)
    np.testing.assert_array_equal(hover.per_gate["reach_rate"], 0.0)


def test_flying_into_the_floor_is_a_crash(constant_results):
    floor = constant_results["floor"]
    ep = floor.episodes
    assert floor.kpis["crash_rate"] == 1.0 and floor.kpis["completion_rate"] == 0.0
    assert not ep["timed_out"].any() and set(ep["crash_cause"]) == {"floor"}
    assert floor.kpis["grade"] == SEED_GRADES["D"]
    assert np.all(ep["steps"] < 60)  # a 2.5 m fall takes ~0.75 s


# -- files, pictures, video, CLI ---------------------------------------------------------------

def _strict(text):
    return json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))


def test_results_json_is_versioned_and_complete(pilot, tmp_path):
    path = harness.write_results(pilot, tmp_path / "eval.json", checkpoint="runs/x/best",
                                 config={"lr": 3e-4})
    doc = _strict((tmp_path / "eval.json").read_text(encoding="utf-8"))
    assert path.endswith("eval.json")
    assert doc["harness_version"] == harness.HARNESS_VERSION == "1.0"
    assert doc["checkpoint"] == "runs/x/best"
    assert doc["config_hash"] == harness.config_hash({"lr": 3e-4}) != harness.config_hash({"lr": 1e-4})
    assert doc["kpis"]["grade"] == pilot.kpis["grade"]
    assert doc["kpis"]["completion_rate"] == pilot.kpis["completion_rate"]
    assert len(doc["per_gate"]) == 10 and len(doc["episodes"]) == PILOT_EPISODES
    assert doc["episodes"][0]["seed"] == 42
    assert doc["eval"]["max_steps"] == PILOT_STEPS and doc["kpis"]["benchmark"] is False
    assert dict(pilot)["kpis"] == pilot.kpis  # the trainer stores dict(result)


def test_plots_are_written(pilot, tmp_path):
    from icarus_jax.eval.plots import plot_gate_reach, plot_trajectories
    for fn, name in ((plot_trajectories, "traj.png"), (plot_gate_reach, "reach.png")):
        out = fn(pilot, str(tmp_path / name))
        with open(out, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_video_of_one_episode(pilot, tmp_path):
    if not video._can_render_here() and video.available_gl_backend() is None:
        pytest.skip("no headless OpenGL backend here (MUJOCO_GL=egl and osmesa both fail)")
    arrays = video.episode_arrays(pilot.trajectories, pilot.episodes, 0)
    arrays = {k: v[:40] if k in ("positions", "quats") else v for k, v in arrays.items()}
    out = video.write_episode_video(**arrays, path=str(tmp_path / "ep.gif"), dt_s=pilot.dt_s,
                                    size=(160, 120))
    import imageio.v3 as iio
    frames = iio.imread(out, index=None)
    assert frames.shape[0] == 20 and frames.shape[1:3] == (120, 160)
    assert frames.std() > 1.0  # not a blank picture


@pytest.mark.parametrize("argv", [
    [], ["--pilot", "scripted", "--pretrained"], ["/no/such/run"], ["--pilot", "scripted", "--episodes", "0"],
    ["--pilot", "scripted", "--video", "x.avi"], ["--pilot", "scripted", "--bogus"],
    ["--pilot", "scripted", "--course", "moon"], ["--pilot", "scripted", "--trajectories", "x.txt"],
])
def test_cli_bad_input_is_one_line_and_exit_2(argv, capsys):
    assert cli.main(argv) == 2
    out = capsys.readouterr()
    assert out.out == "" and out.err.count("\n") == 1 and "error" in out.err
    assert "Traceback" not in out.err


def test_cli_scores_the_scripted_pilot(pilot, tmp_path, capsys):
    # Same policy, parameter shapes and limits as the `pilot` fixture: no new compile.
    argv = ["--pilot", "scripted", "--episodes", str(PILOT_EPISODES), "--max-steps", str(PILOT_STEPS),
            "--json", str(tmp_path / "r.json"), "--trajectories", str(tmp_path / "t.npz")]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert pilot.kpis["grade"] in out and "completion rate" in out
    doc = _strict((tmp_path / "r.json").read_text(encoding="utf-8"))
    assert doc["kpis"]["completion_rate"] == pilot.kpis["completion_rate"]
    assert doc["config"]["policy"] == "scripted_pilot"
    assert np.load(tmp_path / "t.npz")["positions"].shape[0] == PILOT_EPISODES


def test_random_course_family_is_defined():
    assert harness.course_stage("random") == harness.RANDOM_COURSE_STAGE
    assert harness.default_seed_base("random") == harness.RANDOM_SEED_BASE == 10_000
    with pytest.raises(ValueError, match="course"):
        harness.course_stage("moon")
    assert jax.tree_util.tree_leaves(as_arrays(TRACK_ALPHA_GAINS))  # gains are a pytree of arrays
