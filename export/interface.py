"""The policy's interface as data: what a flight stack must feed in and what the four numbers mean.

Everything here is read from the modules that define it, never retyped: the observation layout
from `envs/observation.py` (its docstring table and `OBS_LAYOUT`), the action semantics from
`envs/drone.py`'s `DroneParams`, the EMA alpha and the gate time budget from the evaluation
harness's stage. `reference_constants` gives the same numbers to the NumPy reference.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

INTERFACE_FORMAT = "icarus_jax.export/1"
INTERFACE_FILE = "icarus_interface.json"
REFERENCE_TEMPLATE = Path(__file__).with_name("reference.py")
_BEGIN, _END = "# --- constants: begin ---", "# --- constants: end ---"

_ROW = re.compile(r"^\|\s*(\d+)(?:-(\d+))?\s*\|([^|]*)\|([^|]*)\|([^|]*)\|([^|]*)\|\s*$")


def _scale(text: str) -> float:
    """A table scale ('/10', '/pi', '1') as the divisor it stands for."""
    text = text.strip()
    if text.startswith("/"):
        text = text[1:].strip()
    return math.pi if text == "pi" else float(text)


def observation_layout() -> list[dict[str, Any]]:
    """One entry per group of envs/observation.py's table: name, indices, frame, units, scale."""
    from icarus_jax.envs import observation

    by_span = {span: name for name, span in observation.OBS_LAYOUT.items()}
    groups = []
    for line in (observation.__doc__ or "").splitlines():
        m = _ROW.match(line.strip())
        if not m:
            continue
        start = int(m.group(1))
        stop = (int(m.group(2)) if m.group(2) else start) + 1
        if (start, stop) not in by_span:
            raise ValueError(f"observation table row {start}-{stop - 1} is not a group of OBS_LAYOUT")
        groups.append({
            "name": by_span[(start, stop)], "start": start, "stop": stop,
            "indices": f"{start}-{stop - 1}" if stop - start > 1 else str(start),
            "description": m.group(3).strip(), "frame": m.group(4).strip(), "units": m.group(5).strip(),
            "scale": _scale(m.group(6)),
        })
    if sorted((g["start"], g["stop"]) for g in groups) != sorted(by_span):
        raise ValueError("envs/observation.py's table does not cover OBS_LAYOUT")
    return groups


def _eval_stage():
    from icarus_jax.eval.harness import GATE_TIME_BUDGET_STEPS, TRACK_ALPHA_STAGE
    return TRACK_ALPHA_STAGE, GATE_TIME_BUDGET_STEPS


def reference_constants(action_mode: str = "ctbr") -> dict[str, Any]:
    """The numbers the NumPy reference (icarus_obs.py) is written with."""
    from icarus_jax.envs import observation as ob
    from icarus_jax.envs.drone import MAX_GATES, DroneParams
    from icarus_jax.envs.env import ACTION_SIZE

    p = DroneParams()
    stage, budget = _eval_stage()
    return {
        "OBS_SIZE": ob.OBS_SIZE, "ACTION_SIZE": ACTION_SIZE, "MAX_GATES": MAX_GATES,
        "POS_SCALE_M": ob.POS_SCALE_M, "VEL_SCALE_MPS": ob.VEL_SCALE_MPS,
        "RATE_SCALE_RADPS": ob.RATE_SCALE_RADPS, "LOCAL_POS_SCALE_M": ob.LOCAL_POS_SCALE_M,
        "ALT_SCALE_M": ob.ALT_SCALE_M, "GATE_TIMER_SCALE_STEPS": ob.GATE_TIMER_SCALE_STEPS,
        "EPISODE_TIMER_SCALE_STEPS": ob.EPISODE_TIMER_SCALE_STEPS, "OBS_CLIP": ob.OBS_CLIP,
        "OBS_LAYOUT": {k: tuple(v) for k, v in ob.OBS_LAYOUT.items()},
        "GATE_TIME_BUDGET_STEPS": float(budget), "EMA_ALPHA": float(stage.action_smoothing_alpha),
        "CONTROL_RATE_HZ": 1.0 / p.control_dt_s, "CONTROL_DT_S": p.control_dt_s,
        "ACTION_MODE": str(action_mode),
        "HOVER_MOTOR_THRUST_N": p.hover_motor_thrust_n, "MAX_MOTOR_THRUST_N": p.max_motor_thrust_n,
        "MAX_BODY_RATE_RADPS": (p.max_rate_rp_radps, p.max_rate_rp_radps, p.max_rate_yaw_radps),
    }


def _thrust_points(hover: float, fmax: float) -> dict[str, float]:
    return {"-1": 0.0, "0": hover, "+1": fmax}


