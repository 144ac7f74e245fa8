"""Interval estimates and paired tests over Monte Carlo episodes.

Confidence-interval methods:

* Means (per-episode statistics and per-step curves) get **normal-theory**
  intervals over episodes, ``mean +- Z95 * sd / sqrt(n)`` with the sample sd
  (``ddof=1``). Episodes are i.i.d. given independent noise, and every statistic
  here is a mean over hundreds or more episodes, so the central limit theorem
  applies (the interval is approximate for small ``n`` or very heavy tails).
* Proportions (settled share, share of paired episodes in which the first
  condition did better) get the **Wilson score** interval
  (``scipy.stats.binomtest(...).proportion_ci(method="wilson")``), which stays
  inside [0, 1] and is well behaved at 0 and ``n`` successes.
* Paired comparisons also report a two-sided exact **sign test**
  (``scipy.stats.binomtest``) and a two-sided **Wilcoxon signed-rank test**
  (``scipy.stats.wilcoxon``, large-sample normal form with tie and continuity
  corrections, zeros dropped).

Non-finite values are dropped before any statistic. Everything returned is made
of plain Python ``float``/``int``/``list``/``dict``/``None`` and serialises with
``json.dumps(..., allow_nan=False)``: undefined quantities are ``None``.

Lower is better for every metric summarised here, so in a paired comparison
``diff = second - first > 0`` means ``first`` did better.

Building a whole run's :class:`carx_jax.summary.Summary` lives in
:mod:`carx_jax.aggregate` (:func:`summarize`) and its Markdown in
:mod:`carx_jax.tables` (:func:`summary_markdown`); both are re-exported here.
"""

from __future__ import annotations

import importlib
import math
from typing import Any

import numpy as np
import scipy.stats

Z95: float = 1.959963984540054
"""Standard-normal 0.975 quantile (two-sided 95% normal critical value)."""

_CONFIDENCE = 0.95  # scipy's ndtri(0.5 + 0.5 * 0.95) is Z95 to the last bit

# SciPy 1.15 renamed wilcoxon's method="approx" to "asymptotic" (scipy PR 21567; "approx" is
# still mapped to it in 1.17); before 1.15 only "approx" exists.
_WILCOXON_NORMAL = "asymptotic" if tuple(int(p) for p in scipy.__version__.split(".")[:2]) >= (1, 15) else "approx"


def _float_or_none(x: Any) -> float | None:
    """``float(x)`` if it is finite, else ``None``."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _as_1d(values: Any, name: str = "values") -> np.ndarray:
    """``values`` as a float64 1-D array (a scalar becomes one value)."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 0:
        v = v.reshape(1)
    if v.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {v.shape}")
    return v


def _probability(p: Any) -> float:
    """A p-value or bound as a plain float clipped to [0, 1]."""
    return float(min(1.0, max(0.0, float(p))))


def mean_ci(values: Any) -> dict[str, Any]:
    """Mean with a normal-theory 95% confidence interval.

    Method: over the finite entries of a 1-D array (non-finite entries are
    dropped), ``mean +- Z95 * sd / sqrt(n)`` with the sample standard deviation
    (``ddof=1``); ``se = sd / sqrt(n)``. Justified by the CLT for i.i.d.
    episodes and the episode counts used here (hundreds and more).

    Args:
        values: 1-D array-like of per-episode values (a scalar counts as one).

    Returns:
        ``{"mean", "se", "ci95": [lo, hi], "n"}``. With ``n == 0`` mean and se
        are ``None`` and ``ci95`` is ``[None, None]``; with ``n == 1`` se is
        ``None`` and ``ci95`` is ``[None, None]``.

    Raises:
        ValueError: if ``values`` has more than one dimension.
    """
    v = _as_1d(values)
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return {"mean": None, "se": None, "ci95": [None, None], "n": 0}
    with np.errstate(over="ignore", invalid="ignore"):  # huge values: mean/sd overflow to inf -> None
        mean = _float_or_none(v.mean())
        se = _float_or_none(v.std(ddof=1) / math.sqrt(n)) if n > 1 else None
    if mean is None or se is None:
        return {"mean": mean, "se": None, "ci95": [None, None], "n": n}
    lo, hi = _float_or_none(mean - Z95 * se), _float_or_none(mean + Z95 * se)
    if lo is None or hi is None:
        return {"mean": mean, "se": None, "ci95": [None, None], "n": n}
    return {"mean": mean, "se": se, "ci95": [lo, hi], "n": n}


