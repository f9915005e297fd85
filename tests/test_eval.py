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
from icarus_jax.config import config_hash
from icarus_jax.eval import cli, harness, kpis, report, rollout, video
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
    return rollout.evaluate(scripted_policy, as_arrays(TRACK_ALPHA_GAINS), episodes=PILOT_EPISODES,
                            max_steps=PILOT_STEPS, trajectories=True)


TRACES = {"constant": 0}


def constant_policy(params, obs):
    """Collective `params`, zero body rates: 0 hovers (does nothing), -1 cuts the motors."""
    TRACES["constant"] += 1  # Python runs this only while JAX traces
    return jnp.stack([params, 0.0, 0.0, 0.0]) + 0.0 * obs[:4]


@pytest.fixture(scope="module")
def constant_results():
    """Hover and motors-off over all 100 Track Alpha seeds: one compile serves both."""
    compiled_before = rollout.compiled_count()
    hover = rollout.evaluate(constant_policy, jnp.float32(0.0), max_steps=CONSTANT_STEPS)
    floor = rollout.evaluate(constant_policy, jnp.float32(-1.0), max_steps=CONSTANT_STEPS)
    return {"hover": hover, "floor": floor, "traces": TRACES["constant"],
            "compiled": rollout.compiled_count() - compiled_before}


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
    before = rollout.compiled_count()
    again = rollout.evaluate(scripted_policy, faster, episodes=PILOT_EPISODES, max_steps=PILOT_STEPS,
                             trajectories=True)
    assert again.timing["compile_s"] == 0.0 and rollout.compiled_count() == before
    assert again.kpis["mean_lap_time_s"] != pilot.kpis["mean_lap_time_s"]


def test_rollout_stops_once_every_episode_has_ended_with_the_full_scans_result(pilot, constant_results):
    # Steps between checks: the largest divisor of max_steps up to 50, so no rollout overruns it.
    assert [rollout.early_exit_block(n) for n in (2000, 300, 320, 7, 97, 1)] == [50, 50, 40, 7, 1, 1]
    # The pilot fixture records trajectories, so it ran the full 300-step scan. Without recording
    # the same episodes run in blocks of 50 steps until every one has ended: the block holding the
    # last lap's end is the last one run, and every per-episode number is the full scan's.
    quick = rollout.evaluate(scripted_policy, as_arrays(TRACK_ALPHA_GAINS), episodes=PILOT_EPISODES,
                             max_steps=PILOT_STEPS)
    assert pilot.timing["steps_run"] == PILOT_STEPS
    assert pilot.episodes["completed"].all()  # every scripted lap ends, in about 225 steps
    last_end = int(pilot.episodes["steps"].max())
    assert quick.timing["steps_run"] == 50 * -(-last_end // 50) < PILOT_STEPS
    assert quick.episodes.keys() == pilot.episodes.keys()
    for name, value in pilot.episodes.items():
        np.testing.assert_array_equal(quick.episodes[name], value, err_msg=name)
    assert quick.kpis == pilot.kpis
    # Motors off: every drone falls 2.5 m to the floor in about 0.7 s (sqrt(2 x 2.5 / 9.81) s, 36
    # steps), inside the first 40-step block of a 320-step rollout. A hover never ends before the
    # 300-step gate budget, so that rollout runs to its end.
    assert constant_results["floor"].episodes["crashed"].all()
    assert int(constant_results["floor"].episodes["steps"].max()) <= 40
    assert constant_results["floor"].timing["steps_run"] == 40
    assert constant_results["hover"].timing["steps_run"] == CONSTANT_STEPS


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
    path = report.write_trajectories(pilot, tmp_path / "alpha.npz")
    saved = report.load_trajectories(path)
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
    path = report.write_results(pilot, tmp_path / "eval.json", checkpoint="runs/x/best",
                                 config={"lr": 3e-4})
    doc = _strict((tmp_path / "eval.json").read_text(encoding="utf-8"))
    assert path.endswith("eval.json")
    assert doc["harness_version"] == harness.HARNESS_VERSION == "1.0"
    assert doc["checkpoint"] == "runs/x/best"
    assert doc["config_hash"] == config_hash({"lr": 3e-4}) != config_hash({"lr": 1e-4})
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
    ["--pilot", "scripted", "--track", "moon"], ["--pilot", "scripted", "--laps", "2"],
    ["--pilot", "scripted", "--track", "figure8", "--laps", "0"],
    ["--pilot", "scripted", "--track", "figure8", "--laps", "5"],  # 40 gates: more than 32
    ["--pilot", "scripted", "--track", "figure8", "--course", "random"],
    ["--pilot", "scripted", "--seed-base", "-1"], ["--pilot", "scripted", "--seed-base", str(2**32 - 100)],
])
def test_cli_bad_input_is_one_line_and_exit_2(argv, capsys):
    assert cli.main(argv) == 2
    out = capsys.readouterr()
    assert out.out == "" and out.err.count("\n") == 1 and "error" in out.err
    assert "Traceback" not in out.err