def action_semantics(action_mode: str) -> dict[str, Any]:
    """What each action value commands in `action_mode` ("ctbr" or "motors")."""
    from icarus_jax.envs.drone import ActionMode, DroneParams

    p = DroneParams()
    mode = ActionMode(action_mode)
    common = {
        "mode": mode.value, "size": 4, "range": [-1.0, 1.0],
        "thrust_mapping": "piecewise linear through (-1, 0 N), (0, hover), (+1, max): a zero action hovers",
        "body_frame": "x forward, y left, z up (FLU); rates are right-handed about these axes",
        "raw_vs_applied": "the policy's output is the raw action; clip it to [-1, 1] (NaN -> 0), then "
                          "smooth it with the EMA below: the smoothed action is what the drone flies",
    }
    if mode is ActionMode.CTBR:
        hover, fmax = 4 * p.hover_motor_thrust_n, 4 * p.max_motor_thrust_n
        rates = [p.max_rate_rp_radps, p.max_rate_rp_radps, p.max_rate_yaw_radps]
        return {**common, "values": [
            {"index": 0, "name": "collective_thrust", "units": "N", "at": _thrust_points(hover, fmax)},
            *({"index": i + 1, "name": n, "units": "rad/s", "mapping": "linear: rate = value * limit",
               "limit": r} for i, (n, r) in enumerate(zip(("roll_rate", "pitch_rate", "yaw_rate"), rates))),
        ], "body_rate_limits_radps": rates,
            "rate_controller": {
                "law": "torque = I * gain * (rate_cmd - rate) + rate x (I rate); motor thrusts from the "
                       "inverse allocation, each clipped to [0, max motor thrust]",
                "gain_per_s": [p.rate_gain_rp_per_s, p.rate_gain_rp_per_s, p.rate_gain_yaw_per_s],
                "inertia_kgm2": list(p.inertia_kgm2), "loop_rate_hz": 1.0 / p.physics_dt_s}}
    xy, sign = p.rotor_layout()
    names = ("front_left", "back_left", "back_right", "front_right")
    return {**common, "values": [
        {"index": i, "name": f"motor_{n}", "units": "N", "position_m": [float(x), float(y)],
         "yaw_torque_sign": float(s), "at": _thrust_points(p.hover_motor_thrust_n, p.max_motor_thrust_n)}
        for i, (n, (x, y), s) in enumerate(zip(names, xy, sign))]}


FRAMES = {
    "world": "z up; positions relative to the course start where the group says so",
    "B": "body: x forward, y left, z up",
    "gate1": "the next gate's frame: origin at its centre, x along its direction of travel, z up",
    "-": "not a vector",
}


def interface_document(meta: dict[str, Any], layers_sizes: list[int], files: dict[str, str],
                       source: str) -> dict[str, Any]:
    """The JSON written beside the exports; `source` names the policy as the user gave it."""
    from icarus_jax.envs.drone import DroneParams
    from icarus_jax.envs.stages import STAGE_SETS

    config = meta.get("config") or {}
    action_mode = config.get("action_mode", "ctbr")
    p = DroneParams()
    c = reference_constants(action_mode)
    training = STAGE_SETS.get(config.get("stages", "default"), ())
    return {
        "format": INTERFACE_FORMAT,
        "policy": {
            "source": source, "iteration": meta.get("iteration"),
            "env_steps": meta.get("env_steps"), "grade": (meta.get("kpis") or {}).get("grade"),
            "function": "action = tanh(mean(obs)): the deterministic policy, raw (before smoothing)",
            "layers": layers_sizes, "activation": "tanh", "files": files,
        },
        "control": {"rate_hz": c["CONTROL_RATE_HZ"], "dt_s": c["CONTROL_DT_S"],
                    "physics_substeps": p.substeps},
        "observation": {
            "size": c["OBS_SIZE"], "dtype": "float32",
            "encoding": "obs[group] = quantity / scale, then every value clipped to [-clip, clip]",
            "clip": c["OBS_CLIP"], "frames": FRAMES, "groups": observation_layout(),
            "gate_time_budget_steps": c["GATE_TIME_BUDGET_STEPS"],
            "episode_start": "steps = steps_since_gate = next_gate = 0, both previous actions 0, "
                             "motor thrusts at hover",
            "reference": "icarus_obs.py (NumPy): observe(...) builds it from the drone state and the course",
        },
        "action": action_semantics(action_mode),
        "smoothing": {
            "alpha": c["EMA_ALPHA"],
            "formula": "applied = alpha * raw + (1 - alpha) * previous_applied; "
                       "the first step of an episode applies raw",
            "training_stage_alphas": [s.action_smoothing_alpha for s in training],
            "evaluation": "Track Alpha harness stage",
        },
        "drone": {"mass_kg": p.mass_kg, "thrust_to_weight": p.thrust_to_weight,
                  "hover_motor_thrust_n": p.hover_motor_thrust_n,
                  "max_motor_thrust_n": p.max_motor_thrust_n, "motor_tau_s": p.motor_tau_s,
                  "arm_length_m": p.arm_length_m},
    }


def render_reference(constants: dict[str, Any], description: str) -> str:
    """icarus_obs.py: the NumPy reference (reference.py) with its constants written in as literals."""
    text = REFERENCE_TEMPLATE.read_text()
    head, rest = text.split(_BEGIN, 1)
    _, tail = rest.split(_END, 1)
    lines = [f"# {description}", "# Constants of the training code that made this policy (icarus_jax.export)."]
    lines += [f"{name} = {value!r}" for name, value in constants.items()]
    return head + "\n".join(lines) + tail
