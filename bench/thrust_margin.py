"""How much of the drone's thrust a policy uses while it races: where its laps leave time.

    python -m bench.thrust_margin                       # the shipped policy on Track Alpha
    python -m bench.thrust_margin RUN/best OTHER/best --track figure8

Each policy flies the benchmark's episodes with their trajectories recorded. From the positions
(finite differences at the control rate) the thrust the centre of mass needed follows from
x'' = f - g z - drag(v) / m, with the drone's own drag; the table gives it as a share of the most
the motors give (thrust_to_weight x g), with the speed and the body's tilt from vertical, over
every control step after the first half second of each episode that completed the course.
Track Alpha's point-mass bound flies the 8 m circle at full thrust; `circle speed at median use`
is the speed the same circle allows with the policy's median share of thrust (drag-free, as the
bound). With `--collective-offset D` the policy's collective-thrust action is raised by D (of
its [-1, 1] range, clipped) at every step: whether more thrust asked of the same policy flies faster
laps, or the policy takes it back. Not a test: a reading of where a policy's margin is.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Any

import numpy as np

from bench.common import print_table, write_json
from icarus_jax.envs.course import TRACK_ALPHA_RADIUS_M
from icarus_jax.envs.drone import GRAVITY_MPS2, DroneParams

SKIP_S = 0.5  # the launch from rest is not racing


def thrust_use(positions: np.ndarray, quats: np.ndarray, steps: int, dt: float,
               params: DroneParams = DroneParams()) -> dict[str, np.ndarray]:
    """Per control step (after the first, before the last) of one episode: the share of the most
    thrust that its motion needed, its speed (m/s) and the body z axis's tilt from vertical (deg)."""
    pos = positions[: steps + 1]
    v = np.diff(pos, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    v_mid = 0.5 * (v[1:] + v[:-1])
    speed = np.linalg.norm(v_mid, axis=1)
    drag = params.drag_per_speed(speed)[:, None] * v_mid / params.mass_kg
    needed = a + np.array([0.0, 0.0, GRAVITY_MPS2]) + drag
    w, x, y, z = quats[1:steps].T  # MuJoCo's (w, x, y, z)
    body_z_up = 1.0 - 2.0 * (x * x + y * y)
    return {"use": np.linalg.norm(needed, axis=1) / (params.thrust_to_weight * GRAVITY_MPS2),
            "speed": speed, "tilt": np.degrees(np.arccos(np.clip(body_z_up, -1.0, 1.0)))}


def circle_speed(use: float, params: DroneParams = DroneParams(), radius_m: float = TRACK_ALPHA_RADIUS_M) -> float:
    """Steady speed on a level circle with `use` of the most thrust: v^2 / R is the drone's largest
    level acceleration with that thrust (`DroneParams.max_accel_mps2`); 0 where it cannot hover."""
    limited = dataclasses.replace(params, thrust_to_weight=use * params.thrust_to_weight)
    return math.sqrt(limited.max_accel_mps2 * radius_m) if limited.thrust_to_weight > 1.0 else 0.0


@dataclasses.dataclass(frozen=True)
class CollectiveOffset:
    """A policy function whose collective-thrust action (action 0) is raised by `offset`; hashable
    and equal for equal parts, as the evaluator's cache needs."""

    policy_fn: Any
    offset: float

    def __call__(self, params, obs):
        import jax.numpy as jnp

        action = self.policy_fn(params, obs)
        return action.at[0].set(jnp.clip(action[0] + self.offset, -1.0, 1.0))


def measure(path: str, track: str, episodes: int, offset: float = 0.0) -> dict:
    from icarus_jax.eval.rollout import evaluate
    from icarus_jax.train.policy import load_policy

    policy_fn, params, meta = load_policy(path)
    if offset:
        policy_fn = CollectiveOffset(policy_fn, offset)
    result = evaluate(policy_fn, params, episodes=episodes, course=track, trajectories=True,
                      action_mode=meta.get("action_mode", "ctbr"))
    traj = np.asarray(result.trajectories)  # (E, T + 1, 7)
    ep = result.episodes
    skip = int(round(SKIP_S / result.dt_s))
    parts = [thrust_use(traj[e, :, :3], traj[e, :, 3:7], int(ep["steps"][e]), result.dt_s)
             for e in range(traj.shape[0]) if ep["completed"][e]]
    if not parts:
        return {"policy": path, "track": track, "offset": offset, "completed": 0.0}
    cat = {k: np.concatenate([p[k][skip:] for p in parts]) for k in parts[0]}
    use = cat["use"]
    return {"policy": path, "track": track, "offset": offset, "completed": float(np.mean(ep["completed"])),
            "mean lap s": result.kpis["mean_lap_time_s"], "bound s": result.kpis.get("lap_time_bound_s"),
            "use median": float(np.median(use)), "use p90": float(np.percentile(use, 90)),
            "time above 0.9": float(np.mean(use > 0.9)),
            "speed median": float(np.median(cat["speed"])), "speed p90": float(np.percentile(cat["speed"], 90)),
            "tilt median deg": float(np.median(cat["tilt"])),
            "circle speed at median use": circle_speed(float(np.median(use))),
            "circle speed at full thrust": circle_speed(1.0)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policies", nargs="*", help="policy folders or runs (default: the shipped policy)")
    p.add_argument("--track", default="track_alpha")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--collective-offset", type=float, nargs="+", default=[0.0],
                   help="raise the collective-thrust action by each of these (one row per policy and offset)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    from icarus_jax.runtime import configure
    configure()
    if not args.policies:
        from icarus_jax.train.policy import pretrained_path
        args.policies = [str(pretrained_path())]
    rows = [measure(path, args.track, args.episodes, offset)
            for path in args.policies for offset in args.collective_offset]
    print_table(rows, list(max(rows, key=len)))
    write_json(args.json, {"bench": "thrust_margin", "args": vars(args), "rows": rows})


if __name__ == "__main__":
    main()
