"""`python -m icarus_jax.eval`: score a checkpoint, the shipped policy or the scripted pilot.

    python -m icarus_jax.eval runs/my_run                 # a run directory or a checkpoint
    python -m icarus_jax.eval --pretrained                # the policy shipped in the package
    python -m icarus_jax.eval --pilot scripted --plot out/alpha.png --video out/alpha.mp4
    python -m icarus_jax.eval runs/my_run --track figure8 --laps 3   # any track: built-in or a file

Prints the KPI table and grade. Bad input gets one line on stderr and exit status 2. Checkpoints
load through `icarus_jax.train.policy.load_policy(path) -> (policy_fn, params, meta)`, imported
only when a checkpoint is scored. JAX and MuJoCo are imported after MuJoCo's headless OpenGL backend
has been chosen, so `--video` works without a display.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import os
import time
from collections.abc import Mapping, Sequence
from typing import Any

from icarus_jax.errors import CliError, OneLineParser, check_run_target, run_cli
from icarus_jax.runtime import configure

PROG = "python -m icarus_jax.eval"
COURSES = ("track_alpha", "random", "random_max")  # harness.COURSES, without importing JAX here


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description="Score a policy on the Track Alpha benchmark "
                      "(100 fixed seeds, one compiled vmapped rollout) and print its KPIs and grade.")
    p.add_argument("target", nargs="?", metavar="RUN_OR_CHECKPOINT",
                   help="a training run directory or a checkpoint to score")
    p.add_argument("--pilot", choices=("scripted",), help="score the scripted reference pilot")
    p.add_argument("--pretrained", action="store_true", help="score the policy shipped in the package")
    p.add_argument("--episodes", type=int, default=None, help="episodes (default 100, seeds 42 + i)")
    p.add_argument("--seed-base", type=int, default=None, metavar="N",
                   help="episode i flies seed N + i (default 42, on random courses 10000; another "
                   "base is not the benchmark: e.g. a set of courses for choosing between policies)")
    p.add_argument("--course", choices=COURSES, default="track_alpha",
                   help="track_alpha (the benchmark), random (held-out 10-gate courses of the last stage, "
                   "seeds 10000 + i) or random_max (the same courses with the last stage's dynamics "
                   "randomization and wind at their maximum)")
    p.add_argument("--track", metavar="NAME_OR_FILE", default=None,
                   help="race a track instead: a built-in (track_alpha, figure8, split_s, slalom_tight) or a "
                   ".toml/.json track file; not the benchmark unless it is Track Alpha")
    p.add_argument("--laps", type=int, default=None, help="with --track: race it N times (default: the file's)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="control steps per episode (default 2000, on a track 2000 per 10 race gates; "
                   "fewer is not the benchmark)")
    p.add_argument("--json", metavar="PATH", help="write the versioned results JSON here")
    p.add_argument("--trajectories", metavar="PATH",
                   help="write every episode's positions per step, gates and outcomes (.npz)")
    p.add_argument("--plot", metavar="PATH",
                   help="trajectory plot (top and side view); the per-gate chart goes to PATH_gates")
    p.add_argument("--video", metavar="PATH", help="render one episode with MuJoCo (.mp4 or .gif)")
    p.add_argument("--video-episode", type=int, default=None,
                   help="episode the video shows (default: the first completed one)")
    p.add_argument("--camera", choices=("chase", "top"), default="chase", help="video camera")
    return p


def check_seed_base(seed_base: int, episodes: int) -> None:
    """CliError unless episodes seed_base + i, i < episodes, are all uint32 seeds."""
    if not 0 <= seed_base <= 2**32 - 1 - episodes:
        raise CliError(f"--seed-base {seed_base}: must be in [0, {2**32 - 1 - episodes}] "
                       f"(seeds are uint32, {episodes} episodes)")


def _check_args(args: argparse.Namespace) -> None:
    sources = [args.target is not None, args.pilot is not None, args.pretrained]
    if sum(sources) != 1:
        raise CliError("give exactly one of RUN_OR_CHECKPOINT, --pilot scripted or --pretrained")
    if args.episodes is not None and args.episodes < 1:
        raise CliError(f"--episodes {args.episodes}: must be >= 1")
    episodes = 100 if args.episodes is None else args.episodes
    if args.seed_base is not None:
        check_seed_base(args.seed_base, episodes)
    if args.track is not None and args.course != "track_alpha":
        raise CliError(f"--track and --course {args.course}: give one course")
    if args.laps is not None and args.track is None:
        raise CliError("--laps needs --track")
    if args.laps is not None and args.laps < 1:
        raise CliError(f"--laps {args.laps}: must be >= 1")
    if args.max_steps is not None and args.max_steps < 1:
        raise CliError(f"--max-steps {args.max_steps}: must be >= 1")
    check_run_target(args.target)
    if args.video is not None:
        ext = os.path.splitext(args.video)[1].lower()
        if ext not in (".mp4", ".gif"):
            raise CliError(f"--video {args.video}: must end in .mp4 or .gif")
        if ext == ".mp4" and not (importlib.util.find_spec("imageio_ffmpeg") or importlib.util.find_spec("av")):
            raise CliError(f"--video {args.video}: writing MP4 needs imageio-ffmpeg "
                           "(pip install imageio-ffmpeg), or use a .gif path")
    if args.video_episode is not None and not 0 <= args.video_episode < episodes:
        raise CliError(f"--video-episode {args.video_episode}: must be in [0, {episodes - 1}]")
    if args.trajectories is not None and not args.trajectories.endswith(".npz"):
        raise CliError(f"--trajectories {args.trajectories}: must end in .npz")


def _pretrained_path() -> str:
    """Where the shipped policy lives (icarus_jax/pretrained)."""
    from icarus_jax.train.policy import pretrained_path
    path = os.fspath(pretrained_path())
    if not os.path.exists(path):
        raise CliError(f"no pretrained policy in this install (looked for {path})")
    return path


def _load_policy(path: str) -> tuple[Any, Any, Mapping[str, Any]]:
    from icarus_jax.checkpoint import CheckpointError
    from icarus_jax.train.policy import load_policy
    try:
        policy_fn, params, meta = load_policy(path)
    except CheckpointError as err:  # its one line names the file and what is wrong with it
        raise CliError(str(err)) from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CliError(f"{path}: cannot load a policy ({type(err).__name__}: {err})") from None
    return policy_fn, params, meta if isinstance(meta, Mapping) else {}


def main(argv: Sequence[str] | None = None) -> int:
    """The CLI; returns the exit status."""
    return run_cli(PROG, build_parser(), _run, argv)


def _run(args: argparse.Namespace) -> int:
    _check_args(args)
    # Choose the headless GL backend before anything imports MuJoCo (JAX envs do).
    from icarus_jax.eval.video import configure_headless_gl
    configure_headless_gl()
    configure()  # compilation cache, quiet MJX import (after the GL choice: it imports mujoco)

    from icarus_jax.envs.tracks import TrackError, load_track
    from icarus_jax.eval import harness, report
    from icarus_jax.eval.rollout import evaluate

    course: Any = args.course
    if args.track is not None:
        try:
            track = load_track(args.track)
            course = track if args.laps is None else track.with_laps(args.laps)
        except TrackError as err:
            raise CliError(str(err)) from None
    if args.pilot == "scripted":
        from icarus_jax.eval.pilot import as_arrays, gains_for_course, scripted_policy
        gains = gains_for_course(course)
        policy_fn, params, checkpoint = scripted_policy, as_arrays(gains), None
        config: Any = {"policy": "scripted_pilot", "gains": dataclasses.asdict(gains)}
        label, action_mode = "scripted pilot", "ctbr"
    else:
        checkpoint = _pretrained_path() if args.pretrained else args.target
        policy_fn, params, meta = _load_policy(checkpoint)
        config = meta.get("config")
        label = f"pretrained policy ({checkpoint})" if args.pretrained else checkpoint
        # A policy is scored through the action interface it was trained with.
        action_mode = config.get("action_mode", "ctbr") if isinstance(config, Mapping) else "ctbr"

    record = any(x is not None for x in (args.trajectories, args.plot, args.video))
    t0 = time.perf_counter()
    try:
        result = evaluate(
            policy_fn, params, episodes=args.episodes or harness.N_EPISODES_DEFAULT, course=course,
            max_steps=args.max_steps, seed_base=args.seed_base, action_mode=action_mode, trajectories=record)
    except ValueError as err:
        raise CliError(str(err)) from err
    wall = time.perf_counter() - t0
    print(f"policy: {label}")
    print(report.kpi_table(result))
    print(f"evaluated in {wall:.1f} s (compile {result.timing['compile_s']:.1f} s, "
          f"run {result.timing['run_s']:.1f} s)")

    try:
        if args.json:
            print(f"wrote {report.write_results(result, args.json, checkpoint=checkpoint, config=config)}")
        if args.trajectories:
            print(f"wrote {report.write_trajectories(result, args.trajectories)}")
        if args.plot:
            from icarus_jax.eval.plots import companion_path, plot_gate_reach, plot_trajectories
            print(f"wrote {plot_trajectories(result, args.plot)}")
            print(f"wrote {plot_gate_reach(result, companion_path(args.plot, 'gates'))}")
        if args.video:
            from icarus_jax.eval import video
            index = video.pick_episode(result.episodes) if args.video_episode is None else args.video_episode
            arrays = video.episode_arrays(result.trajectories, result.episodes, index)
            video.write_episode_video(**arrays, path=args.video, dt_s=result.dt_s, camera=args.camera)
            print(f"wrote {args.video} (episode {index}, seed {result.episodes['seed'][index]})")
    except (OSError, ValueError, RuntimeError) as err:
        raise CliError(str(err)) from err
    return 0
