"""`python -m icarus_jax.train`: presets, one flag per config field, clear errors (exit 2)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from icarus_jax.config import PRESETS, TrainConfig, resolve_for_backend
from icarus_jax.errors import ConfigError
from icarus_jax.runtime import configure, start_backend

EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
EXIT_DISK = 4  # a save failed (disk full, read-only, no permission); the last good checkpoint is kept


# What the default preset's run took, launch to exit, on the machines it was measured on
# (BENCHMARKS.md): seconds per million env steps, fastest and slowest, and the machine. Printed as
# the expected duration. CPU (its (128, 128) networks, 2026-12-22, a 2-core CPU): 24M steps in
# 698-796 s as a new user runs it (29.1-33.2 s per million) and 16M in 752 s beside other work;
# GPU: 2026-12-22, 400M steps in 154 s launch to exit on one H100 (the generalist stages, 32
# minibatches, an evaluation every 5 chunks; a fresh machine's empty cache).
MEASURED_DEFAULT_RUN = {
    "cpu": ((29.1, 47.0), "a 2-core CPU"),
    "gpu": ((0.385, 0.385), "one H100"),
}
SHAPE_FIELDS = ("num_envs", "unroll_length", "num_minibatches", "update_epochs", "hidden", "action_mode")


def run_length(config: TrainConfig) -> str:
    """The run's shape and length as it will train: whole chunks, so say so when the last one goes
    past `total_steps` (a run shorter than one chunk trains the whole chunk)."""
    line = (f"{config.num_envs} envs x {config.unroll_length} steps, {config.iterations_run} iterations, "
            f"{config.env_steps_run:,} env steps")
    if config.env_steps_run != config.total_steps:
        line += (f" (total_steps {config.total_steps:,} rounded up to whole chunks of "
                 f"{config.iterations_per_chunk} iterations)")
    return line


def expected_duration(preset: str, backend: str, explicit: set[str], config: TrainConfig) -> str | None:
    """'about N min on MACHINE (measured)' for the default preset's shapes, else None (also when a
    shape came from elsewhere: `--init` gives the run its policy's network widths)."""
    if preset != "default" or backend not in MEASURED_DEFAULT_RUN or explicit & set(SHAPE_FIELDS):
        return None
    measured = resolve_for_backend(PRESETS["default"], "default", backend, set())
    if any(getattr(config, f) != getattr(measured, f) for f in SHAPE_FIELDS):
        return None
    (fast, slow), machine = MEASURED_DEFAULT_RUN[backend]
    low, high = (s_per_m * config.env_steps_run / 1e6 / 60 for s_per_m in (fast, slow))
    if high < 2:
        shown = f"{60 * low:.0f} s" if round(60 * low) == round(60 * high) else f"{60 * low:.0f}-{60 * high:.0f} s"
    else:
        shown = f"{low:.0f} min" if round(low) == round(high) else f"{low:.0f}-{high:.0f} min"
    return (f"expected: about {shown} on {machine}, as measured there (the progress line shows this "
            "machine's ETA)")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2, no usage wall
        self.exit(EXIT_BAD_INPUT, f"error: {message} (see --help)\n")


def _parse_value(field: dataclasses.Field, text: str) -> Any:
    name = field.name
    default = field.default
    try:
        if isinstance(default, bool):
            low = text.lower()
            if low not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return low in ("true", "1", "yes")
        if isinstance(default, int):
            return int(float(text)) if "e" in text.lower() else int(text.replace("_", ""))
        if isinstance(default, float):
            return float(text)
        if isinstance(default, tuple):
            return tuple(int(x) for x in text.split(",") if x.strip())
        return text
    except ValueError:
        kind = type(default).__name__ if not isinstance(default, tuple) else "comma-separated ints"
        raise ConfigError(f"{name}={text!r}: must be {kind}") from None


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m icarus_jax.train",
                description="Train the racing policy through the 3 -> 5 -> 10 gate curriculum.")
    p.add_argument("--preset", default=None, help=f"one of {sorted(PRESETS)} (default: default)")
    p.add_argument("--out", default=None, help="run directory (default: runs/<preset>-<time>)")
    p.add_argument("--resume", metavar="RUN_DIR", default=None,
                   help="continue a stopped run with its config.json; field flags that keep the "
                        "training state's shapes (e.g. --total-steps) override it and are recorded")
    p.add_argument("--seeds", metavar="N", default=None,
                   help="train N seeds (seed, seed+1, ...) at once in one compiled program, each in "
                        "OUT/seed_<s>/, with a summary in OUT/sweep.json")
    p.add_argument("--no-progress", action="store_true", help="no progress line")
    fields = p.add_argument_group("config fields (override the preset; defaults shown are the default preset's)")
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        shown = ",".join(map(str, f.default)) if isinstance(f.default, tuple) else f.default
        fields.add_argument(flag, dest=f"field_{f.name}", default=None, metavar="V", help=f"(default: {shown})")
    return p


