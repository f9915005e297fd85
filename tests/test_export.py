"""`python -m icarus_jax.export`: ONNX and C against the JAX policy, the NumPy observation builder
and EMA against the env, the interface JSON against the drone's constants, and bad input.

The observations come from real episodes: the shipped policy flies 8 envs of the default
training env (stages 0, 1, 2 with auto-reset) for 125 steps, recorded once per session.
"""

from __future__ import annotations

import ast
import ctypes
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icarus_jax.train.policy import pretrained_path
from icarus_jax.envs.drone import DroneParams
from icarus_jax.envs.observation import OBS_LAYOUT
from icarus_jax.envs.stages import DEFAULT_STAGES
from icarus_jax.envs.wrappers import POOL_KEY, AutoResetWrapper
from icarus_jax.export import cli, interface, weights

ROOT = Path(__file__).resolve().parents[1]
N_ENVS, N_STEPS = 8, 125  # 1,000 observations
SPEED_PROGRESS = 0.5
TOL = 1e-5
C_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-O2"]


@pytest.fixture(scope="module")
def policy():
    return weights.load(pretrained_path())


@pytest.fixture(scope="module")
def flights(env, policy):
    """Per step, (T, B, ...): the observation the policy saw and its action, and the env's state
    after the step (after any auto-reset) with the observation the env built from that state."""
    policy_fn, params, _ = policy
    act = jax.vmap(policy_fn, in_axes=(None, 0))
    batch = AutoResetWrapper(env, pool_size=N_ENVS)
    step = batch.step

    @jax.jit
    def fly(params, keys, stages):
        # Episodes of stages 0, 1, 2 side by side; finished ones restart from a stage-2 pool.
        pooled = batch.refresh(batch.reset(keys, 0, SPEED_PROGRESS), 2, SPEED_PROGRESS)
        mixed = jax.vmap(env.reset, in_axes=(0, 0, None))(keys, stages, SPEED_PROGRESS)
        state = mixed.replace(info={**mixed.info, "final_obs": mixed.obs, POOL_KEY: pooled.info[POOL_KEY]})

        def body(s, _):
            seen, before = s.obs, s.info["race"]
            raw = act(params, seen)
            s = step(s, raw)
            race, qpos, qvel = s.info["race"], s.pipeline_state.qpos, s.pipeline_state.qvel
            return s, dict(
                seen=seen, raw=raw, first=before.steps == 0, prev_applied_in=before.prev_applied,
                obs=s.obs, done=s.done, pos=qpos[:, :3], quat=qpos[:, 3:7], vel=qvel[:, :3],
                body_rate=qvel[:, 3:6], gate_pos=race.course.pos, gate_yaw=race.course.yaw,
                gate_size=race.course.size, n_gates=race.course.n_gates, start_pos=race.course.start_pos,
                next_gate=race.gates_passed, prev_raw=race.prev_raw, prev_applied=race.prev_applied,
                motor_thrust=race.motor_thrust, steps_since_gate=race.steps_since_gate,
                steps=race.steps, stage=race.episode_stage)

        return jax.lax.scan(body, state, None, length=N_STEPS)[1]

    keys = jax.random.split(jax.random.PRNGKey(18), N_ENVS)
    stages = jnp.arange(N_ENVS, dtype=jnp.int32) % 3
    return {k: np.asarray(v) for k, v in jax.device_get(fly(params, keys, stages)).items()}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The shipped policy exported once, to ONNX and C, by the CLI itself."""
    out = tmp_path_factory.mktemp("export")
    argv = ["--pretrained", "--onnx", str(out / "policy.onnx"), "--c", str(out / "policy_c")]
    assert cli.main(argv) == 0
    return out


@pytest.fixture(scope="module")
def c_library(exported, tmp_path_factory):
    """The exported C compiled with the system compiler: (object file, ctypes library)."""
    cc = "cc" if subprocess.run(["which", "cc"], capture_output=True).returncode == 0 else "gcc"
    build = tmp_path_factory.mktemp("c_build")
    src = exported / "policy_c" / "icarus_policy.c"
    obj, lib = build / "icarus_policy.o", build / "libicarus_policy.so"
    subprocess.run([cc, *C_FLAGS, "-fPIC", "-c", str(src), "-o", str(obj)], check=True)
    subprocess.run([cc, "-shared", str(obj), "-o", str(lib), "-lm"], check=True)
    return obj, ctypes.CDLL(str(lib))


def _load_reference(path: Path):
    spec = importlib.util.spec_from_file_location("icarus_obs_under_test", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_flights_are_real_episodes(flights):
    # Laps end and restart, gates are passed, every stage flies: the inputs are not one hover.
    # Every stage-0 race (envs 0, 3, 6: three straight gates) ends within the 2.5 s and restarts.
    assert (flights["done"].sum(axis=0)[0::3] >= 1).all(), flights["done"].sum(axis=0)
    assert flights["next_gate"].max() >= 3
    assert set(np.unique(flights["stage"])) == {0, 1, 2}
    assert flights["seen"].reshape(-1, 73).shape == (1000, 73)


def test_onnx_matches_jax_policy(exported, flights):
    from icarus_jax.export.onnx_model import run_onnx

    model = (exported / "policy.onnx").read_bytes()
    obs = flights["seen"].reshape(-1, 73)
    diff = np.abs(run_onnx(model, obs) - flights["raw"].reshape(-1, 4))
    assert diff.max() <= TOL, diff.max()
    assert run_onnx(model, obs[:1]).shape == (1, 4)  # any batch size, one observation onboard
    import onnxruntime as ort
    meta = ort.InferenceSession(model, providers=["CPUExecutionProvider"]).get_modelmeta().custom_metadata_map
    assert meta["action_mode"] == "ctbr" and meta["icarus_interface"] == interface.INTERFACE_FILE


def test_onnx_export_leaves_this_process_jax_alone(exported):
    # jax2onnx replaces jax.numpy functions when it loads (jnp.cumsum(x, 0) then fails); the
    # conversion runs in a child process so that the env keeps working here after an export.
    assert "jax2onnx" not in sys.modules
    np.testing.assert_allclose(np.asarray(jnp.cumsum(jnp.ones((2, 3)), 0)), [[1, 1, 1], [2, 2, 2]])


def test_c_matches_jax_policy(c_library, flights):
    _, lib = c_library
    lib.icarus_policy.argtypes = [np.ctypeslib.ndpointer(np.float32, flags="C"),
                                  np.ctypeslib.ndpointer(np.float32, flags="C")]
    lib.icarus_policy.restype = None
    obs = np.ascontiguousarray(flights["seen"].reshape(-1, 73), np.float32)
    actions = np.zeros((len(obs), 4), np.float32)
    for i in range(len(obs)):
        lib.icarus_policy(obs[i], actions[i])
    diff = np.abs(actions - flights["raw"].reshape(-1, 4))
    assert diff.max() <= TOL, diff.max()


def test_c_needs_no_library_but_tanhf(c_library):
    obj, _ = c_library
    undefined = subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True, check=True).stdout.split()
    symbols = {s for s in undefined if s != "U"}
    assert symbols and symbols <= {"tanhf", "expf"}, symbols  # no malloc, no stdio, no other libm


def test_c_source_is_one_function_with_static_weights(exported):
    src = (exported / "policy_c" / "icarus_policy.c").read_text()
    header = (exported / "policy_c" / "icarus_policy.h").read_text()
    assert "void icarus_policy(const float obs[ICARUS_OBS_SIZE], float action[ICARUS_ACTION_SIZE]);" in header
    assert "#define ICARUS_OBS_SIZE 73" in header and "#define ICARUS_ACTION_SIZE 4" in header
    assert src.count("static const float icarus_w") == 3 and "malloc" not in src
    assert "static const float icarus_w1[256 * 256]" in src


def test_numpy_reference_matches_env_observation(exported, flights):
    for folder in (exported, exported / "policy_c"):
        path = folder / cli.REFERENCE_FILE
        imported = {alias.name.split(".")[0] for node in ast.walk(ast.parse(path.read_text()))
                    if isinstance(node, (ast.Import, ast.ImportFrom))
                    for alias in (node.names if isinstance(node, ast.Import) else [ast.alias(node.module)])}
        assert imported == {"numpy"}, imported  # no JAX, nothing of icarus_jax
    ref = _load_reference(exported / "policy_c" / cli.REFERENCE_FILE)
    fmax = DroneParams().max_motor_thrust_n
    worst, checked = 0.0, 0
    for t in range(N_STEPS):
        for b in range(N_ENVS):
            r = {k: v[t, b] for k, v in flights.items()}
            stage = DEFAULT_STAGES[int(r["stage"])]  # the scheduled budget at SPEED_PROGRESS
            budget = stage.gate_time_budget_entry + (
                stage.gate_time_budget_target - stage.gate_time_budget_entry) * SPEED_PROGRESS
            obs = ref.observe(
                pos=r["pos"], vel=r["vel"], rot=ref.quat_to_rot(r["quat"]), body_rate=r["body_rate"],
                gate_pos=r["gate_pos"], gate_yaw=r["gate_yaw"], gate_size=r["gate_size"],
                n_gates=r["n_gates"], start_pos=r["start_pos"], next_gate=r["next_gate"],
                prev_raw_action=r["prev_raw"], prev_applied_action=r["prev_applied"],
                motor_thrust_frac=r["motor_thrust"] / fmax, steps_since_gate=r["steps_since_gate"],
                steps=r["steps"], gate_time_budget=budget)
            assert obs.dtype == np.float32 and obs.shape == (73,)
            worst = max(worst, float(np.max(np.abs(obs - r["obs"]))))
            checked += 1
    assert checked == 1000 and worst <= TOL, worst


def test_numpy_ema_and_episode_match_env(exported, flights):
    ref = _load_reference(exported / cli.REFERENCE_FILE)
    running = flights["done"] == 0  # after a reset the env's filter state starts over
    for t, b in zip(*np.nonzero(running)):
        raw, applied = ref.ema(flights["raw"][t, b], flights["prev_applied_in"][t, b], bool(flights["first"][t, b]))
        np.testing.assert_allclose(applied, flights["prev_applied"][t, b], atol=1e-6)
        np.testing.assert_allclose(raw, flights["prev_raw"][t, b], atol=0)
    # Replay env 0's first episode through Episode: the same counters and filter state each step.
    episode = ref.Episode()
    for t in range(int(np.argmax(flights["done"][:, 0])) if flights["done"][:, 0].any() else N_STEPS):
        before = episode.next_gate
        episode.smooth(flights["raw"][t, 0])
        episode.advance(passed_gate=flights["next_gate"][t, 0] > before)
        kept = episode.inputs()
        assert kept["steps"] == flights["steps"][t, 0]
        assert kept["steps_since_gate"] == flights["steps_since_gate"][t, 0]
        assert kept["next_gate"] == flights["next_gate"][t, 0]
        np.testing.assert_allclose(kept["prev_applied_action"], flights["prev_applied"][t, 0], atol=1e-6)
    assert episode.steps > 50 and episode.next_gate >= 1


def test_interface_json_describes_layout_and_actions(exported):
    doc = json.loads((exported / "policy_c" / interface.INTERFACE_FILE).read_text())
    beside_onnx = json.loads((exported / interface.INTERFACE_FILE).read_text())
    assert beside_onnx["policy"]["files"]["onnx"] == "policy.onnx"
    groups = doc["observation"]["groups"]
    assert {g["name"]: (g["start"], g["stop"]) for g in groups} == OBS_LAYOUT
    assert [g["start"] for g in groups] == sorted(g["start"] for g in groups) and groups[-1]["stop"] == 73
    assert {g["frame"] for g in groups} <= set(doc["observation"]["frames"])
    scale = {g["name"]: g["scale"] for g in groups}
    units = {g["name"]: g["units"] for g in groups}
    # The module's table, read by hand: metres /10, angles /pi, timers /300 and /1000 steps.
    assert scale["position"] == 10 and units["position"] == "m"
    assert scale["euler"] == pytest.approx(np.pi) and units["euler"] == "rad"
    assert scale["body_rate"] == 10 and units["body_rate"] == "rad/s"
    assert scale["gate1_local_pos"] == 5 and scale["gate_timer"] == 300 and scale["episode_timer"] == 1000
    assert scale["gate1_normal"] == 1 and scale["prev_applied_action"] == 1
    assert doc["observation"]["clip"] == 10 and doc["observation"]["gate_time_budget_steps"] == 300
    # ctbr: 0.8 kg at thrust-to-weight 4 -> hover 0.8 * 9.81 = 7.848 N, max 4x that; 8/8/3 rad/s.
    action = doc["action"]
    assert action["mode"] == "ctbr"
    thrust = action["values"][0]
    assert thrust["name"] == "collective_thrust" and thrust["units"] == "N"
    assert thrust["at"] == pytest.approx({"-1": 0.0, "0": 7.848, "+1": 31.392})
    assert action["body_rate_limits_radps"] == [8.0, 8.0, 3.0]
    assert [v["limit"] for v in action["values"][1:]] == [8.0, 8.0, 3.0]
    assert doc["smoothing"]["alpha"] == 0.5 and doc["control"]["rate_hz"] == 50.0
    assert doc["policy"]["layers"] == [73, 256, 256, 4]


def test_thrust_mapping_of_the_reference_matches_the_drone(exported):
    from icarus_jax.envs.drone import _thrust_from_action

    ref = _load_reference(exported / cli.REFERENCE_FILE)
    p = DroneParams()
    a = np.linspace(-1.0, 1.0, 41)
    drone = np.asarray(_thrust_from_action(jnp.asarray(a), 4 * p.hover_motor_thrust_n, 4 * p.max_motor_thrust_n))
    np.testing.assert_allclose([ref.ctbr_command([v, 0, 0, 0])[0] for v in a], drone, rtol=1e-6)
    thrust, rates = ref.ctbr_command([0.0, 1.0, -0.5, 1.0])
    assert thrust == pytest.approx(7.848) and rates == pytest.approx([8.0, -4.0, 3.0])
    assert ref.motor_command([-1.0, 0.0, 1.0, 0.5]) == pytest.approx([0.0, 1.962, 7.848, 4.905])


def test_motor_mode_semantics():
    doc = interface.action_semantics("motors")
    assert [v["name"] for v in doc["values"]] == ["motor_front_left", "motor_back_left",
                                                  "motor_back_right", "motor_front_right"]
    assert doc["values"][0]["at"] == pytest.approx({"-1": 0.0, "0": 1.962, "+1": 7.848})


# -- bad input: one line, exit status 2 --------------------------------------------------------


def _one_line_error(capsys, argv) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_pretrained_as_a_path_names_the_flag(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    err = _one_line_error(capsys, ["pretrained", "--c", str(tmp_path / "c")])
    assert "no such run directory" in err and "--pretrained" in err


def test_folder_without_policy(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    err = _one_line_error(capsys, [str(tmp_path / "empty"), "--c", str(tmp_path / "out")])
    assert "empty" in err and "policy" in err
    assert not (tmp_path / "out").exists()


def test_unknown_format_and_unwritable_outputs(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert "unknown format" in _one_line_error(capsys, ["--pretrained", "--onnx", str(tmp_path / "p.tflite")])
    assert "is a file" in _one_line_error(capsys, ["--pretrained", "--c", str(tmp_path / "file" / "out")])
    assert "is a file" in _one_line_error(capsys, ["--pretrained", "--c", str(tmp_path / "file")])
    assert "nothing to write" in _one_line_error(capsys, ["--pretrained"])
    assert "exactly one" in _one_line_error(capsys, [str(tmp_path), "--pretrained", "--c", str(tmp_path)])
    blocked = tmp_path / "blocked"
    (blocked / "icarus_policy.c").mkdir(parents=True)  # the write itself fails
    assert "cannot write" in _one_line_error(capsys, ["--pretrained", "--c", str(blocked)])


def test_module_entry_point_writes_and_prints_only_what_it_wrote(tmp_path):
    run = subprocess.run([sys.executable, "-m", "icarus_jax.export", "--pretrained", "--c", str(tmp_path)],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    # MJX's two Warp-absent lines are dropped, as in train and eval: only the files are listed.
    names = ["icarus_policy.h", "icarus_policy.c", "icarus_interface.json", "icarus_obs.py"]
    assert run.stdout.splitlines() == [f"wrote {tmp_path / n} ({(tmp_path / n).stat().st_size} bytes)"
                                       for n in names], run.stdout
    assert "Failed to import" not in run.stderr


def test_module_entry_point_from_the_checkout():
    run = subprocess.run([sys.executable, "-m", "icarus_jax.export", "--pretrained", "--onnx", "policy.txt"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and run.stderr.count("\n") == 1, run.stderr
    assert run.stderr.startswith("python -m icarus_jax.export: error:") and "unknown format" in run.stderr
