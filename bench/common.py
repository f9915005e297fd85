"""Shared bits of the benchmarks: timing, fresh-process runs, device description, table printing, JSON output."""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import jax

from icarus_jax.runtime import import_mjx_quietly, unroll_threefry_on_cpu

# Benchmarks are scripts: drop MJX's "Failed to import warp" lines before anything imports it.
# (No persistent compilation cache here: compile times are part of what they report.)
import_mjx_quietly()


def add_threefry_flag(parser) -> None:
    """`--threefry`: the CPU's threefry lowering, as the commands compile it or as JAX does."""
    parser.add_argument("--threefry", choices=("straight", "looped", "none"), default="straight",
                        help="threefry on the CPU: the commands' straight-line form "
                             "(icarus_jax.runtime), JAX's own looped one, or none: a stand-in "
                             "without the hash's rounds, to measure what the hash costs (its "
                             "numbers are not random: for timing only)")


def apply_threefry(args) -> None:
    """Compile threefry as `args.threefry` says (before anything compiles)."""
    if args.threefry == "straight":
        unroll_threefry_on_cpu()
    elif args.threefry == "none":
        install_hashless_threefry()


def add_optimizer_flag(parser) -> None:
    """`--optimizer`: the training step's clip and Adam on the raveled parameters, as the
    commands run them, or one array per parameter (`make_optimizer(flat=False)`), to compare."""
    parser.add_argument("--optimizer", choices=("flat", "per-array"), default="flat",
                        help="the optimizer's layout: the commands' flat one, or one array per parameter")


def apply_optimizer(args) -> None:
    """Build every training program of this process with `args.optimizer`'s layout (before any
    is built): the step and the initial state both take the optimizer from `make_optimizer`."""
    if args.optimizer == "per-array":
        import functools

        from icarus_jax.runtime import import_mjx_quietly
        import_mjx_quietly()  # as the benches' own imports do, before the step's imports pull it in
        from icarus_jax.train import step
        step.make_optimizer = functools.partial(step.make_optimizer, flat=False)


def install_hashless_threefry() -> None:
    """Lower threefry2x32 on the CPU as one add and one xor per word instead of its 20 rounds:
    every random draw site keeps its shape and data flow, without the hash's work."""
    from jax._src.interpreters import mlir
    from jax._src.random import threefry2x32 as threefry

    def stand_in(key1, key2, x1, x2):
        return x1 + key1, x2 ^ key2

    mlir.register_lowering(threefry.threefry2x32_p, mlir.lower_fun(stand_in, multiple_results=True),
                           platform="cpu")


def device_info() -> dict[str, Any]:
    dev = jax.devices()[0]
    import mujoco
    info = {"backend": jax.default_backend(), "device": getattr(dev, "device_kind", str(dev)),
            "device_count": jax.device_count(), "jax": jax.__version__, "mujoco": mujoco.__version__,
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%d")}
    if os.environ.get("XLA_FLAGS"):
        info["xla_flags"] = os.environ["XLA_FLAGS"]
    try:
        import brax
        info["brax"] = brax.__version__
    except ImportError:
        pass
    return info


def peak_memory_bytes() -> int | None:
    stats = jax.devices()[0].memory_stats() if hasattr(jax.devices()[0], "memory_stats") else None
    return (stats or {}).get("peak_bytes_in_use")


def time_call(fn: Callable[[], Any], repeats: int,
              clock: Callable[[], float] = time.perf_counter) -> tuple[float, list[float]]:
    """Median time of `fn()` (which must block until its device work is done): wall time, or
    e.g. `time.process_time` (this process's CPU time: steadier on a CPU shared with others)."""
    times = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return statistics.median(times), times


def child_json(code: str, argv: Sequence[str], marker: str, env: dict[str, str]) -> dict[str, Any]:
    """Run `python -c code *argv` in a fresh process with `env`; the JSON its line starting with
    `marker` carries (SystemExit with the child's stderr if there is none)."""
    proc = subprocess.run([sys.executable, "-c", code, *argv], env=env, capture_output=True, text=True)
    for line in proc.stdout.splitlines():
        if line.startswith(marker):
            return json.loads(line[len(marker):])
    raise SystemExit(f"{' '.join(argv)}: run failed (exit {proc.returncode}): {proc.stderr[-2000:]}")


def alternating(run: Callable[[str], dict], modes: Sequence[str], repeats: int) -> list[dict]:
    """`repeats` rounds of `run(mode)` for every mode in turn, each tagged with its mode: a
    machine's slow minute falls on all of them."""
    return [{"mode": mode, **run(mode)} for _ in range(repeats) for mode in modes]


def print_table(rows: list[dict[str, Any]], columns: list[str]) -> None:
    widths = {c: max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in columns}
    print(" | ".join(c.rjust(widths[c]) for c in columns))
    print("-+-".join("-" * widths[c] for c in columns))
    for r in rows:
        print(" | ".join(_fmt(r.get(c)).rjust(widths[c]) for c in columns))


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:,.0f}" if abs(v) >= 100 else f"{v:.3g}"
    if isinstance(v, int):
        return f"{v:,}"
    return str(v)


def write_json(path: str | None, doc: dict[str, Any]) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(doc, indent=2, default=float))