def test_cli_pretrained_as_a_path_names_the_flag(tmp_path, monkeypatch, capsys):
    # Training names the shipped policy `--init pretrained`; scoring takes it as a flag.
    monkeypatch.chdir(tmp_path)
    assert cli.main(["pretrained"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such run directory" in err and "--pretrained" in err
    assert cli.main(["pretrainde"]) == 2
    assert "--pretrained" not in capsys.readouterr().err  # only that name gets the hint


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
    assert doc["eval"]["seed_base"] == 42 and doc["kpis"]["benchmark"] is False  # fewer steps
    # Another seed base flies other episodes through the same compiled rollout: seeds 30000 + i,
    # the first of them the episode `--seed-base 30000` would also fly first.
    assert cli.main(argv[:-4] + ["--seed-base", "30000", "--json", str(tmp_path / "s.json"),
                                 "--trajectories", str(tmp_path / "s.npz")]) == 0
    assert f"seeds 30000..{30000 + PILOT_EPISODES - 1}," in capsys.readouterr().out
    other = _strict((tmp_path / "s.json").read_text(encoding="utf-8"))
    assert other["eval"]["seed_base"] == 30000
    assert list(np.load(tmp_path / "s.npz")["seed"]) == list(range(30000, 30000 + PILOT_EPISODES))


def test_random_course_family_is_defined():
    assert harness.course_stage("random") == harness.RANDOM_COURSE_STAGE
    assert harness.default_seed_base("random") == harness.RANDOM_SEED_BASE == 10_000
    with pytest.raises(ValueError, match="course"):
        harness.course_stage("moon")
    assert jax.tree_util.tree_leaves(as_arrays(TRACK_ALPHA_GAINS))  # gains are a pytree of arrays


def test_cli_course_choices_are_the_harness_families():
    assert cli.COURSES == harness.COURSES == ("track_alpha", "random", "random_max")


def test_max_randomization_family_draws_extreme_dynamics_and_full_wind():
    # The same 64 held-out seeds in both families: same courses, dynamics and wind at the limits.
    stage = harness.course_stage("random_max")
    assert stage == harness.RANDOM_COURSE_STAGE and harness.default_seed_base("random_max") == 10_000
    assert stage.dynamics_noise == pytest.approx(0.1) and stage.wind_max_mps == pytest.approx(3.0)
    keys = jax.vmap(jax.random.PRNGKey)(10_000 + jnp.arange(64, dtype=jnp.uint32))
    envs = {c: harness.make_eval_env(c) for c in ("random", "random_max")}
    drawn = jax.jit(lambda k: {c: jax.vmap(e.reset)(k).info["race"] for c, e in envs.items()})(keys)  # one compile
    ordinary, extreme = drawn["random"], drawn["random_max"]
    for field in ("pos", "yaw", "size", "start_pos", "start_yaw"):
        np.testing.assert_array_equal(np.asarray(getattr(extreme.course, field)),
                                      np.asarray(getattr(ordinary.course, field)), err_msg=field)
    for name in ("mass", "thrust", "drag"):
        x, x_ordinary = np.asarray(getattr(extreme.dyn, name)), np.asarray(getattr(ordinary.dyn, name))
        assert np.all(np.abs(x_ordinary - 1.0) < 0.1)  # the ordinary draw is inside the range ...
        np.testing.assert_allclose(np.abs(x - 1.0), 0.1, atol=1e-6)  # ... this one at its ends,
        np.testing.assert_array_equal(np.sign(x - 1.0), np.sign(x_ordinary - 1.0))  # on its side
    signs = np.stack([np.sign(np.asarray(getattr(extreme.dyn, n)) - 1.0) for n in ("mass", "thrust", "drag")], -1)
    assert len({tuple(s) for s in signs}) == 8  # every corner of the range occurs
    wind, wind_ordinary = np.asarray(extreme.wind_mean), np.asarray(ordinary.wind_mean)
    np.testing.assert_allclose(np.linalg.norm(wind, axis=-1), 3.0, atol=1e-5)  # at the limit
    assert np.all(np.linalg.norm(wind_ordinary, axis=-1) <= 0.7 * 3.0 + 1e-5)  # vs up to 0.7 x
    cosine = np.sum(wind * wind_ordinary, -1) / (3.0 * np.linalg.norm(wind_ordinary, axis=-1))
    np.testing.assert_allclose(cosine, 1.0, atol=1e-5)  # in the drawn direction
    assert np.all(wind[:, 2] == 0.0)


# -- checkpoint selection on validation episodes ----------------------------------------------------

def test_limits_fraction_moves_that_share_of_training_starts_to_the_stages_limits():
    # Training's block draws of the last stage's courses, 2,000 starts: with limits_fraction f, a
    # share f of them (binomial: 4 sigma is 0.041 at f = 0.3) gets random_max's conditions, the
    # rest is the ordinary draw number for number, and every course is the same.
    from icarus_jax.envs.env import RacingEnv
    stage = harness.course_stage("random")
    keys = jax.random.split(jax.random.PRNGKey(7), 2000)
    envs = {f: RacingEnv(stages=(stage,), limits_fraction=f) for f in (0.0, 0.3, 1.0)}
    drawn = jax.jit(lambda k: {f: jax.vmap(e.reset)(k).info["race"] for f, e in envs.items()})(keys)
    base, some, every = drawn[0.0], drawn[0.3], drawn[1.0]
    for race in (some, every):
        np.testing.assert_array_equal(np.asarray(race.course.pos), np.asarray(base.course.pos))
    mass0, wind0 = np.asarray(base.dyn.mass), np.asarray(base.wind_mean)
    assert np.all(np.abs(mass0 - 1.0) < 0.1) and np.all(np.linalg.norm(wind0, axis=-1) <= 0.7 * 3.0 + 1e-5)
    for name in ("mass", "thrust", "drag"):
        x, x0 = np.asarray(getattr(every.dyn, name)), np.asarray(getattr(base.dyn, name))
        np.testing.assert_allclose(np.abs(x - 1.0), 0.1, atol=1e-6)
        np.testing.assert_array_equal(np.sign(x - 1.0), np.sign(x0 - 1.0))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(every.wind_mean), axis=-1), 3.0, rtol=1e-5)
    moved = np.abs(np.asarray(some.dyn.mass) - 1.0) > 0.1 - 1e-6
    assert abs(moved.mean() - 0.3) < 0.041
    np.testing.assert_array_equal(np.asarray(some.dyn.mass)[moved], np.asarray(every.dyn.mass)[moved])
    np.testing.assert_array_equal(np.asarray(some.wind_mean)[moved], np.asarray(every.wind_mean)[moved])
    np.testing.assert_array_equal(np.asarray(some.dyn.thrust)[~moved], np.asarray(base.dyn.thrust)[~moved])
    np.testing.assert_array_equal(np.asarray(some.wind_mean)[~moved], wind0[~moved])
    with pytest.raises(ValueError, match="limits_fraction"):
        RacingEnv(stages=(stage,), limits_fraction=1.5)


