"""Track files: the parser against hand-written files, every error case, the built-in tracks'
geometry worked by hand, and a hand-flown path through each built-in track (and a multi-lap race)
fed through the env's own gate-passage checks."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icarus_jax.envs.course import course_events, track_alpha
from icarus_jax.envs.drone import MAX_GATES
from icarus_jax.envs.tracks import (
    BUILTIN_TRACKS, MAX_RACE_GATES, TrackError, is_track_alpha, load_track, parse_track, to_course, track_stage)

RADIUS_M = 0.12  # the drone's collision radius

EXAMPLE_TOML = """
name = "my_track"
laps = 2
[start]
pos = [0.0, -8.0, 2.5]
yaw_deg = 90.0
[noise]
pos_xy_m = 0.2
wind_mps = 1.5
[[gates]]
pos = [0.0, -2.0, 2.5]
yaw_deg = 90.0
size_m = 1.2
[[gates]]
pos = [6.0, 2.0, 3.0]
yaw_deg = 0
size_m = 1.0
"""


def _write(tmp_path, text: str, name: str = "t.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _example_dict() -> dict:
    return {"name": "my_track", "laps": 2, "start": {"pos": [0.0, -8.0, 2.5], "yaw_deg": 90.0},
            "noise": {"pos_xy_m": 0.2, "wind_mps": 1.5},
            "gates": [{"pos": [0.0, -2.0, 2.5], "yaw_deg": 90.0, "size_m": 1.2},
                      {"pos": [6.0, 2.0, 3.0], "yaw_deg": 0, "size_m": 1.0}]}


# -- parsing ---------------------------------------------------------------------------------

def test_toml_and_json_files_read_alike(tmp_path):
    from_toml = load_track(_write(tmp_path, EXAMPLE_TOML))
    from_json = load_track(_write(tmp_path, json.dumps(_example_dict()), "t.json"))
    assert from_toml.name == "my_track" and from_toml.laps == 2
    assert from_toml.start_pos == (0.0, -8.0, 2.5) and from_toml.start_yaw_deg == 90.0
    assert [g.pos for g in from_toml.gates] == [(0.0, -2.0, 2.5), (6.0, 2.0, 3.0)]
    assert [g.size_m for g in from_toml.gates] == [1.2, 1.0]
    assert from_toml.noise.pos_xy_m == 0.2 and from_toml.noise.wind_mps == 1.5
    assert from_toml.noise.yaw_deg == 0.0  # absent noise keys are 0
    assert from_toml.noise.as_stage_fields()["wind_max_mps"] == 1.5
    for field in ("name", "laps", "start_pos", "start_yaw_deg", "gates", "noise"):
        assert getattr(from_toml, field) == getattr(from_json, field)


def test_laps_default_to_one():
    data = _example_dict()
    del data["laps"]
    assert parse_track(data).laps == 1


def _modified(change):
    data = _example_dict()
    change(data)
    return data


ERRORS = {  # name -> (a change to the example, a fragment the message must contain)
    "unknown top key": (lambda d: d.update(lapz=3), "unknown key 'lapz'"),
    "unknown start key": (lambda d: d["start"].update(yaw=1.0), "start: unknown key 'yaw'"),
    "unknown gate key": (lambda d: d["gates"][1].update(colour="red"), "gate 2: unknown key 'colour'"),
    "unknown noise key": (lambda d: d["noise"].update(pos_m=0.1), "noise: unknown key 'pos_m'"),
    "missing start": (lambda d: d.pop("start"), "missing key 'start'"),
    "missing gate size": (lambda d: d["gates"][1].pop("size_m"), "gate 2: missing key 'size_m'"),
    "no gates": (lambda d: d.update(gates=[]), "gates: a non-empty list"),
    "gates not a list": (lambda d: d.update(gates={"pos": [1, 2, 3]}), "gates: a non-empty list"),
    "pos of two": (lambda d: d["gates"][0].update(pos=[1.0, 2.0]), "gate 1: pos"),
    "pos of strings": (lambda d: d["start"].update(pos=["0", "0", "2"]), "start.pos"),
    "yaw a string": (lambda d: d["gates"][0].update(yaw_deg="90"), "gate 1: yaw_deg"),
    "size not finite": (lambda d: d["gates"][0].update(size_m=float("nan")), "gate 1: size_m"),
    "laps a float": (lambda d: d.update(laps=2.0), "laps"),
    "laps a bool": (lambda d: d.update(laps=True), "laps"),
    "name a number": (lambda d: d.update(name=3), "name"),
    "laps 0": (lambda d: d.update(laps=0), "laps: 0 must be >= 1"),
    "too many gates": (lambda d: d.update(laps=17), f"= 34 gates in the race, more than {MAX_RACE_GATES}"),
    "size too small": (lambda d: d["gates"][0].update(size_m=0.3), "gate 1: size_m 0.3 is outside"),
    "size too large": (lambda d: d["gates"][0].update(size_m=5.0), "gate 1: size_m 5 is outside"),
    "noise shrinks gate": (lambda d: d["noise"].update(size_m=0.6), "gate 2: size_m 1 less noise.size_m"),
    "noise negative": (lambda d: d["noise"].update(yaw_deg=-5.0), "noise.yaw_deg: -5 must be in"),
    "noise too large": (lambda d: d["noise"].update(wind_mps=40.0), "noise.wind_mps: 40 must be in"),
    # the frame of a 1.2 m gate at 0.6 m reaches 0.6 - 0.6 - 0.08 < 0
    "gate under floor": (lambda d: d["gates"][0].update(pos=[0.0, -2.0, 0.6]), "gate 1: pos z 0.6 m puts the frame under the floor"),
    "noise under floor": (lambda d: d["noise"].update(pos_z_m=2.0), "gate 1: pos z 2.5 m puts the frame under the floor"),
    "gate far out": (lambda d: d["gates"][1].update(pos=[150.0, 2.0, 3.0]), "gate 2: pos [150.0, 2.0, 3.0] puts the frame outside"),
    "gate too high": (lambda d: d["gates"][1].update(pos=[6.0, 2.0, 29.8]), "gate 2: pos z 29.8 m puts the frame above"),
    "start too low": (lambda d: d["start"].update(pos=[0.0, -8.0, 0.2]), "start.pos [0.0, -8.0, 0.2]"),
    "start in a gate": (lambda d: d["start"].update(pos=[0.0, -2.5, 2.5]), "start.pos is 0.50 m from gate 1"),
    "centres too close": (lambda d: d["gates"][1].update(pos=[0.5, -1.5, 2.5]), "gates 1 and 2 overlap: centres 0.71 m apart"),
    # A small gate on the corner of a big one: centres 2.12 m apart (more than the half sizes,
    # 1.75 m), but the small gate's frame (x within +-0.33 m) crosses the big one's (x = 0 +-
    # 0.025 m, y and z within 1.58 m of its centre).
    "frames intersect": (lambda d: d.update(gates=[
        {"pos": [0.0, 0.0, 2.0], "yaw_deg": 0.0, "size_m": 3.0},
        {"pos": [0.0, 1.5, 3.5], "yaw_deg": 90.0, "size_m": 0.5}]), "gates 1 and 2 overlap: their frames intersect"),
}


@pytest.mark.parametrize("case", sorted(ERRORS))
def test_each_bad_input_is_one_line_naming_the_file_and_the_problem(tmp_path, case):
    change, fragment = ERRORS[case]
    path = _write(tmp_path, json.dumps(_modified(change)), "bad.json")
    with pytest.raises(TrackError) as err:
        load_track(path)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: ")
    assert fragment in message, message


def test_the_frame_check_passes_the_same_gates_apart():
    # The "frames intersect" pair with the small gate moved 0.5 m clear of the big one's plane.
    data = _modified(lambda d: d.update(gates=[
        {"pos": [0.0, 0.0, 2.0], "yaw_deg": 0.0, "size_m": 3.0},
        {"pos": [0.5, 1.5, 3.5], "yaw_deg": 90.0, "size_m": 0.5}]))
    assert len(parse_track(data).gates) == 2


@pytest.mark.parametrize("text, fragment", [
    ("name = 'x'\n[start\npos = [0, 0, 1]", "not valid TOML"),
    ("name = 'x'\nlaps = 1\nlaps = 2\n", "not valid TOML"),  # duplicate key
])
def test_malformed_toml(tmp_path, text, fragment):
    path = _write(tmp_path, text)
    with pytest.raises(TrackError, match=fragment) as err:
        load_track(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_malformed_json_wrong_suffix_and_unknown_name(tmp_path):
    with pytest.raises(TrackError, match="not valid JSON"):
        load_track(_write(tmp_path, '{"name": "x",', "t.json"))
    with pytest.raises(TrackError, match="ends in .toml or .json"):
        load_track(_write(tmp_path, EXAMPLE_TOML, "t.yaml"))
    with pytest.raises(TrackError, match="neither a built-in track"):
        load_track("no_such_track")
    with pytest.raises(TrackError, match="must be a table"):
        parse_track([1, 2, 3])


# -- laps, and the Course --------------------------------------------------------------------

def test_laps_repeat_the_gate_sequence():
    track = load_track("track_alpha").with_laps(3)
    pos, yaw, size = track.race_gates()
    assert track.n_race_gates == 30 and pos.shape == (30, 3)
    one_lap = np.array([g.pos for g in track.gates])
    for lap in range(3):
        np.testing.assert_array_equal(pos[10 * lap:10 * (lap + 1)], one_lap)
    np.testing.assert_allclose(yaw[25], math.radians(track.gates[5].yaw_deg))
    with pytest.raises(TrackError, match="30 gates in the race"):
        to_course(track)  # more than this run's MAX_GATES slots
    with pytest.raises(TrackError, match="laps = 40 gates in the race, more than 32"):
        track.with_laps(4)
    with pytest.raises(TrackError, match="laps: 0 must be >= 1"):
        track.with_laps(0)


def test_to_course_pads_and_parks():
    track = parse_track(_example_dict())  # 2 gates x 2 laps
    course = to_course(track)
    assert int(course.n_gates) == 4
    pos = np.asarray(course.pos)
    np.testing.assert_allclose(pos[:4], [[0, -2, 2.5], [6, 2, 3], [0, -2, 2.5], [6, 2, 3]], atol=1e-6)
    assert np.all(pos[4:, 2] < 0)  # unused slots parked under the floor
    np.testing.assert_allclose(np.asarray(course.yaw)[:4], np.deg2rad([90, 0, 90, 0]), atol=1e-6)
    np.testing.assert_allclose(float(course.start_yaw), math.pi / 2, atol=1e-6)
    # the flight box: the gates' and start's extent plus the course margins
    np.testing.assert_allclose(np.asarray(course.bounds_lo), [-6.0, -14.0, -3.5], atol=1e-5)
    np.testing.assert_allclose(np.asarray(course.bounds_hi), [12.0, 8.0, 9.0], atol=1e-5)


def test_track_alpha_is_defined_once():
    # envs.course.track_alpha() is the one definition: the built-in file races its exact float32
    # numbers, and the harness's benchmark env draws its gates (computed inside jit, where XLA's
    # cosines may round differently: within 4e-6 m) with only the start varying.
    from icarus_jax.eval import harness
    seed = track_alpha()
    ours = to_course(load_track("track_alpha"))
    for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(seed)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert harness.resolve_course(load_track("track_alpha")) == "track_alpha"
    assert harness.harness_hash(load_track("track_alpha")) == harness.harness_hash("track_alpha")
    env = harness.make_eval_env("track_alpha")
    drawn = jax.jit(lambda key: env.start(key, 0))(jax.random.PRNGKey(42)).race.course
    for field in ("pos", "yaw", "size", "n_gates"):
        np.testing.assert_allclose(np.asarray(getattr(drawn, field)), np.asarray(getattr(seed, field)), atol=1e-5)
    assert 0 < np.abs(np.asarray(drawn.start_pos) - np.asarray(seed.start_pos)).max() <= 0.2
    # a second lap, another name or a moved gate is another track
    assert not is_track_alpha(load_track("track_alpha").with_laps(2))
    alpha = load_track("track_alpha")
    gates = list(alpha.gates)
    gates[3] = dataclasses.replace(gates[3], pos=(gates[3].pos[0], gates[3].pos[1], 2.6))
    moved = dataclasses.replace(alpha, gates=tuple(gates))
    assert is_track_alpha(alpha) and not is_track_alpha(moved) and harness.resolve_course(moved) is moved


def test_builtin_track_alpha_is_the_seed_track_gate_for_gate():
    ours, seed = to_course(load_track("track_alpha")), track_alpha()
    # within float32 rounding: the seed's course computes its cosines in float32 (3e-6 m off)
    for field in ("pos", "size", "n_gates", "start_pos", "bounds_lo", "bounds_hi"):
        np.testing.assert_allclose(np.asarray(getattr(ours, field)), np.asarray(getattr(seed, field)),
                                   atol=1e-5, err_msg=field)
    for field in ("yaw", "start_yaw"):  # the same directions, whatever the turn count
        diff = np.asarray(getattr(ours, field)) - np.asarray(getattr(seed, field))
        np.testing.assert_allclose(np.angle(np.exp(1j * diff)), 0.0, atol=1e-6, err_msg=field)


# -- the built-in tracks ---------------------------------------------------------------------

def _closed_lap(track) -> np.ndarray:
    points = np.array([g.pos for g in track.gates])
    return np.vstack([points, points[:1]])


@pytest.mark.parametrize("name", BUILTIN_TRACKS)
def test_builtin_tracks_are_raceable_circuits(name):
    track = load_track(name)
    assert track.name == name and track.laps == 1 and len(track.gates) <= MAX_GATES
    # gates 4-10 m apart, around the closed circuit (so that any number of laps races alike)
    gaps = np.linalg.norm(np.diff(_closed_lap(track), axis=0), axis=1)
    assert np.all((gaps >= 4.0) & (gaps <= 10.0)), gaps
    # every gate faces along the way from the gate before it to the gate after it (within 50 deg)
    pts = _closed_lap(track)[:-1]
    for i, g in enumerate(track.gates):
        chord = pts[(i + 1) % len(pts)] - pts[i - 1]
        heading = math.degrees(math.atan2(chord[1], chord[0]))
        assert abs((g.yaw_deg - heading + 180) % 360 - 180) < 50, (i, g.yaw_deg, heading)
    assert track.with_laps(3).n_race_gates == 3 * len(track.gates)


def _segments_cross(p, q, a, b) -> bool:
    """Whether 2-D segments p-q and a-b cross at a point inside both (orientation test)."""
    def side(o, s, t):
        return np.sign((s[0] - o[0]) * (t[1] - o[1]) - (s[1] - o[1]) * (t[0] - o[0]))
    return side(p, q, a) * side(p, q, b) < 0 and side(a, b, p) * side(a, b, q) < 0


def test_figure8_crosses_itself():
    lap = _closed_lap(load_track("figure8"))[:, :2]
    segments = list(zip(lap[:-1], lap[1:]))
    crossings = [(i, j) for i in range(len(segments)) for j in range(i + 2, len(segments))
                 if _segments_cross(*segments[i], *segments[j])]
    # gate 4 -> gate 5 crosses gate 8 -> gate 1 (at the origin), and nothing else crosses
    assert crossings == [(3, 7)]


def test_split_s_drops_two_metres_between_gates():
    lap = _closed_lap(load_track("split_s"))
    dz = np.diff(lap[:, 2])
    assert dz.min() <= -2.0  # the split-S, between gates 7 and 8
    assert lap[:, 2].max() - lap[:, 2].min() >= 4.0  # from the low straight to the high one


def test_slalom_tight_has_narrow_gates():
    assert {g.size_m for g in load_track("slalom_tight").gates} == {0.8}


# -- a hand-flown path through the env's own gate checks --------------------------------------

N_POINTS = 1500  # every flight is resampled to this many points: one compile for all


def _hermite_path(track) -> np.ndarray:
    """Through the start and every race gate's centre along its yaw, cubic Hermite between them."""
    pos, yaw, _ = track.race_gates()
    points = np.vstack([track.start_pos, pos])
    headings = np.concatenate([[math.radians(track.start_yaw_deg)], yaw])
    tangents = np.stack([np.cos(headings), np.sin(headings), np.zeros_like(headings)], -1)
    s = np.linspace(0, 1, 200, endpoint=False)[:, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    path = []
    for i in range(len(points) - 1):
        length = np.linalg.norm(points[i + 1] - points[i])
        path.append(h00 * points[i] + h10 * length * tangents[i] + h01 * points[i + 1]
                    + h11 * length * tangents[i + 1])
    path = np.vstack(path + [points[-1:] + 0.5 * tangents[-1:]])  # through the last gate
    # resample to N_POINTS by arc length (steps of a few cm, never exactly on a gate plane)
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    at = np.linspace(0, arc[-1], N_POINTS) + 1e-4
    return np.stack([np.interp(at, arc, path[:, k]) for k in range(3)], -1)


@pytest.fixture(scope="module")
def fly():
    def body(course, next_gate, seg):
        ev = course_events(course, next_gate, seg[0], seg[1], RADIUS_M)
        return next_gate + ev.passed_next.astype(jnp.int32), (
            ev.passed_next, ev.crashed_frame | ev.crashed_floor | ev.out_of_bounds)

    @jax.jit
    def run(course, points):
        return jax.lax.scan(lambda g, seg: body(course, g, seg), jnp.int32(0), (points[:-1], points[1:]))

    def fly(track, max_gates=MAX_GATES):
        final, (passed, crashed) = run(to_course(track, max_gates), jnp.asarray(_hermite_path(track), jnp.float32))
        return int(final), np.asarray(passed), np.asarray(crashed)
    return fly


@pytest.mark.parametrize("name", BUILTIN_TRACKS)
def test_a_hand_flown_path_passes_every_builtin_gate_in_order(fly, name):
    track = load_track(name)
    n_passed, passed, crashed = fly(track)
    assert n_passed == len(track.gates) and passed.sum() == len(track.gates)
    assert not crashed.any(), np.flatnonzero(crashed)[:5]


def test_a_multi_lap_race_counts_every_lap(fly):
    data = _modified(lambda d: d.update(laps=3, gates=[
        {"pos": [4.0, 0.0, 2.0], "yaw_deg": 90.0, "size_m": 1.2},
        {"pos": [-2.0, 3.5, 2.0], "yaw_deg": 210.0, "size_m": 1.2},
        {"pos": [-2.0, -3.5, 2.0], "yaw_deg": -30.0, "size_m": 1.2}],
        start={"pos": [2.0, -4.0, 2.0], "yaw_deg": 60.0}))
    track = parse_track(data)
    n_passed, passed, crashed = fly(track)
    assert n_passed == 9 and not crashed.any()
    # the first lap alone is three gates: the same path stops counting after them
    n_one, _, _ = fly(track.with_laps(1))
    assert n_one == 3


def test_a_32_gate_race_is_flown_through_32_slots(fly):
    # 16 gates on a circle of radius 12 m, twice round: the longest race an env holds
    gates = [{"pos": [12 * math.cos(a), 12 * math.sin(a), 2.5], "yaw_deg": math.degrees(a) + 90, "size_m": 1.2}
             for a in np.arange(16) * 2 * math.pi / 16]
    a0 = -math.pi / 16
    track = parse_track({"name": "sixteen", "laps": 2, "gates": gates,
                         "start": {"pos": [12 * math.cos(a0), 12 * math.sin(a0), 2.5], "yaw_deg": math.degrees(a0) + 90}})
    assert track.n_race_gates == MAX_RACE_GATES == 32
    n_passed, passed, crashed = fly(track, max_gates=32)
    assert n_passed == 32 and passed.sum() == 32 and not crashed.any()


def test_each_reset_draws_the_track_anew_and_every_lap_alike():
    from icarus_jax.envs.env import make_env
    from icarus_jax.envs.stages import DEFAULT_STAGES
    track = load_track("figure8").with_laps(2)  # noise: gates +-0.2 m (z +-0.1), yaw +-5 deg
    stage = track_stage(track, DEFAULT_STAGES[-1])
    assert (stage.layout, stage.n_gates, stage.pos_noise_xy, stage.yaw_noise_deg) == ("track", 16, 0.2, 5.0)
    env = make_env(stages=DEFAULT_STAGES + (stage,), track=track)
    assert env.max_gates == 16
    start = jax.jit(jax.vmap(lambda k: env.start(k, 3)))(jax.random.split(jax.random.PRNGKey(0), 64))
    course = start.race.course
    pos, yaw = np.asarray(course.pos), np.asarray(course.yaw)
    nominal, nominal_yaw, _ = track.race_gates()
    offset = pos - nominal[None]
    assert np.abs(offset[..., :2]).max() <= 0.2 + 1e-5 and np.abs(offset[..., 2]).max() <= 0.1 + 1e-5
    assert offset[..., :2].std() > 0.05  # really noisy, and different per reset
    wrapped = np.angle(np.exp(1j * (yaw - nominal_yaw[None])))
    assert np.abs(wrapped).max() <= math.radians(5.0) + 1e-5 and wrapped.std() > 0.01
    np.testing.assert_array_equal(pos[:, :8], pos[:, 8:])  # one physical gate: the same in each lap
    np.testing.assert_array_equal(yaw[:, :8], yaw[:, 8:])
    assert np.all(np.asarray(course.n_gates) == 16)
    # the start: the file's, +-0.2 m and +-5 deg
    assert np.abs(np.asarray(course.start_pos) - np.array(track.start_pos)).max() <= 0.2 + 1e-5
    heading = np.angle(np.exp(1j * (np.asarray(course.start_yaw) - math.radians(track.start_yaw_deg))))
    assert np.abs(heading).max() <= math.radians(5.0) + 1e-5 and heading.std() > 0.01
    with pytest.raises(ValueError, match="races a track"):
        make_env(stages=(stage,))


def test_train_cli_bad_track_is_one_line_and_exit_2(tmp_path, capsys):
    from icarus_jax.train import cli as train_cli
    bad = _write(tmp_path, EXAMPLE_TOML.replace("size_m = 1.0", "size_m = 9.0"))
    assert train_cli.main(["--track", str(bad), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "track=" in err and "gate 2: size_m 9" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_the_documented_example_track_file_is_valid():
    import pathlib
    from icarus_jax.envs.tracks import tomllib  # tomli below Python 3.11
    text = (pathlib.Path(__file__).parents[1] / "docs" / "tracks.md").read_text(encoding="utf-8")
    block = text.split("```toml\n# my_track.toml", 1)[1].split("```", 1)[0].split("\n", 1)[1]
    track = parse_track(tomllib.loads(block), source="docs/tracks.md")
    assert (track.name, track.laps, len(track.gates), track.n_race_gates) == ("my_track", 2, 4, 8)
    assert track.noise.pos_xy_m == 0.2 and track.gates[2].size_m == 1.0
