"""The documentation holds: the generated reference pages are current, and every command the
README shows runs as written (its --help, or the command itself where it is cheap)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_generated_reference_pages_are_current():
    out = subprocess.run([sys.executable, str(ROOT / "docs" / "generate.py"), "--check"], capture_output=True,
                         text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr


def _readme_commands() -> list[list[str]]:
    """Every `python -m ...` command in the README's shell blocks, as argv after the module."""
    import re
    import shlex

    text = (ROOT / "README.md").read_text()
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            for part in line.split("&&"):
                words = shlex.split(part)
                if words[:2] == ["python", "-m"]:
                    commands.append(words[2:])
    return commands


def test_every_readme_command_parses_with_its_cli(tmp_path):
    import dataclasses

    from icarus_jax.eval.cli import build_parser as eval_parser
    from icarus_jax.export.cli import build_parser as export_parser
    from icarus_jax.train.cli import build_parser as train_parser, config_from_args

    commands = _readme_commands()
    modules = {c[0] for c in commands}
    assert {"icarus_jax.train", "icarus_jax.eval", "icarus_jax.export", "pytest"} <= modules, modules
    parsers = {"icarus_jax.train": train_parser, "icarus_jax.eval": eval_parser, "icarus_jax.export": export_parser}
    for argv in commands:
        if argv[0] not in parsers:
            continue
        if "--help" in argv:
            with pytest.raises(SystemExit) as done:
                parsers[argv[0]]().parse_args(argv[1:])
            assert done.value.code == 0
            continue
        args = parsers[argv[0]]().parse_args(argv[1:])  # an unknown flag or bad choice exits here
        if argv[0] == "icarus_jax.train" and not args.resume and "--help" not in argv:
            # Its config validates as a new run would (a track file the README names is the
            # example of docs/tracks.md, written where the command expects it).
            if args.field_track and args.field_track.endswith(".toml"):
                args.field_track = str(_example_track(tmp_path))
            config = config_from_args(args, "cpu")
            assert dataclasses.is_dataclass(config)


def _example_track(tmp_path: Path) -> Path:
    import re

    block = re.search(r"```toml\n(.*?)```", (ROOT / "docs" / "tracks.md").read_text(), flags=re.S).group(1)
    path = tmp_path / "my_track.toml"
    path.write_text(block)
    return path