def test_validation_seeds_are_disjoint_from_benchmark_and_held_out():
    from icarus_jax.eval import selection
    n = 10_000  # TrainConfig's largest eval_episodes
    sets = selection.validation_sets(n)
    assert [s.course for s in sets] == ["track_alpha", "random"]
    taken = {s.course: set(range(s.seed_base, s.seed_base + s.episodes)) for s in sets}
    benchmark = set(range(harness.SEED_BASE, harness.SEED_BASE + n))
    held_out = set(range(harness.RANDOM_SEED_BASE, harness.RANDOM_SEED_BASE + n))
    assert not taken["track_alpha"] & benchmark
    assert not taken["random"] & held_out and not taken["random"] & benchmark


def test_selection_ranks_validation_kpis_not_the_benchmark():
    from icarus_jax.eval.selection import selection_key

    def kpis(letter, completion, lap):
        return {"grade": SEED_GRADES[letter], "completion_rate": completion, "mean_lap_time_s": lap}
    good_on_benchmark = {"kpis": kpis("S", 1.0, 3.5), "validation": {"kpis": kpis("C", 0.3, 6.0)}}
    good_on_validation = {"kpis": kpis("C", 0.3, 6.0), "validation": {"kpis": kpis("S", 0.95, 4.0)}}
    assert selection_key(good_on_validation) < selection_key(good_on_benchmark)
    # Without a validation section (a custom evaluator, an older best/eval.json): its own KPIs.
    assert selection_key({"kpis": kpis("A", 0.8, 5.0)}) == rank_key(kpis("A", 0.8, 5.0))


