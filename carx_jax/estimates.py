"""The statistics a summary is made of, each a small frozen dataclass with to_json/from_json.

:class:`MeanCI` (a mean over episodes with its 95% CI), :class:`ShareCI` (a share
with its Wilson CI), :class:`PairedStat` (one metric compared on the same
episodes) and :class:`Curve` (a per-step mean with its band). ``from_json``
checks what it reads and raises :class:`SummaryError` saying where.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np


class SummaryError(ValueError):
    """A summary (summary.json) does not have the documented layout; the message says where."""


# --------------------------------------------------------------------------- checks


def number(x: Any, where: str, *, optional: bool = True) -> float | None:
    if x is None and optional:
        return None
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise SummaryError(f"{where} must be a finite number{' or null' if optional else ''}, got {x!r:.60}")
    return float(x)


def count(x: Any, where: str) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or x < 0:
        raise SummaryError(f"{where} must be a non-negative integer, got {x!r:.60}")
    return int(x)


def mapping(x: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(x, Mapping):
        raise SummaryError(f"{where} must be a mapping, got {type(x).__name__}")
    return x


def as_list(x: Any, where: str) -> list:
    if not isinstance(x, (list, tuple)):
        raise SummaryError(f"{where} must be a list, got {type(x).__name__}")
    return list(x)


def pair(x: Any, where: str) -> tuple[float | None, float | None]:
    items = as_list(x, where)
    if len(items) != 2:
        raise SummaryError(f"{where} must be [lo, hi], got {x!r:.60}")
    return number(items[0], f"{where}[0]"), number(items[1], f"{where}[1]")


def json_number(x: float | None) -> float | None:
    return None if x is None else float(x)


# --------------------------------------------------------------------------- statistics


@dataclasses.dataclass(frozen=True)
class MeanCI:
    """A mean over episodes with its normal-theory 95% CI (``se``/``ci95`` None for n < 2)."""

    mean: float | None
    se: float | None
    ci95: tuple[float | None, float | None]
    n: int

    def to_json(self) -> dict[str, Any]:
        return {"mean": json_number(self.mean), "se": json_number(self.se),
                "ci95": [json_number(v) for v in self.ci95], "n": self.n}

    @classmethod
    def from_json(cls, d: Any, where: str = "mean") -> MeanCI:
        d = mapping(d, where)
        return cls(number(d.get("mean"), f"{where}.mean"), number(d.get("se"), f"{where}.se"),
                   pair(d.get("ci95", [None, None]), f"{where}.ci95"), count(d.get("n"), f"{where}.n"))


@dataclasses.dataclass(frozen=True)
class ShareCI:
    """A share of episodes with its Wilson 95% CI (``share`` None when n = 0)."""

    share: float | None
    ci95: tuple[float | None, float | None]
    n: int

    def to_json(self) -> dict[str, Any]:
        return {"share": json_number(self.share), "ci95": [json_number(v) for v in self.ci95], "n": self.n}

    @classmethod
    def from_json(cls, d: Any, where: str = "share") -> ShareCI:
        d = mapping(d, where)
        return cls(number(d.get("share"), f"{where}.share"), pair(d.get("ci95", [None, None]), f"{where}.ci95"),
                   count(d.get("n"), f"{where}.n"))


@dataclasses.dataclass(frozen=True)
class PairedStat:
    """One metric compared on the same episodes: ``diff = second - first`` (lower is better,
    so diff > 0 means the first condition did better in that episode)."""

    diff: MeanCI
    share_first_better: float | None
    share_first_better_ci95: tuple[float | None, float | None]
    sign_test_p: float | None
    wilcoxon_p: float | None
    n: int

    def to_json(self) -> dict[str, Any]:
        return {"diff": self.diff.to_json(), "share_first_better": json_number(self.share_first_better),
                "share_first_better_ci95": [json_number(v) for v in self.share_first_better_ci95],
                "sign_test_p": json_number(self.sign_test_p), "wilcoxon_p": json_number(self.wilcoxon_p),
                "n": self.n}

    @classmethod
    def from_json(cls, d: Any, where: str = "paired") -> PairedStat:
        d = mapping(d, where)
        return cls(MeanCI.from_json(d.get("diff"), f"{where}.diff"),
                   number(d.get("share_first_better"), f"{where}.share_first_better"),
                   pair(d.get("share_first_better_ci95", [None, None]), f"{where}.share_first_better_ci95"),
                   number(d.get("sign_test_p"), f"{where}.sign_test_p"),
                   number(d.get("wilcoxon_p"), f"{where}.wilcoxon_p"), count(d.get("n"), f"{where}.n"))


@dataclasses.dataclass(frozen=True, eq=False)
class Curve:
    """A per-step mean with its 95% band, each (steps, width) float64, NaN where undefined."""

    mean: np.ndarray
    ci95_lo: np.ndarray
    ci95_hi: np.ndarray

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Curve):
            return NotImplemented
        return all(np.array_equal(getattr(self, k), getattr(other, k), equal_nan=True) for k in _CURVE_KEYS)

    @property
    def steps(self) -> int:
        return int(self.mean.shape[0])

    @property
    def width(self) -> int:
        return int(self.mean.shape[1])

    def to_json(self) -> dict[str, list]:
        return {k: _nested_or_none(getattr(self, k)) for k in _CURVE_KEYS}

    @classmethod
    def from_json(cls, d: Any, where: str = "curve") -> Curve:
        d = mapping(d, where)
        arrays = [_curve_array(d.get(k), f"{where}.{k}") for k in _CURVE_KEYS]
        shapes = {a.shape for a in arrays}
        if len(shapes) != 1:
            raise SummaryError(f"{where}: mean, ci95_lo and ci95_hi differ in shape ({sorted(shapes)})")
        return cls(*arrays)


_CURVE_KEYS = ("mean", "ci95_lo", "ci95_hi")


def _nested_or_none(a: np.ndarray) -> list:
    return [[None if not math.isfinite(v) else float(v) for v in row] for row in np.asarray(a).tolist()]


def _curve_array(x: Any, where: str) -> np.ndarray:
    rows = as_list(x, where)
    widths = {len(r) for r in rows if isinstance(r, (list, tuple))}
    if any(not isinstance(r, (list, tuple)) for r in rows) or len(widths) > 1:
        raise SummaryError(f"{where} must be a (steps, width) nested list of numbers or null")
    out = np.full((len(rows), widths.pop() if widths else 0), np.nan)
    for k, row in enumerate(rows):
        for j, v in enumerate(row):
            out[k, j] = np.nan if v is None else number(v, f"{where}[{k}][{j}]", optional=False)
    return out


__all__ = ["Curve", "MeanCI", "PairedStat", "ShareCI", "SummaryError", "as_list", "count", "json_number", "mapping",
           "number", "pair"]
