"""The weighted mean of several policies' parameters, written as one policy folder (a "model soup").

    python -m bench.soup OUT RUN_A/best RUN_B/policy=2 ...     # weights default to 1
    python -m bench.soup OUT --greedy RUN_A/best RUN_B/policy ...  # choose the ingredients on selection courses

Fine-tunes of one parent policy stay close enough in parameter space that their mean is a policy
too, and often one that flies better than the average of its ingredients (Wortsman et al. 2022,
"Model soups"; the shipped policy's entry in BENCHMARKS.md measures it on held-out courses). Every
policy must have the same networks (widths and action mode); the weights are normalized. OUT gets
the first policy's config and, in its policy.json, each ingredient's path, normalized weight and
parameter checksum. Not a test and not a training step: a tool for choosing what to ship.

`--greedy` chooses which of the policies go in ("greedy soup", the paper's recipe): each policy is
flown on the selection courses (`--episodes` of the `random` and the `random_max` family from seed
`--seed-base`, 30000 by default: seeds that training, validation and the held-out tests never use),
the policies are taken in order of their `random_max` completion (ties in the order given), and
each is added to the uniform mean if the mean then completes at least `--min-random` and
`--min-random-max` of those courses and flies a shorter mean lap on `random` than without it (the
first that meets the floors is taken whatever its lap). Every step's scores go into policy.json.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

from icarus_jax.errors import CliError, OneLineParser, run_cli
from icarus_jax.eval.cli import check_seed_base

PROG = "python -m bench.soup"


def parse_ingredient(text: str) -> tuple[str, float]:
    """'PATH' or 'PATH=WEIGHT' -> (path, weight); a weight must be a number > 0."""
    path, sep, weight = text.rpartition("=")
    if not sep or not path:
        return text, 1.0
    try:
        value = float(weight)
    except ValueError:
        raise CliError(f"{text!r}: the weight after '=' must be a number > 0") from None
    if not value > 0:
        raise CliError(f"{text!r}: the weight after '=' must be a number > 0")
    return path, value


def weighted_mean(params: list, weights: list[float]):
    """The mean of parameter trees, leaf by leaf, with `weights` (which sum to 1)."""
    import jax
    return jax.tree_util.tree_map(lambda *xs: sum(w * x for w, x in zip(weights, xs)), *params)


@dataclasses.dataclass(frozen=True)
class Ingredients:
    """Policies read once: their parameter trees, the first one's config, and per policy its path
    and parameter checksum."""
    params: list
    config: Any
    provenance: list[dict]

    def only(self, indices: list[int]) -> "Ingredients":
        return Ingredients([self.params[i] for i in indices], self.config, [self.provenance[i] for i in indices])


def load_ingredients(paths: list[str]) -> Ingredients:
    """The policies at `paths`, refused unless they share one network (`NETWORK_FIELDS`)."""
    from icarus_jax.checkpoint import CheckpointError
    from icarus_jax.config import TrainConfig
    from icarus_jax.train.policy import NETWORK_FIELDS, POLICY_PARAMS, load_policy
    from icarus_jax.runfiles import file_digest

    if not paths:
        raise CliError("name at least one policy")
    loaded, provenance, first = [], [], None
    for path in paths:
        try:
            _, params, meta = load_policy(path)
        except CheckpointError as err:
            raise CliError(str(err)) from None
        config = TrainConfig.from_json(meta["config"])
        if first is None:
            first = (path, config)
        for field in NETWORK_FIELDS:
            if getattr(config, field) != getattr(first[1], field):
                raise CliError(f"{path}: {field}={getattr(config, field)!r}, but {first[0]} has "
                               f"{field}={getattr(first[1], field)!r}: a soup needs one network")
        loaded.append(params)
        provenance.append({"policy": str(path),
                           "params_sha256": file_digest(Path(meta["directory"]) / POLICY_PARAMS)[1]})
    return Ingredients(loaded, first[1], provenance)


def mean_of(ingredients: Ingredients, weights: list[float]):
    """(params, provenance) of the ingredients' weighted mean; the weights are normalized."""
    total = sum(weights)
    weights = [w / total for w in weights]
    return (weighted_mean(ingredients.params, weights),
            [dict(row, weight=w) for row, w in zip(ingredients.provenance, weights)])


def soup(ingredients: list[tuple[str, float]]):
    """(params, config, provenance) of the weighted mean of the policies at `ingredients`' paths."""
    loaded = load_ingredients([p for p, _ in ingredients])
    mean, provenance = mean_of(loaded, [w for _, w in ingredients])
    return mean, loaded.config, provenance


Scores = dict  # {"random": completion, "random_max": completion, "lap": mean lap on random, s}