def test_reliability_bench_picks_best_at_a_sparser_cadence_as_training_would():
    # bench.reliability's counterfactual: of evaluations at iterations 50, 100, ..., 300 only
    # multiples of 200 and the last (300) would have run every 200 iterations.
    from bench.reliability import best_at_cadence

    def doc(iteration, letter, completion, lap):
        k = {"grade": SEED_GRADES[letter], "completion_rate": completion, "mean_lap_time_s": lap}
        return {"iteration": iteration, "kpis": {**k, "mean_lap_time_s": lap + 1.0}, "validation": {"kpis": k}}
    evals = [doc(50, "C", 0.3, 6.0), doc(100, "S", 1.0, 4.0), doc(150, "A", 0.9, 5.0),
             doc(200, "B", 0.7, 5.5), doc(250, "S", 1.0, 3.9), doc(300, "B", 0.7, 5.5)]
    assert best_at_cadence(evals, 50)["iteration"] == 250  # every one kept: the fastest S
    assert best_at_cadence(evals, 100)["iteration"] == 100  # 100, 200, 300: the S at 100
    assert best_at_cadence(evals, 200)["iteration"] == 200  # 200 and the last tie at B: the first
    assert best_at_cadence(evals, 1000)["iteration"] == 300  # only the last
    assert best_at_cadence([], 200) is None


def test_pooled_validation_kpis_by_hand(pilot, constant_results):
    from icarus_jax.eval.selection import pooled_kpis
    floor = constant_results["floor"]  # 100 crashes
    pooled = pooled_kpis([pilot, floor])
    n_done = int(pilot.episodes["completed"].sum())
    n_crash = int(pilot.episodes["crashed"].sum()) + 100
    assert pooled["episodes"] == PILOT_EPISODES + 100
    assert pooled["completion_rate"] == n_done / 108 and pooled["crash_rate"] == n_crash / 108
    assert pooled["grade"] == grade(n_done / 108, n_crash / 108)
    assert pooled["mean_lap_time_s"] == pilot.kpis["mean_lap_time_s"]  # Track Alpha's own laps


def test_periodic_evaluation_records_benchmark_and_validation(constant_results, monkeypatch):
    from icarus_jax.eval import selection
    # What the trainer's evaluator asks the harness for, answered with the hover (all time out)
    # and motors-off (all crash) results: no new compile.
    calls = []

    def fake_evaluate(policy_fn, params, *, episodes, course="track_alpha", seed_base=None,
                      action_mode="ctbr", max_steps=harness.MAX_STEPS):
        calls.append((course, seed_base, episodes, max_steps))
        return constant_results["hover" if seed_base in (None, 100_000) else "floor"]

    monkeypatch.setattr(rollout, "evaluate", fake_evaluate)
    doc = selection.evaluate_for_selection(constant_policy, jnp.float32(0.0), episodes=100)
    assert calls == [("track_alpha", None, 100, 2000), ("track_alpha", 100_000, 100, 2000),
                     ("random", 200_000, 100, 2000)]
    assert doc["kpis"] == constant_results["hover"].kpis  # the benchmark's document, as before
    assert doc["harness_version"] == "1.0" and doc["eval"]["seed_base"] == 42
    val = doc["validation"]
    assert [(s["course"], s["seeds"]) for s in val["sets"]] == [
        ("track_alpha", "100000..100099"), ("random", "200000..200099")]
    assert val["sets"][1]["kpis"] == constant_results["floor"].kpis
    # Pooled: 100 time-outs and 100 crashes.
    assert val["kpis"]["episodes"] == 200
    assert (val["kpis"]["completion_rate"], val["kpis"]["crash_rate"], val["kpis"]["timeout_rate"]) == (0.0, 0.5, 0.5)
    assert val["kpis"]["grade"] == SEED_GRADES["D"] and val["kpis"]["mean_lap_time_s"] is None
    assert selection.selection_key(doc) == rank_key(val["kpis"])
    json.dumps(doc)  # JSON-ready as the trainer writes it


# -- other tracks --------------------------------------------------------------------------------

