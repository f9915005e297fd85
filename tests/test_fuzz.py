"""Fuzzed input files: track files, a run's config.json and metrics.jsonl, and policy.json, mutated
at random (fixed seeds). Every mutation is either accepted by its loader or refused with the
loader's one error type (never another exception, which the command line would show as a
traceback); and a sample of the refused files, given to the command that reads them, gets one
line on stderr and exit code 2 and leaves the run or policy folder exactly as it was.
"""

from __future__ import annotations

import hashlib
import json
import random
import re
from pathlib import Path

import pytest

from icarus_jax.checkpoint import CheckpointError
from icarus_jax.config import PRESETS
from icarus_jax.progress import MetricsError, read_metrics
from icarus_jax.runfiles import RunFileError

ROOT = Path(__file__).resolve().parents[1]
CASES = 120  # mutations per file kind
CLI_SAMPLE = 6  # refused mutations per kind also run through the command line


def _example_track() -> str:
    return re.search(r"```toml\n(.*?)```", (ROOT / "docs" / "tracks.md").read_text(), flags=re.S).group(1)


def mutate(text: str, rng: random.Random) -> str:
    """One random edit of the kinds a damaged or hand-edited file shows."""
    kind = rng.randrange(7)
    i = rng.randrange(len(text))
    j = min(len(text), i + rng.randrange(1, 40))
    if kind == 0:  # truncated
        return text[:i]
    if kind == 1:  # a span deleted
        return text[:i] + text[j:]
    if kind == 2:  # a span repeated
        return text[:j] + text[i:j] + text[j:]
    if kind == 3:  # a byte replaced by a character a format cares about
        return text[:i] + rng.choice('"[]{}=,:#\n-.0e') + text[i + 1:]
    if kind == 4:  # a number replaced by an extreme or non-finite one
        numbers = list(re.finditer(r"-?\d+(\.\d+)?", text))
        if numbers:
            m = rng.choice(numbers)
            return text[:m.start()] + rng.choice(["1e9", "-1e9", "nan", "inf", "0", "-0.0", "1e-30", "7"]) + text[m.end():]
    if kind == 5:  # a key or word renamed
        words = list(re.finditer(r"[A-Za-z_]{3,}", text))
        if words:
            m = rng.choice(words)
            return text[:m.start()] + m.group(0)[::-1] + text[m.end():]
    # a value's type changed: a number or list becomes a string, or the reverse
    return text[:i] + rng.choice(['"x"', "[]", "{}", "true", "null", "[1, 2]"]) + text[j:]


def _tree_digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _one_line_exit_2(main, argv, capsys) -> None:
    code = main(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, (argv, err)
    assert len(lines) == 1 and "error: " in lines[0] and "Traceback" not in err, (argv, err)


def _mutations(text: str, seed: int) -> list[str]:
    rng = random.Random(seed)
    out = []
    for _ in range(CASES):
        mutated = text
        for _ in range(rng.randrange(1, 4)):
            mutated = mutate(mutated, rng) if mutated else mutated
        out.append(mutated)
    return out


def test_mutated_track_files_are_loaded_or_refused_in_one_line(tmp_path, capsys):
    from icarus_jax.envs.tracks import TrackError, load_track
    from icarus_jax.eval.cli import main as eval_main

    refused = []
    for k, text in enumerate(_mutations(_example_track(), seed=1)):
        path = tmp_path / f"track_{k}.toml"
        path.write_text(text)
        try:
            load_track(str(path))
        except TrackError as err:
            assert "\n" not in str(err) and str(path) in str(err), err
            refused.append(path)
    assert len(refused) > CASES // 3  # most random edits break a track
    for path in refused[:CLI_SAMPLE]:
        before = path.read_bytes()
        _one_line_exit_2(eval_main, ["--pilot", "scripted", "--track", str(path)], capsys)
        assert path.read_bytes() == before


@pytest.fixture()
def run_folder(tmp_path):
    """A run folder as training leaves it before its first checkpoint: config.json, a metrics log
    and a lock file (no training: the files are written by the functions training uses)."""
    from icarus_jax.progress import MetricsLog
    from icarus_jax.train.loop import write_run_config

    run = tmp_path / "run"
    run.mkdir()
    write_run_config(run / "config.json", PRESETS["smoke"], [{"at_iteration": 0, "changes": {}}])
    log = MetricsLog(run)
    for i in range(1, 4):
        log.write({"iteration": i, "env_steps": 1024.0 * i, "loss/total": 0.5 / i, "curriculum/stage": 0.0})
    log.close()
    (run / "run.lock").write_text("{}")
    return run


def test_mutated_run_configs_are_loaded_or_refused_in_one_line(run_folder, capsys):
    from icarus_jax.train.cli import main as train_main
    from icarus_jax.train.loop import read_run_config

    original = (run_folder / "config.json").read_text()
    refused = []
    for k, text in enumerate(_mutations(original, seed=2)):
        (run_folder / "config.json").write_text(text)
        try:
            read_run_config(run_folder / "config.json")
        except RunFileError as err:
            assert "\n" not in str(err) and "config.json" in str(err), err
            refused.append(text)
    assert len(refused) > CASES // 3
    for text in refused[:CLI_SAMPLE]:
        (run_folder / "config.json").write_text(text)
        before = _tree_digest(run_folder)
        _one_line_exit_2(train_main, ["--resume", str(run_folder), "--no-progress"], capsys)
        assert _tree_digest(run_folder) == before


def test_mutated_metrics_logs_are_read_or_refused_in_one_line(run_folder):
    original = (run_folder / "metrics.jsonl").read_text()
    refused = 0
    for text in _mutations(original, seed=3):
        (run_folder / "metrics.jsonl").write_text(text)
        try:
            records = read_metrics(run_folder)
        except MetricsError as err:
            assert "\n" not in str(err) and "metrics.jsonl" in str(err), err
            refused += 1
        else:
            assert all(isinstance(r, dict) for r in records)
    assert refused > 0


def test_mutated_policy_files_are_loaded_or_refused_in_one_line(tmp_path, capsys):
    from icarus_jax.eval.cli import main as eval_main
    from icarus_jax.export.cli import main as export_main
    from icarus_jax.train.policy import POLICY_META, load_policy, networks_for, save_policy

    tiny = PRESETS["smoke"]
    folder = tmp_path / "policy"
    save_policy(folder, networks_for(tiny)[1], tiny, {"iteration": 3})
    original = (folder / POLICY_META).read_text()
    refused = []
    for text in _mutations(original, seed=4):
        (folder / POLICY_META).write_text(text)
        try:
            load_policy(folder)
        except CheckpointError as err:
            assert "\n" not in str(err), err
            refused.append(text)
    assert len(refused) > CASES // 3
    for k, text in enumerate(refused[:CLI_SAMPLE]):
        (folder / POLICY_META).write_text(text)
        before = _tree_digest(folder)
        _one_line_exit_2(eval_main, [str(folder)], capsys)
        _one_line_exit_2(export_main, [str(folder), "--c", str(tmp_path / f"c_{k}")], capsys)
        assert _tree_digest(folder) == before
        assert not (tmp_path / f"c_{k}").exists()
    json.loads(original)  # the unmutated file is valid JSON to begin with
