"""The PPO update alone, in both optimizer layouts: how many operations one gradient step
compiles to on this backend, and the update's time, the two layouts interleaved in one process.

    python -m bench.update_ops [--preset default] [--envs N] [--hidden H H] [--repeats 15] [--json out.json]

An operation here is an instruction of the compiled minibatch loop's body (XLA's while body of the
innermost scan) other than parameters, constants, tuples and bitcasts: fusions, library calls
(cuBLAS on a GPU), copies. On a GPU each is about one kernel launch, which is what the update of
small networks waits on. The update is `train.step.make_ppo_update` on stand-in data of the
iteration's shapes: `update_epochs` x `num_minibatches` steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import statistics
import time

from bench.common import device_info, print_table, write_json

_NOT_COUNTED = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast"}


def loop_body_ops(hlo_text: str) -> dict[str, int]:
    """{opcode: count} of the innermost while loop's body in a compiled module's text: the body
    computation that holds no while loop of its own."""
    bodies = re.findall(r"body=%?([\w.\-]+)", hlo_text)
    counts: dict[str, dict[str, int]] = {}
    for name in dict.fromkeys(bodies):
        m = re.search(r"^%?" + re.escape(name) + r" [^\n]*\{\n(.*?)\n\}", hlo_text, re.S | re.M)
        if m is None:
            continue
        ops: dict[str, int] = {}
        for line in m.group(1).splitlines():
            op = re.search(r"= [^=]*? ([a-z][\w\-]*)\(", line)
            if op:
                ops[op.group(1)] = ops.get(op.group(1), 0) + 1
        counts[name] = ops
    inner = [ops for ops in counts.values() if "while" not in ops]
    if not inner:
        raise RuntimeError("no while loop body found in the compiled module")
    return max(inner, key=lambda ops: sum(ops.values()))


def counted(ops: dict[str, int]) -> int:
    """The operations of `loop_body_ops` that run as work: all but parameters, constants, tuples
    and bitcasts."""
    return sum(v for op, v in ops.items() if op not in _NOT_COUNTED)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="default")
    p.add_argument("--envs", type=int, default=None, help="num_envs (default: the preset's)")
    p.add_argument("--minibatches", type=int, default=None, help="num_minibatches (default: the preset's)")
    p.add_argument("--hidden", type=int, nargs="+", default=None, help="hidden widths (default: the preset's)")
    p.add_argument("--repeats", type=int, default=15, help="timed updates per layout, interleaved")
    p.add_argument("--json", default=None)
    args = p.parse_args()

    from icarus_jax.runtime import configure
    configure()
    import jax

    from icarus_jax.config import PRESETS
    from icarus_jax.train.losses import Batch
    from icarus_jax.train.policy import ACTION_SIZE, OBS_SIZE, networks_for
    from icarus_jax.train.step import make_optimizer, make_ppo_update

    cfg = PRESETS[args.preset]
    sizes = {k: v for k, v in dict(num_envs=args.envs, num_minibatches=args.minibatches,
                                   hidden=tuple(args.hidden) if args.hidden else None).items() if v is not None}
    cfg = dataclasses.replace(cfg, **sizes).validate()
    nets, params = networks_for(cfg, jax.random.PRNGKey(0))
    n = cfg.steps_per_iteration
    k = jax.random.split(jax.random.PRNGKey(1), 5)
    batch = Batch(obs=jax.random.normal(k[0], (n, OBS_SIZE)),
                  u=jax.random.normal(k[1], (n, ACTION_SIZE)), log_prob=jax.random.normal(k[2], (n,)),
                  advantage=jax.random.normal(k[3], (n,)), target=jax.random.normal(k[4], (n,)))

    layouts = {}
    for name, flat in (("flat", True), ("per-array", False)):
        optimizer = make_optimizer(cfg, flat=flat)
        update = jax.jit(make_ppo_update(cfg, nets, optimizer))
        opt_state = optimizer.init(params)
        t0 = time.perf_counter()
        compiled = update.lower(params, opt_state, k[0], batch).compile()
        compile_s = time.perf_counter() - t0
        ops = loop_body_ops(compiled.as_text())
        jax.block_until_ready(compiled(params, opt_state, k[0], batch))
        layouts[name] = dict(call=lambda c=compiled, o=opt_state: jax.block_until_ready(c(params, o, k[0], batch)),
                             ops=ops, compile_s=compile_s, times=[])
    for _ in range(args.repeats):
        for lay in layouts.values():
            t0 = time.perf_counter()
            lay["call"]()
            lay["times"].append(time.perf_counter() - t0)

    steps = cfg.update_epochs * cfg.num_minibatches
    rows = []
    for name, lay in layouts.items():
        ops = lay["ops"]
        ms = statistics.median(lay["times"]) * 1e3
        rows.append({"optimizer": name, "ops per step": counted(ops), "fusions": ops.get("fusion", 0),
                     "compile_s": round(lay["compile_s"], 1), "update ms": round(ms, 2),
                     "ms per step": round(ms / steps, 3)})
    base = rows[1]["update ms"]
    for r in rows:
        r["vs per-array"] = round(base / r["update ms"], 3)
    info = device_info()
    print(f"PPO update on {info['device']} ({info['backend']}), jax {info['jax']}: {steps} steps of "
          f"{cfg.minibatch_size:,} samples, networks {cfg.hidden}; median of {args.repeats}, interleaved")
    print_table(rows, ["optimizer", "ops per step", "fusions", "compile_s", "update ms", "ms per step", "vs per-array"])
    write_json(args.json, {"bench": "update_ops", "info": info, "args": vars(args), "rows": rows,
                           "ops": {name: lay["ops"] for name, lay in layouts.items()}})


if __name__ == "__main__":
    main()
