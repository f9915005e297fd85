"""How often a stage is promoted by chance before it is learned, under the seed's rule (a
100-episode window tested at every env step) and the batch-independent one (a window of at least
num_envs outcomes, tested once per iteration), on synthetic outcome streams run through the real
`update_curriculum`.

    python -m bench.promotion_rule [--envs 256,2048,8192] [--success 0.7] [--iterations 40]

Each env ends an episode with probability 1/episode_steps per step, a success with probability
`--success`; the threshold is the default stages' 0.8. Prints premature promotions per million
env steps for each rule and batch size (the curriculum starts over after each one).
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from icarus_jax.envs.curriculum import init_curriculum, update_curriculum, widen_windows
from icarus_jax.envs.stages import DEFAULT_STAGES, stack_stages

UNROLL = 32


def premature_promotions(rule: str, num_envs: int, iterations: int, success: float, episode_steps: int,
                         seed: int = 0) -> int:
    table = stack_stages(DEFAULT_STAGES[:2])
    if rule == "iteration":
        table = widen_windows(table, num_envs)
    rng = np.random.default_rng(seed)
    shape = (iterations, UNROLL, num_envs)
    done = rng.random(shape) < 1.0 / episode_steps
    wins = rng.random(shape) < success
    if rule == "iteration":  # one test per iteration over its outcomes in time order
        done, wins = done.reshape(iterations, 1, -1), wins.reshape(iterations, 1, -1)

    @jax.jit
    def count(done, wins):
        def body(carry, x):
            state, n = carry
            state = update_curriculum(state, table, *x)
            promoted = state.stage > 0
            fresh = init_curriculum(table)
            state = jax.tree_util.tree_map(lambda a, b: jnp.where(promoted, a, b), fresh, state)
            return (state, n + promoted.astype(jnp.int32)), None
        flat = (done.reshape((-1,) + done.shape[2:]), wins.reshape((-1,) + wins.shape[2:]))
        return jax.lax.scan(body, (init_curriculum(table), jnp.zeros((), jnp.int32)), flat)[0][1]

    return int(count(jnp.asarray(done), jnp.asarray(wins)))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", default="256,2048,8192")
    p.add_argument("--success", type=float, default=0.7)
    p.add_argument("--iterations", type=int, default=40)
    p.add_argument("--episode-steps", type=int, default=100)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    rows = []
    for n in (int(x) for x in args.envs.split(",")):
        steps = args.iterations * UNROLL * n
        row = {"num_envs": n, "env_steps": steps, "success": args.success}
        for rule in ("step", "iteration"):
            k = premature_promotions(rule, n, args.iterations, args.success, args.episode_steps)
            row[f"{rule}_promotions"] = k
            row[f"{rule}_per_million_steps"] = k / steps * 1e6
        rows.append(row)
        print(f"{n:>6} envs, {steps / 1e6:6.2f}M env steps at true success {args.success}: "
              f"seed's rule {row['step_promotions']:>4} premature promotions "
              f"({row['step_per_million_steps']:.2f}/M steps), per-iteration rule {row['iteration_promotions']:>4}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
