"""The error a bad config or stage value raises, and the one way to check a field (a leaf module:
it imports nothing of icarus_jax, so envs/, train/, eval/ and the core can all use it)."""

from __future__ import annotations

from typing import Any, Callable


class ConfigError(ValueError):
    """A config value is out of range; the message names the field and what is allowed."""


def field_checker(obj: Any, prefix: str = "") -> Callable[[bool, str, str], None]:
    """`need(ok, field, allowed)`: raise ConfigError "<prefix><field>=<value>: must be <allowed>"
    unless ok. The one way configs and stages report a bad value."""
    def need(ok: bool, field: str, allowed: str) -> None:
        if not ok:
            raise ConfigError(f"{prefix}{field}={getattr(obj, field)!r}: must be {allowed}")
    return need
