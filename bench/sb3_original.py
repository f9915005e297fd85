"""The original stack as a baseline: SB3 PPO with the seed's PPO_KWARGS on a Gymnasium wrapper of
our racing env stepping one episode at a time on the CPU; reports env steps/s of `learn()` and of
the wrapper alone, so the ratio to the fused trainer is what the rewrite buys.

    python bench/sb3_original.py --steps 20000 --json sb3.json                  # DummyVecEnv, 1 env
    python bench/sb3_original.py --envs 10 --vec subproc --steps 40960          # the seed's 10 workers

The seed trained with 10 SubprocVecEnv workers (PyBullet) on an i7-7700K; here each worker steps a
jitted single-env `env.step` of the MJX env on the CPU and converts to numpy. Bench-only deps:
torch (CPU), stable-baselines3, gymnasium; run on a CPU machine only.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import sys
import time
from typing import Any

import numpy as np

# The seed's PPO_KWARGS, exactly.
PPO_KWARGS: dict[str, Any] = {
    "learning_rate": 3e-4, "n_steps": 2048, "batch_size": 64, "n_epochs": 10, "gamma": 0.99,
    "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.01, "policy_kwargs": {"net_arch": [256, 256]},
}


@functools.cache
def _jitted_env(stages: str, max_episode_steps: int):
    """One env and its jitted single-env reset/step per process, shared by every wrapper in it
    (so a DummyVecEnv of N envs compiles once)."""
    import jax
    from icarus_jax.envs import make_env
    from icarus_jax.envs.stages import STAGE_SETS

    cpu = jax.devices("cpu")[0]
    with jax.default_device(cpu):
        env = make_env(stages=STAGE_SETS[stages], max_episode_steps=max_episode_steps)
    return env, jax.jit(env.reset), jax.jit(env.step), cpu


def make_gym_env(stages: str = "stage0", max_episode_steps: int = 1000, seed: int = 0):
    """A `gymnasium.Env` over one episode of our env: reset/step call a jitted single-env
    `env.reset`/`env.step` on the CPU device and return numpy. The env runs one episode (it
    never resets itself): the vec env resets it, and the last observation of an episode is its own."""
    import gymnasium as gym
    import jax
    from icarus_jax.envs import OBS_SIZE

    env, reset_fn, step_fn, cpu = _jitted_env(stages, max_episode_steps)

    class RacingGymEnv(gym.Env):
        metadata = {"render_modes": ()}  # noqa: RUF012  (gymnasium's own class attribute)

        def __init__(self):
            self.env = env
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_SIZE,), np.float32)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (env.action_size,), np.float32)
            self._key = jax.device_put(jax.random.PRNGKey(seed), cpu)
            self._state = None

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            super().reset(seed=seed)
            with jax.default_device(cpu):
                if seed is not None:
                    self._key = jax.device_put(jax.random.PRNGKey(seed), cpu)
                self._key, k = jax.random.split(self._key)
                self._state = reset_fn(k)
                obs = jax.device_get(self._state.obs)
            return np.asarray(obs, np.float32), {}

        def step(self, action):
            with jax.default_device(cpu):
                self._state = step_fn(self._state, np.asarray(action, np.float32))
                s = self._state
                obs, reward, done, trunc, success, gates = jax.device_get(
                    (s.obs, s.reward, s.done, s.info["truncation"], s.info["outcome"].success,
                     s.info["outcome"].gates_passed))
            done, trunc = bool(done > 0), bool(trunc > 0)
            info: dict[str, Any] = {}
            if done:
                info = {"is_success": bool(success), "gates_passed": int(gates)}
            return np.asarray(obs, np.float32), float(reward), done and not trunc, trunc, info

    return RacingGymEnv()


def _monitored_env(rank: int, stages: str, max_episode_steps: int, seed: int):
    """A picklable env factory for SubprocVecEnv: one wrapper, one Monitor, seed + rank."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    from stable_baselines3.common.monitor import Monitor
    return Monitor(make_gym_env(stages, max_episode_steps, seed + rank), info_keywords=("gates_passed",))