def greedy_choice(n: int, score, min_random: float, min_random_max: float) -> tuple[list[int], Scores, list[dict]]:
    """Indices of the ingredients a greedy soup keeps, their mean's scores, and the log (one row
    per mean flown).

    `score(indices)` flies the uniform mean of those ingredients and returns Scores. Ingredients go
    in order of their own `random_max` completion (a stable sort: ties keep their given order); each
    is kept if the mean with it meets both floors and flies a shorter lap than the mean without it,
    or meets the floors where the mean without it did not."""
    def feasible(s: Scores) -> bool:
        return s["random"] >= min_random and s["random_max"] >= min_random_max

    alone = [score((i,)) for i in range(n)]
    log = [{"policies": [i], "scores": alone[i], "kept": None} for i in range(n)]
    order = sorted(range(n), key=lambda i: -alone[i]["random_max"])
    chosen, best = [order[0]], alone[order[0]]
    for i in order[1:]:
        s = score(tuple(chosen + [i]))
        keep = feasible(s) and (not feasible(best) or s["lap"] < best["lap"])
        log.append({"policies": chosen + [i], "scores": s, "kept": keep})
        if keep:
            chosen, best = chosen + [i], s
    return chosen, best, log


def _selection_scorer(loaded: Ingredients, episodes: int, seed_base: int):
    """score(indices) for `greedy_choice`: the uniform mean of those of `load_ingredients`' policies
    on the selection sets."""
    from icarus_jax.eval.rollout import evaluate
    from icarus_jax.train.networks import DeterministicPolicy
    from icarus_jax.train.policy import modules_for

    params, paths = loaded.params, [row["policy"] for row in loaded.provenance]
    fn, action_mode = DeterministicPolicy(modules_for(loaded.config)), loaded.config.action_mode

    def score(indices) -> Scores:
        mean = weighted_mean([params[i] for i in indices], [1 / len(indices)] * len(indices))
        k = {c: evaluate(fn, mean, episodes=episodes, course=c, seed_base=seed_base, action_mode=action_mode).kpis
             for c in ("random", "random_max")}
        row = {"random": k["random"]["completion_rate"], "random_max": k["random_max"]["completion_rate"],
               "lap": k["random"]["mean_lap_time_s"]}
        print(f"  random {row['random']:.3f}  random_max {row['random_max']:.3f}  lap {row['lap']:.3f} s  "
              f"{'alone' if len(indices) == 1 else f'mean of {len(indices)}, with'} {paths[indices[-1]]}", flush=True)
        return row
    return score


def _check_greedy_args(args) -> None:
    for flag, value in (("--min-random", args.min_random), ("--min-random-max", args.min_random_max)):
        if not 0 <= value <= 1:
            raise CliError(f"{flag} {value}: must be in [0, 1] (a completion rate)")
    if not 1 <= args.episodes <= 10_000:
        raise CliError(f"--episodes {args.episodes}: must be in [1, 10000]")
    check_seed_base(args.seed_base, args.episodes)


def _run(args) -> int:
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise CliError(f"{out}: exists and is not empty; name a new folder")
    ingredients = [parse_ingredient(t) for t in args.policies]
    if args.greedy:
        _check_greedy_args(args)
        if any(w != 1.0 for _, w in ingredients):
            raise CliError("--greedy weighs the policies it keeps equally: give no =WEIGHT")
    from icarus_jax.runtime import configure
    configure(gl=False)
    from icarus_jax.train.policy import save_policy

    loaded = load_ingredients([p for p, _ in ingredients])
    weights, extra = [w for _, w in ingredients], {}
    if args.greedy:
        print(f"greedy soup: {len(ingredients)} policies, {args.episodes} random and random_max courses "
              f"from seed {args.seed_base}", flush=True)
        chosen, final, log = greedy_choice(len(ingredients), _selection_scorer(loaded, args.episodes, args.seed_base),
                                           args.min_random, args.min_random_max)
        paths = [row["policy"] for row in loaded.provenance]
        extra["greedy"] = {"episodes": args.episodes, "seed_base": args.seed_base,
                           "min_random": args.min_random, "min_random_max": args.min_random_max,
                           "log": [dict(row, policies=[paths[i] for i in row["policies"]]) for row in log]}
        print(f"kept {len(chosen)} of {len(paths)}: random {final['random']:.3f}, random_max "
              f"{final['random_max']:.3f}, mean lap {final['lap']:.3f} s", flush=True)
        loaded, weights = loaded.only(chosen), [1.0] * len(chosen)
    params, provenance = mean_of(loaded, weights)
    save_policy(out, params, loaded.config, {"soup": provenance, **extra})
    for row in provenance:
        print(f"{row['weight']:.4f}  {row['policy']}")
    print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("out", help="the new policy folder")
    p.add_argument("policies", nargs="+", help="policy folders or runs, each optionally =WEIGHT")
    p.add_argument("--greedy", action="store_true",
                   help="keep only the policies a greedy soup chooses on the selection courses")
    p.add_argument("--episodes", type=int, default=1000, help="with --greedy: courses per family (default 1000)")
    p.add_argument("--seed-base", type=int, default=30000, metavar="N",
                   help="with --greedy: course i flies seed N + i (default 30000)")
    p.add_argument("--min-random", type=float, default=0.995, metavar="F",
                   help="with --greedy: the soup's floor on random completion (default 0.995)")
    p.add_argument("--min-random-max", type=float, default=0.975, metavar="F",
                   help="with --greedy: the soup's floor on random_max completion (default 0.975)")
    return run_cli(PROG, p, _run, argv)


if __name__ == "__main__":
    sys.exit(main())
