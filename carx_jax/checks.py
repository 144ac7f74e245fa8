"""Config checks shared by every config section (run, plants, controllers).

Each check raises :class:`ConfigError` naming the field, the value and what is
allowed, so a bad value fails in one clear line before anything is compiled.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any


class ConfigError(ValueError):
    """A configuration value is invalid. The message names field, value and what is allowed."""

    def __init__(self, field_name: str, value: Any, allowed: str):
        self.field = field_name
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field_name} = {value!r}: {allowed}")


#: Seeds and episode ids are uint32 on the device (``fold_in(key(seed), id)``).
UINT32_MAX = 2**32 - 1


def finite(name: str, v: float) -> None:
    if not math.isfinite(v):
        raise ConfigError(name, v, "must be a finite number")


def positive(name: str, v: float) -> None:
    finite(name, v)
    if not v > 0:
        raise ConfigError(name, v, "must be > 0")


def nonneg(name: str, v: float) -> None:
    finite(name, v)
    if not v >= 0:
        raise ConfigError(name, v, "must be >= 0")


def int_at_least(name: str, v: int, lo: int) -> None:
    if v < lo:
        raise ConfigError(name, v, f"must be an integer >= {lo}")


def int_between(name: str, v: int, lo: int, hi: int) -> None:
    if not lo <= v <= hi:
        raise ConfigError(name, v, f"must be an integer >= {lo} and <= {hi}")


def choice(name: str, v: str, allowed: Sequence[str]) -> None:
    if v not in allowed:
        raise ConfigError(name, v, f"must be one of {', '.join(allowed)}")


def each(name: str, values: Sequence[float], check) -> None:
    """``check`` on every entry of a non-empty list."""
    if len(values) == 0:
        raise ConfigError(name, list(values), "must be a non-empty list")
    for i, v in enumerate(values):
        check(f"{name}[{i}]", v)


def length(name: str, values: Sequence[Any], n: int, what: str) -> None:
    """A list with exactly ``n`` entries (``what`` says what they are one per)."""
    if len(values) != n:
        raise ConfigError(name, list(values), f"must have one entry per {what}")


__all__ = [
    "ConfigError",
    "UINT32_MAX",
    "choice",
    "each",
    "finite",
    "int_at_least",
    "int_between",
    "length",
    "nonneg",
    "positive",
]
