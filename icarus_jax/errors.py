"""The errors of bad input, the one way to check a field, and the CLIs' one-line argument parser
(a leaf module: it imports nothing of icarus_jax, so envs/, train/, eval/ and the core can all
use it)."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from typing import Any, Callable, NoReturn


class ConfigError(ValueError):
    """A config value is out of range; the message names the field and what is allowed."""


def field_checker(obj: Any, prefix: str = "") -> Callable[[bool, str, str], None]:
    """`need(ok, field, allowed)`: raise ConfigError "<prefix><field>=<value>: must be <allowed>"
    unless ok. The one way configs and stages report a bad value."""
    def need(ok: bool, field: str, allowed: str) -> None:
        if not ok:
            raise ConfigError(f"{prefix}{field}={getattr(obj, field)!r}: must be {allowed}")
    return need


class CliError(Exception):
    """Bad command-line input or an unusable environment: reported in one line, exit status 2."""


def check_run_target(target: str | None) -> None:
    """Raise CliError unless `target` (a run directory or checkpoint the user named) exists. The
    shipped policy is a flag, not a path: `pretrained` as a path says so."""
    if target is not None and not os.path.exists(target):
        hint = " (the policy shipped in the package: --pretrained)" if target == "pretrained" else ""
        raise CliError(f"{target}: no such run directory or checkpoint{hint}")


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are a CliError of one line instead of usage + message."""

    def error(self, message: str) -> NoReturn:
        raise CliError(f"{message} (see --help)")


def run_cli(prog: str, parser: argparse.ArgumentParser, run: Callable[[argparse.Namespace], int],
            argv: Sequence[str] | None = None) -> int:
    """Parse `argv` and `run` it; a CliError becomes one line on stderr and exit status 2."""
    try:
        return run(parser.parse_args(argv))
    except CliError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