def make_vec_env(n: int, kind: str, stages: str, max_episode_steps: int, seed: int):
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv
    fns = [functools.partial(_monitored_env, i, stages, max_episode_steps, seed) for i in range(n)]
    if kind == "subproc":
        # JAX runs threads: fork after importing it is unsafe, so workers are spawned.
        return SubprocVecEnv(fns, start_method="spawn")
    return DummyVecEnv(fns)


def time_raw_single(stages: str, max_episode_steps: int, seed: int, steps: int, repeats: int) -> dict:
    """Env steps/s of one wrapper with uniform random actions (resets included), compile apart."""
    env = make_gym_env(stages, max_episode_steps, seed)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    env.reset(seed=seed)
    reset_compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    env.step(env.action_space.sample())
    step_compile_s = time.perf_counter() - t0
    rates, episodes = [], 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
            if term or trunc:
                env.reset()
                episodes += 1
        rates.append(steps / (time.perf_counter() - t0))
    return {"steps_per_repeat": steps, "repeats": repeats, "env_steps_per_s": statistics.median(rates),
            "all_env_steps_per_s": rates, "reset_compile_s": reset_compile_s,
            "step_compile_s": step_compile_s, "episodes": episodes}


def time_raw_vec(vec, n: int, steps: int, repeats: int, seed: int) -> dict:
    """Env steps/s (all envs together) of the vec env SB3 will use, random actions, warm."""
    rng = np.random.default_rng(seed)
    vec.reset()
    vec.step(rng.uniform(-1, 1, (n, 4)).astype(np.float32))  # warm: every worker compiled
    per_repeat = max(1, steps // n)
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(per_repeat):
            vec.step(rng.uniform(-1, 1, (n, 4)).astype(np.float32))
        rates.append(per_repeat * n / (time.perf_counter() - t0))
    return {"steps_per_repeat": per_repeat * n, "repeats": repeats,
            "env_steps_per_s": statistics.median(rates), "all_env_steps_per_s": rates}


def time_learn(vec, n: int, steps: int, seed: int, device: str, torch_threads: int) -> dict:
    """Wall-clock of `PPO(...).learn(steps)` on a warm vec env, split into rollout and update."""
    import torch

    if torch_threads > 0:
        torch.set_num_threads(torch_threads)
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    class PhaseTimer(BaseCallback):
        def __init__(self):
            super().__init__()
            self.rollout_s, self.t = 0.0, None

        def _on_rollout_start(self) -> None:
            self.t = time.perf_counter()

        def _on_rollout_end(self) -> None:
            self.rollout_s += time.perf_counter() - self.t

        def _on_step(self) -> bool:
            return True

    t0 = time.perf_counter()
    model = PPO("MlpPolicy", vec, seed=seed, device=device, verbose=0, **PPO_KWARGS)
    build_s = time.perf_counter() - t0
    timer = PhaseTimer()
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, callback=timer)
    learn_s = time.perf_counter() - t0
    done = int(model.num_timesteps)
    eps = list(model.ep_info_buffer)
    return {
        "requested_steps": steps, "env_steps": done, "learn_s": learn_s, "build_s": build_s,
        "env_steps_per_s": done / learn_s, "rollout_s": timer.rollout_s,
        "update_s": learn_s - timer.rollout_s, "rollout_env_steps_per_s": done / max(timer.rollout_s, 1e-9),
        "torch_threads": torch.get_num_threads(), "episodes_in_buffer": len(eps),
        "mean_episode_return": float(np.mean([e["r"] for e in eps])) if eps else None,
        "mean_episode_length": float(np.mean([e["l"] for e in eps])) if eps else None,
        "mean_gates_passed": float(np.mean([e["gates_passed"] for e in eps])) if eps else None,
        "success_rate": float(np.mean(model.ep_success_buffer)) if len(model.ep_success_buffer) else None,
    }