def proportion_ci(successes: int, n: int) -> dict[str, Any]:
    """Share of successes with a Wilson score 95% confidence interval.

    Method: Wilson score interval
    ``(p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)`` with
    ``z = Z95``, computed by ``scipy.stats.binomtest(successes,
    n).proportion_ci(0.95, method="wilson")`` (Newcombe's equivalent form); it is
    exact at the ends (lower bound 0 at 0 successes, upper bound 1 at ``n``
    successes) and is clipped to [0, 1] against rounding.

    Args:
        successes: number of successes, ``0 <= successes <= n``.
        n: number of trials.

    Returns:
        ``{"share", "ci95": [lo, hi], "n"}``; with ``n == 0`` share is ``None``
        and ``ci95`` is ``[None, None]``.

    Raises:
        ValueError: if the counts are negative or ``successes > n``.
    """
    s, n = int(successes), int(n)
    if n < 0 or s < 0 or s > n:
        raise ValueError(f"need 0 <= successes <= n, got successes={s}, n={n}")
    if n == 0:
        return {"share": None, "ci95": [None, None], "n": 0}
    ci = scipy.stats.binomtest(s, n).proportion_ci(confidence_level=_CONFIDENCE, method="wilson")
    return {"share": s / n, "ci95": [_probability(ci.low), _probability(ci.high)], "n": n}


def _nested(a: np.ndarray, ok: np.ndarray) -> list:
    """``a`` as nested Python lists of floats, ``None`` where ``~ok``."""
    flat = [float(x) if good else None for x, good in zip(a.ravel().tolist(), ok.ravel().tolist())]
    if a.ndim == 0:
        return flat[0]
    out: list = flat
    for size in reversed(a.shape[1:]):
        out = [out[i : i + size] for i in range(0, len(out), size)]
    return out