def field_flags(args: argparse.Namespace) -> dict[str, Any]:
    """{field: value} of the config-field flags given on the command line."""
    overrides = {}
    for f in dataclasses.fields(TrainConfig):
        text = getattr(args, f"field_{f.name}")
        if text is not None:
            overrides[f.name] = _parse_value(f, text)
    return overrides


def config_from_args(args: argparse.Namespace, backend: str) -> TrainConfig:
    preset = args.preset or "default"
    if preset not in PRESETS:
        raise ConfigError(f"preset={preset!r}: must be one of {sorted(PRESETS)}")
    overrides = field_flags(args)
    config = dataclasses.replace(PRESETS[preset], **overrides)
    config = resolve_for_backend(config, preset, backend, set(overrides))
    if config.init and "hidden" not in overrides:
        from icarus_jax.train.policy import init_hidden  # the source's network, whatever the preset's
        config = dataclasses.replace(config, hidden=init_hidden(config.init) or config.hidden)
    from icarus_jax.train.loop import validated  # after runtime.configure(): it imports the env
    return validated(config, new_run=True)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    start_backend()  # beside the imports below (icarus_jax.runtime)
    configure(gl=False)  # compilation cache, quiet MJX import (no OpenGL): before anything compiles or imports mujoco
    from icarus_jax.checkpoint import CheckpointError
    from icarus_jax.progress import MetricsError
    from icarus_jax.runfiles import DiskError, RunFileError
    from icarus_jax.runlock import RunInUse
    from icarus_jax.train.loop import RunError, TrainingDiverged, train
    from icarus_jax.train.sweep import is_sweep, summary_table, train_sweep
    overrides: dict[str, Any] = {}
    try:
        if args.resume:
            # The run's config.json is the config; no flag is dropped without a word.
            for flag, given in (("--preset", args.preset), ("--out", args.out), ("--seeds", args.seeds)):
                if given is not None:
                    raise ConfigError(f"{flag} cannot be used with --resume: the run's config.json and "
                                      "folder are used (field flags such as --total-steps override it)")
            overrides = field_flags(args)
        n_seeds = None
        if args.seeds is not None:
            if not args.seeds.isdigit() or not 1 <= int(args.seeds) <= 1024:
                raise ConfigError(f"seeds={args.seeds!r}: must be an integer in [1, 1024]")
            n_seeds = int(args.seeds)
        import jax
        backend = jax.default_backend()
        if args.resume:
            run_dir = Path(args.resume)
            config = None
        else:
            config = config_from_args(args, backend)
            run_dir = Path(args.out or f"runs/{args.preset or 'default'}-{time.strftime('%Y%m%d-%H%M%S')}")
        print(f"icarus_jax: {'resuming ' + str(run_dir) if args.resume else 'run ' + str(run_dir)} on "
              f"{backend} ({jax.device_count()} device(s))", flush=True)
        if config is not None:
            print(f"  {run_length(config)}" + (f" per seed, {n_seeds} seeds" if n_seeds else ""), flush=True)
            note = expected_duration(args.preset or "default", backend, set(field_flags(args)), config)
            if note and not n_seeds:
                print(f"  {note}", flush=True)
        if n_seeds is not None or (args.resume and is_sweep(run_dir)):
            summary = train_sweep(config if config is not None else TrainConfig(), run_dir, n_seeds=n_seeds,
                                  resume=bool(args.resume), overrides=overrides,
                                  show_progress=not args.no_progress)
            print(summary_table(summary))
            print(f"{summary['status']}: {len(summary['seeds'])} seeds in {summary['wall_s']:.0f} s "
                  f"({summary['env_steps_per_s']:,.0f} env steps/s over all seeds); summary in "
                  f"{run_dir / 'sweep.json'}")
            return 0
        results = train(config if config is not None else TrainConfig(), run_dir, resume=bool(args.resume),
                        overrides=overrides, show_progress=not args.no_progress)
    except (ConfigError, RunError, CheckpointError, RunFileError, MetricsError, RunInUse) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except TrainingDiverged as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_DIVERGED
    except DiskError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_DISK
    status = results["status"]
    print(f"{status}: {results['env_steps']:,.0f} env steps in {results['wall_s']:.0f} s "
          f"({results['env_steps_per_s']:,.0f} steps/s), stage {results['curriculum_stage']}; "
          f"results in {run_dir / 'results.json'}")
    return 0
