"""The weighted mean of several policies' parameters, written as one policy folder (a "model soup").

    python -m bench.soup OUT RUN_A/best RUN_B/policy=2 ...     # weights default to 1

Fine-tunes of one parent policy stay close enough in parameter space that their mean is a policy
too, and often one that flies better than the average of its ingredients (Wortsman et al. 2022,
"Model soups"; the shipped policy's entry in BENCHMARKS.md measures it on held-out courses). Every
policy must have the same networks (widths and action mode); the weights are normalized. OUT gets
the first policy's config and, in its policy.json, each ingredient's path, normalized weight and
parameter checksum. Not a test and not a training step: a tool for choosing what to ship.
"""

from __future__ import annotations

import sys
from pathlib import Path

from icarus_jax.errors import CliError, OneLineParser, run_cli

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


def soup(ingredients: list[tuple[str, float]]):
    """(params, config, provenance) of the weighted mean of the policies at `ingredients`' paths."""
    import jax
    from icarus_jax.checkpoint import CheckpointError
    from icarus_jax.config import TrainConfig
    from icarus_jax.train.policy import NETWORK_FIELDS, POLICY_PARAMS, load_policy
    from icarus_jax.runfiles import file_digest

    if not ingredients:
        raise CliError("name at least one policy")
    total = sum(w for _, w in ingredients)
    weights = [w / total for _, w in ingredients]
    loaded, provenance, first = [], [], None
    for (path, _), weight in zip(ingredients, weights):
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
        provenance.append({"policy": str(path), "weight": weight,
                           "params_sha256": file_digest(Path(meta["directory"]) / POLICY_PARAMS)[1]})
    mean = jax.tree_util.tree_map(lambda *xs: sum(w * x for w, x in zip(weights, xs)), *loaded)
    return mean, first[1], provenance


def _run(args) -> int:
    from icarus_jax.runtime import configure
    configure(gl=False)
    from icarus_jax.train.policy import save_policy

    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise CliError(f"{out}: exists and is not empty; name a new folder")
    params, config, provenance = soup([parse_ingredient(t) for t in args.policies])
    save_policy(out, params, config, {"soup": provenance})
    for row in provenance:
        print(f"{row['weight']:.4f}  {row['policy']}")
    print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("out", help="the new policy folder")
    p.add_argument("policies", nargs="+", help="policy folders or runs, each optionally =WEIGHT")
    return run_cli(PROG, p, _run, argv)


if __name__ == "__main__":
    sys.exit(main())