def per_step_arrays(s1: Any, s2: Any, n: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`per_step_ci` as float64 arrays ``(mean, lo, hi)``, NaN where it gives ``None``."""
    s1 = np.asarray(s1, dtype=np.float64)
    s2 = np.asarray(s2, dtype=np.float64)
    if s1.shape != s2.shape:
        raise ValueError(f"s1 and s2 shapes differ: {s1.shape} vs {s2.shape}")
    cnt = np.asarray(n, dtype=np.float64)
    if cnt.ndim == 1 and s1.ndim == 2:
        cnt = cnt[:, None]
    cnt = np.broadcast_to(cnt, s1.shape)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        mean = s1 / cnt
        var = np.maximum((s2 - s1 * mean) / (cnt - 1.0), 0.0)
        half = Z95 * np.sqrt(var / cnt)
        lo, hi = mean - half, mean + half
    ok_mean = (cnt >= 1) & np.isfinite(mean)
    ok_band = ok_mean & (cnt >= 2) & np.isfinite(lo) & np.isfinite(hi)
    return np.where(ok_mean, mean, np.nan), np.where(ok_band, lo, np.nan), np.where(ok_band, hi, np.nan)


def per_step_ci(s1: Any, s2: Any, n: Any) -> dict[str, list]:
    """Per-step mean curves with normal-theory 95% bands, from running sums.

    Method: with ``s1`` the sum and ``s2`` the sum of squares of ``n`` finite
    episodes at each step, ``mean = s1 / n`` and the sample variance is
    ``(s2 - s1^2 / n) / (n - 1)`` clipped at 0 (it can go slightly negative by
    rounding); the band is ``mean +- Z95 * sqrt(var / n)`` (normal theory over
    i.i.d. episodes, as in :func:`mean_ci`).

    Args:
        s1: (T, A) per-step sums over the included episodes.
        s2: (T, A) per-step sums of squares.
        n: (T,) number of episodes included at each step (or a scalar, or an
            array broadcastable to ``s1``'s shape).

    Returns:
        ``{"mean", "ci95_lo", "ci95_hi"}``, each a (T, A) nested list of floats:
        mean is ``None`` where ``n < 1`` (or not finite), the band is ``None``
        where ``n < 2`` or the values are not finite.
    """
    curves = per_step_arrays(s1, s2, n)
    return {k: _nested(a, np.isfinite(a)) for k, a in zip(("mean", "ci95_lo", "ci95_hi"), curves)}


def _nonzero_finite(diff: Any) -> np.ndarray:
    """The finite, non-zero entries of ``diff`` as a float64 1-D array."""
    d = np.asarray(diff, dtype=np.float64).ravel()
    return d[np.isfinite(d) & (d != 0.0)]


def sign_test_p(diff: Any) -> float | None:
    """Two-sided exact sign test of a zero median of paired differences.

    Method: zeros (and non-finite entries) are dropped; with ``k`` positive out
    of ``n`` remaining, ``scipy.stats.binomtest(k, n, 0.5)``, which for
    ``p = 1/2`` is ``min(1, 2 * min(P(X <= k), P(X >= k)))`` with
    ``X ~ Binomial(n, 1/2)`` from the exact binomial distribution (no normal
    approximation; stable for ``n`` up to 10^7 and more, a p-value below the
    smallest double underflows to 0.0). The test is conservative (its size is
    at most the nominal level).

    Args:
        diff: 1-D array-like of paired differences.

    Returns:
        The p-value in [0, 1], or ``None`` if there is no non-zero difference.
    """
    d = _nonzero_finite(diff)
    n = int(d.size)
    if n == 0:
        return None
    k = int(np.count_nonzero(d > 0))
    return _probability(scipy.stats.binomtest(k, n, 0.5, alternative="two-sided").pvalue)


def wilcoxon_p(diff: Any) -> float | None:
    """Two-sided Wilcoxon signed-rank test of a symmetric-about-zero difference.

    Method (large-sample form, meant for ``n >= 20`` or so non-zero
    differences): ``scipy.stats.wilcoxon(d, zero_method="wilcox",
    correction=True, method="asymptotic")`` (``"approx"`` before SciPy 1.15).
    Zeros (and non-finite entries) are dropped; ``|diff|`` is ranked with
    average ranks for ties; ``W+`` is the rank sum of the positive differences,
    with ``E = n(n+1)/4`` and tie-corrected variance
    ``V = n(n+1)(2n+1)/24 - sum(t^3 - t)/48`` over tie groups of size ``t``;
    ``z = (|W+ - E| - 1/2) / sqrt(V)`` (continuity correction; ``|W+ - E|`` is
    a multiple of 1/2, so ``z >= 0``, and ``p = 1`` when ``|W+ - E| <= 1/2``)
    and ``p = 2 (1 - Phi(z))``. One sort, so ``O(n log n)``.

    Args:
        diff: 1-D array-like of paired differences.

    Returns:
        The p-value in [0, 1], or ``None`` if there is no non-zero difference.
    """
    d = _nonzero_finite(diff)
    if d.size == 0:
        return None
    res = scipy.stats.wilcoxon(d, zero_method="wilcox", correction=True, method=_WILCOXON_NORMAL)
    return _probability(res.pvalue)


def paired(first: Any, second: Any) -> dict[str, Any]:
    """Per-episode paired comparison of two conditions on the same episodes.

    Method: ``diff = second - first`` per episode (pairs with a non-finite value
    are dropped; callers pass episodes finite in both). Lower is better, so
    ``diff > 0`` means ``first`` did better. Reports the normal-theory CI of
    the mean difference (:func:`mean_ci`), the share of episodes with
    ``diff > 0`` (ties count as not better) with its Wilson CI, the exact sign
    test and the large-sample Wilcoxon signed-rank test.

    Args:
        first: 1-D per-episode values of the first condition.
        second: 1-D per-episode values of the second condition, same episodes.

    Returns:
        ``{"diff": mean_ci(diff), "share_first_better", "share_first_better_ci95":
        [lo, hi], "sign_test_p", "wilcoxon_p", "n"}``; share and its CI are
        ``None`` when no pair remains, the p-values ``None`` when every
        difference is zero.

    Raises:
        ValueError: if the arrays are not 1-D of the same length.
    """
    a, b = _as_1d(first, "first"), _as_1d(second, "second")
    if a.shape != b.shape:
        raise ValueError(f"first and second differ in shape: {a.shape} vs {b.shape}")
    ok = np.isfinite(a) & np.isfinite(b)
    with np.errstate(over="ignore", invalid="ignore"):
        diff = b[ok] - a[ok]
    diff = diff[np.isfinite(diff)]
    n = int(diff.size)
    better = proportion_ci(int(np.count_nonzero(diff > 0)), n)
    return {
        "diff": mean_ci(diff),
        "share_first_better": better["share"],
        "share_first_better_ci95": better["ci95"],
        "sign_test_p": sign_test_p(diff),
        "wilcoxon_p": wilcoxon_p(diff),
        "n": n,
    }


_LAZY = {"summarize": "carx_jax.aggregate", "summary_markdown": "carx_jax.tables",
         "SUMMARY_FIELDS": "carx_jax.aggregate", "PAIRED_FIELDS": "carx_jax.aggregate"}


def __getattr__(name: str) -> Any:
    # The summary builders import this module, so they are re-exported lazily (PEP 562)
    # rather than imported at the top, which would be circular.
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "PAIRED_FIELDS",
    "SUMMARY_FIELDS",
    "Z95",
    "mean_ci",
    "paired",
    "per_step_arrays",
    "per_step_ci",
    "proportion_ci",
    "sign_test_p",
    "summarize",
    "summary_markdown",
    "wilcoxon_p",
]