def test_cli_bad_track_file_is_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    for text, fragment in (("name = 'x'\n[start\n", "not valid TOML"),
                           ("name = 'x'\n[start]\npos = [0, 0, 2]\nyaw_deg = 0\n[[gates]]\n"
                            "pos = [5, 0, 0.3]\nyaw_deg = 0\nsize_m = 1.2\n", "under the floor")):
        bad.write_text(text)
        assert cli.main(["--pilot", "scripted", "--track", str(bad)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and fragment in err and str(bad) in err and "Traceback" not in err


def _raw_two_laps(gate_step, completed):
    """The rollout's arrays for episodes of a 2-lap race of 3 gates (6 race gates, 10 slots)."""
    e = len(gate_step)
    steps = np.pad(np.asarray(gate_step), ((0, 0), (0, 4)), constant_values=-1)
    return {"completed": np.asarray(completed), "crashed": ~np.asarray(completed), "n_gates": np.full(e, 6),
            "gates_reached": (steps >= 0).sum(1), "gate_step": steps, "gate_speed": np.where(steps >= 0, 5.0, 0.0),
            "final_pos": np.zeros((e, 3)) + [0.0, 0.0, 0.01], "bounds_lo": np.full((e, 3), -10.0),
            "bounds_hi": np.full((e, 3), 10.0), "jerk_mean": np.zeros(e), "jerk_max": np.zeros(e),
            "steps": steps.max(1), "episode_return": np.zeros(e), "gate_pos": np.zeros((e, 10, 3)),
            "gate_yaw": np.zeros((e, 10)), "gate_size": np.ones((e, 10)), "start_pos": np.zeros((e, 3)),
            "start_yaw": np.zeros(e)}


def test_a_two_lap_race_needs_twice_the_gates_and_times_each_lap():
    from icarus_jax.envs.tracks import parse_track
    track = parse_track({"name": "tri", "laps": 2, "start": {"pos": [0.0, -5.0, 2.0], "yaw_deg": 90.0},
                         "gates": [{"pos": [0.0, 0.0, 2.0], "yaw_deg": 90.0, "size_m": 1.2},
                                   {"pos": [5.0, 5.0, 2.0], "yaw_deg": 0.0, "size_m": 1.2},
                                   {"pos": [10.0, 0.0, 2.0], "yaw_deg": -90.0, "size_m": 1.2}]})
    # episode 0 finishes both laps (gates at steps 50, 100, 150 | 210, 260, 300); episode 1 stops
    # after lap 1 and one gate of lap 2: one lap timed, no race time, not complete.
    raw = _raw_two_laps([[50, 100, 150, 210, 260, 300], [60, 110, 170, 230, -1, -1]], [True, False])
    r = kpis.summarize(raw, course=track, seed_base=42, max_steps=800, dt_s=0.02, timing={})
    ep, k = r.episodes, r.kpis
    np.testing.assert_allclose(ep["lap_times_s"][0], [3.0, 3.0])  # 150 steps, then 300 - 150
    np.testing.assert_allclose(ep["lap_times_s"][1], [3.4, np.nan])
    assert k["laps"] == 2 and k["mean_race_time_s"] == pytest.approx(6.0)
    assert k["mean_lap_time_s"] == pytest.approx(3.0) and k["mean_lap_times_s"] == pytest.approx([3.0, 3.0])
    assert k["completion_rate"] == 0.5 and ep["gates_reached"].tolist() == [6, 4]
    assert r.per_gate["reach_rate"].tolist() == [1.0, 1.0, 1.0, 1.0, 0.5, 0.5]  # 6 race gates
    # the bound beside them, per lap and for the race
    assert 0 < k["lap_time_bound_s"] < 3.0 and len(k["lap_times_bound_s"]) == 2
    assert k["race_time_bound_s"] == pytest.approx(sum(k["lap_times_bound_s"]))
    assert k["lap_time_bound_s"] == pytest.approx(k["race_time_bound_s"] / 2)
    assert k["benchmark"] is False and r.track["laps"] == 2 and r.track["gates_per_lap"] == 3
    doc = _strict(json.dumps(report.results_dict(r)))
    assert doc["episodes"][1]["lap_times_s"] == [3.4, None]
    assert doc["eval"]["track"]["hash"] == r.track["hash"] and doc["eval"]["stage"]["layout"] == "track"


TRACK_32 = """name = "octagon"
laps = 4
[start]
pos = [7.391, -3.061, 2.5]
yaw_deg = 67.5
""" + "".join(f"[[gates]]\npos = [{8 * math.cos(a):.4f}, {8 * math.sin(a):.4f}, 2.5]\nyaw_deg = {math.degrees(a) + 90:.2f}\n"
              "size_m = 1.2\n" for a in np.arange(8) * math.pi / 4)


def test_cli_scores_the_scripted_pilot_on_a_32_gate_track_file(tmp_path, capsys):
    # 8 gates on Track Alpha's circle, 4 laps: 32 race gates, each lap timed, beside the bound
    path = tmp_path / "octagon.toml"
    path.write_text(TRACK_32)
    argv = ["--pilot", "scripted", "--track", str(path), "--episodes", "2", "--max-steps", "1200",
            "--json", str(tmp_path / "r.json")]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "octagon (8 gates x 4 laps" in out and "lap time bound" in out and "not the benchmark" in out
    doc = _strict((tmp_path / "r.json").read_text(encoding="utf-8"))
    k = doc["kpis"]
    assert doc["harness_version"] == "1.0" and k["benchmark"] is False
    assert doc["eval"]["track"]["name"] == "octagon" and len(doc["eval"]["track"]["hash"]) == 16
    assert doc["eval"]["max_steps"] == 1200 and len(doc["per_gate"]) == 32
    assert k["completion_rate"] == 1.0, k
    for e in doc["episodes"]:
        assert e["gates_reached"] == 32 and len(e["lap_times_s"]) == 4
        assert e["lap_time_s"] == pytest.approx(sum(e["lap_times_s"]) / 4, abs=1e-6)
        assert all(t > k["lap_time_bound_s"] * 0.9 for t in e["lap_times_s"])
    assert 1.0 < k["lap_time_bound_s"] < k["mean_lap_time_s"]
    assert k["laps"] == 4 and len(k["lap_times_bound_s"]) == 4


def test_benchmark_hashes_are_harness_1_0s():
    # The values the harness-1.0 code gave (also stored in docs/track_alpha_eval.json): refactors
    # that rename stage fields must not move them, or stored results stop matching.
    from icarus_jax.eval.harness import harness_hash

    assert harness_hash("track_alpha") == "c7c063b96336afd4"
    assert harness_hash("random") == "3d957299853203e9"
    assert harness_hash("random_max") == "a44d73eca36193f1"


def test_the_periodic_evaluator_compiles_after_its_signal_and_side_by_side(monkeypatch):
    # Its rollouts stood in for by two toy kept programs that record their compile's thread; the
    # real rollouts' compile is what the training runs exercise.
    import dataclasses
    import threading

    from icarus_jax import program_cache
    from icarus_jax.config import PRESETS
    from icarus_jax.program_cache import CachedProgram
    from icarus_jax.train.evaluator import PeriodicEvaluator

    monkeypatch.setattr(program_cache, "cache_dir", lambda: None)
    threads = []

    class Toy(CachedProgram):
        def compiled(self, *args_like):
            threads.append(threading.current_thread().name)
            return super().compiled(*args_like)

    def make(parallel, after=None, fn=lambda params, seeds: params["w"] * seeds):
        evaluator = PeriodicEvaluator(dataclasses.replace(PRESETS["smoke"], eval_episodes=2))
        evaluator._rollouts = {name: Toy(fn, f"toy{i}", None, False) for i, name in enumerate(evaluator._rollouts)}
        evaluator.compile_async({"w": jnp.zeros(2)}, after=after, parallel=parallel)
        return evaluator

    signal = threading.Event()
    waiting = make(parallel=True, after=signal)
    waiting._thread.join(timeout=0.5)
    assert waiting._thread.is_alive() and threads == []  # nothing compiles before the signal
    assert not waiting.ready()  # the loop would not start an evaluation ahead of a chunk yet
    signal.set()
    waiting.wait()
    assert waiting._compiled is not None and waiting.compile_s > 0 and waiting.ready()
    assert len(threads) == 2 and len(set(threads)) == 2  # one thread per rollout
    threads.clear()
    one = make(parallel=False)
    one.wait()
    assert threads == ["icarus-eval-compile"] * 2  # one after the other on the evaluator's thread
    np.testing.assert_array_equal(np.asarray(next(iter(one._compiled.values()))({"w": jnp.full(2, 3.0)}, one.seeds)),
                                  3.0 * np.asarray(one.seeds))
    # A rollout that cannot compile: its error comes out of `wait`, in the caller's thread.
    def broken(params, seeds):
        raise ValueError("no such rollout")
    with pytest.raises(ValueError, match="no such rollout"):
        make(parallel=True, fn=broken).wait()
