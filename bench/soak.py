"""Soak: train one CPU run under `timeout -s TERM` again and again (resume after resume) to the
end of its steps, then once uninterrupted, and check that both end in the same training state.

    python -m bench.soak --total-steps 1_500_000 --out runs/soak        # the long soak
    python -m bench.soak --total-steps 327_680 --min-s 40 --max-s 90    # a short one

--total-steps sets the length (smoke preset otherwise). Measured on a shared 2-core CPU at load
~11: the short one took 6 min uninterrupted and 15 min in 10 interrupted attempts; an idle CPU
runs the smoke preset several times faster, so scale --total-steps to the time you have.

The uninterrupted run goes first (it also fills the compilation cache the attempts read). Each
attempt runs `timeout -s TERM T python -m icarus_jax.train ...` with T drawn uniformly from
[--min-s, --max-s]: the signal lands anywhere, in imports, compilation, a chunk or a save (where
the SIGTERM handler is not installed yet, it kills the process). `--signal KILL` or `mixed` sends
SIGKILL instead, or each in turn. An attempt must end by the timeout or by finishing, never with
an error. Prints one JSON summary (also written to --json) and exits 1 unless at least one attempt
was signalled and the interrupted run and the uninterrupted one end with identical checkpoints,
policies and metrics (wall_s aside).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

SMOKE_ARGS = ["--preset", "smoke", "--no-progress"]


def _train_cmd(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "icarus_jax.train", *args]


def _env(cache_dir: Path) -> dict[str, str]:
    # Every attempt compiles from this cache: a resume costs start-up, not a fresh compile.
    return {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache_dir),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}


def _iteration(run: Path) -> int:
    from icarus_jax.checkpoint import TrainCheckpointer
    return TrainCheckpointer(run, log=lambda _: None).latest() or 0


def _finished(run: Path) -> bool:
    try:
        return json.loads((run / "results.json").read_text()).get("status") == "finished"
    except (OSError, ValueError):
        return False


def _metrics(run: Path) -> list[dict]:
    from icarus_jax.progress import read_metrics
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in read_metrics(run)]


def compare(run_a: Path, run_b: Path) -> dict:
    """Whether two runs end in the same state: every checkpointed array, policy bytes, metrics."""
    import numpy as np
    from icarus_jax.checkpoint import TrainCheckpointer
    step_a, a = TrainCheckpointer(run_a).arrays()
    step_b, b = TrainCheckpointer(run_b).arrays()
    same_state = step_a == step_b and len(a) == len(b) and all(
        x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y) for x, y in zip(a, b))
    same_policy = (run_a / "policy" / "policy.msgpack").read_bytes() == (run_b / "policy" / "policy.msgpack").read_bytes()
    return {"iteration": [step_a, step_b], "state_equal": bool(same_state), "policy_equal": same_policy,
            "metrics_equal": _metrics(run_a) == _metrics(run_b), "arrays": len(a)}


def soak(train_args: list[str], out: Path, min_s: float, max_s: float, signal_mode: str, seed: int,
         max_attempts: int) -> dict:
    rng = random.Random(seed)
    interrupted, reference, cache = out / "interrupted", out / "reference", out / "xla_cache"
    for p in (interrupted, reference):
        shutil.rmtree(p, ignore_errors=True)
    env = _env(cache)
    # The uninterrupted run first: it also fills the compilation cache every attempt then reads.
    t0 = time.monotonic()
    done = subprocess.run(_train_cmd(["--out", str(reference), *train_args]), env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"soak: the uninterrupted run failed:\n{(done.stdout + done.stderr)[-3000:]}")
    reference_wall = time.monotonic() - t0
    print(json.dumps({"reference_wall_s": round(reference_wall, 1)}), flush=True)

    attempts = []
    floor = min_s
    t_soak = time.monotonic()
    while not _finished(interrupted):
        if len(attempts) >= max_attempts:
            raise SystemExit(f"soak: not finished after {max_attempts} attempts")
        fresh = not (interrupted / "config.json").exists()
        args = ["--out", str(interrupted), *train_args] if fresh else ["--resume", str(interrupted), "--no-progress"]
        sig = {"TERM": "TERM", "KILL": "KILL", "mixed": rng.choice(["TERM", "KILL"])}[signal_mode]
        limit = rng.uniform(floor, max(floor, max_s))
        before = _iteration(interrupted)
        t0 = time.monotonic()
        done = subprocess.run(["timeout", "-s", sig, f"{limit:.2f}", *_train_cmd(args)], env=env,
                              capture_output=True, text=True)
        wall = time.monotonic() - t0
        after = _iteration(interrupted)
        text = done.stdout + done.stderr
        record = {"attempt": len(attempts) + 1, "signal": sig, "timeout_s": round(limit, 1),
                  "wall_s": round(wall, 1), "rc": done.returncode, "iteration": [before, after],
                  "clean_stop": "stopped by SIGTERM" in text}
        attempts.append(record)
        print(json.dumps(record), flush=True)
        # timeout's 124 (it sent the signal), a kill's -9/137, or 0 (finished or a clean stop)
        failed = "Traceback" in text or any(line.startswith("error:") for line in text.splitlines())
        if done.returncode not in (0, 124, 137, -9) or failed:
            raise SystemExit(f"soak: attempt {record['attempt']} failed (rc {done.returncode}):\n{text[-3000:]}")
        if after == before and not _finished(interrupted):
            floor = min(floor * 1.5, 3600.0)  # signalled before its first save: give the next one longer
    interrupted_wall = time.monotonic() - t_soak

    result = {"train_args": train_args, "attempts": len(attempts),
              "signalled": sum(a["rc"] != 0 for a in attempts),
              "clean_stops": sum(a["clean_stop"] for a in attempts),
              "attempts_without_progress": sum(a["iteration"][0] == a["iteration"][1] for a in attempts),
              "interrupted_wall_s": round(interrupted_wall, 1), "reference_wall_s": round(reference_wall, 1),
              **compare(interrupted, reference), "log": attempts}
    # A soak whose one attempt ran to the end before its timeout tested nothing: not ok.
    result["ok"] = (result["signalled"] >= 1 and result["state_equal"] and result["policy_equal"]
                    and result["metrics_equal"])
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/soak"))
    p.add_argument("--total-steps", type=int, default=1_500_000)
    p.add_argument("--min-s", type=float, default=30.0, help="shortest timeout of an attempt")
    p.add_argument("--max-s", type=float, default=120.0, help="longest timeout of an attempt")
    p.add_argument("--signal", choices=("TERM", "KILL", "mixed"), default="TERM")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-attempts", type=int, default=500)
    p.add_argument("--json", type=Path, default=None, help="write the summary here too")
    p.add_argument("train_args", nargs="*", help="more training flags after --, e.g. -- --num-envs 32")
    args = p.parse_args(argv)
    if shutil.which("timeout") is None:
        raise SystemExit("soak: needs the `timeout` command (coreutils)")
    train_args = [*SMOKE_ARGS, "--total-steps", str(args.total_steps), *args.train_args]
    result = soak(train_args, args.out, args.min_s, args.max_s, args.signal, args.seed, args.max_attempts)
    summary = {k: v for k, v in result.items() if k != "log"}
    print(json.dumps(summary, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