def table(report: dict) -> str:
    r = report["results"]
    rows = [("measure", "env steps/s", "detail")]
    single = r.get("raw_single")
    if single:
        detail = (f"median of {single['repeats']} x {single['steps_per_repeat']} steps; compile "
                  f"reset {single['reset_compile_s']:.1f}s, step {single['step_compile_s']:.1f}s")
        rows.append(("wrapper alone, 1 env", f"{single['env_steps_per_s']:,.0f}", detail))
    vec = r.get("raw_vec")
    if vec:
        rows.append((f"{report['vec']} x {report['envs']} alone", f"{vec['env_steps_per_s']:,.0f}",
                     f"median of {vec['repeats']} x {vec['steps_per_repeat']} steps"))
    learn = r.get("learn")
    if learn:
        detail = (f"{learn['env_steps']:,} steps in {learn['learn_s']:.1f}s (rollout "
                  f"{learn['rollout_s']:.1f}s = {learn['rollout_env_steps_per_s']:,.0f}/s, "
                  f"update {learn['update_s']:.1f}s)")
        rows.append(("SB3 PPO learn()", f"{learn['env_steps_per_s']:,.0f}", detail))
    widths = [max(len(row[i]) for row in rows) for i in range(3)]
    lines = ["  ".join(c.ljust(w) if i != 1 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
             for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.insert(0, f"original stack on {report['host_cpu']} ({report['cpu_count']} cores): SB3 "
                    f"{report['versions'].get('stable_baselines3')}, torch {report['versions'].get('torch')}, "
                    f"{report['vec']} x {report['envs']} envs, stages {report['stages']}, torch "
                    f"threads {report['results'].get('learn', {}).get('torch_threads', '-')}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--envs", type=int, default=1, help="vec env workers (the seed used 10)")
    p.add_argument("--vec", choices=("dummy", "subproc"), default="dummy")
    p.add_argument("--steps", type=int, default=20_000, help="env steps of learn() (all envs)")
    p.add_argument("--raw-steps", type=int, default=2_000, help="env steps per raw-timing repeat")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--stages", default="stage0")
    p.add_argument("--max-episode-steps", type=int, default=1000)
    p.add_argument("--skip", default="", help="comma list of parts to skip: raw_single,raw_vec,learn")
    p.add_argument("--torch-threads", type=int, default=1,
                   help="torch intra-op threads for learn(); 0 keeps torch's default. On a 2-core "
                        "CPU torch's default spins against XLA's threads and learn() runs ~6x slower")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", metavar="OUT", default=None)
    args = p.parse_args(argv)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}

    os.environ.setdefault("JAX_PLATFORMS", "cpu")  # the original stack is CPU-only
    import gymnasium
    import jax
    import stable_baselines3
    import torch

    report = {
        "benchmark": "sb3_original", "version": 1, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "command": " ".join([sys.executable.split("/")[-1]] + sys.argv),
        "host_cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
        "versions": {"jax": jax.__version__, "stable_baselines3": stable_baselines3.__version__,
                     "torch": torch.__version__, "gymnasium": gymnasium.__version__,
                     "python": platform.python_version()},
        "ppo_kwargs": PPO_KWARGS, "envs": args.envs, "vec": args.vec, "stages": args.stages,
        "max_episode_steps": args.max_episode_steps, "results": {},
    }
    if (os.cpu_count() or 1) < args.envs:
        print(f"note: {args.envs} env workers on {os.cpu_count()} cores (the seed had 10 workers on "
              f"an i7-7700K, 4 cores / 8 threads)", flush=True)
    if "raw_single" not in skip:
        print("timing the wrapper alone ...", flush=True)
        report["results"]["raw_single"] = time_raw_single(
            args.stages, args.max_episode_steps, args.seed, args.raw_steps, args.repeats)
    if not {"raw_vec", "learn"} <= skip:
        t0 = time.perf_counter()
        vec = make_vec_env(args.envs, args.vec, args.stages, args.max_episode_steps, args.seed)
        vec.reset()
        report["results"]["vec_start_s"] = time.perf_counter() - t0  # workers up and compiled
        try:
            if "raw_vec" not in skip:
                print(f"timing {args.vec} x {args.envs} alone ...", flush=True)
                report["results"]["raw_vec"] = time_raw_vec(vec, args.envs, args.raw_steps,
                                                             args.repeats, args.seed)
            if "learn" not in skip:
                print(f"timing SB3 PPO learn({args.steps}) ...", flush=True)
                report["results"]["learn"] = time_learn(vec, args.envs, args.steps, args.seed, "cpu",
                                                       args.torch_threads)
        finally:
            vec.close()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2, default=float)
        print(f"wrote {args.json}")
    print(table(report), flush=True)
    return report


if __name__ == "__main__":
    main()
