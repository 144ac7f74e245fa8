"""The pre-redesign reference: carx_jax.stats as it was before scipy and any-condition summaries.

A frozen copy (commit 404278b, carx_jax/stats.py, without its Markdown part) of the
old hand-written exact-binomial sign test, large-sample Wilcoxon signed-rank test,
Wilson interval and two-condition ``summarize``. Tests compare the new code against
it: means, CIs of means and per-step curves must match bit for bit, p-values and
Wilson bounds to rounding. Do not edit it to make a test pass; it is the old
behaviour, not a specification.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

Z95: float = 1.959963984540054
"""Standard-normal 0.975 quantile (two-sided 95% normal critical value)."""

#: Per-episode summary fields summarised per agent by :func:`condition_summary`.
SUMMARY_FIELDS: tuple[str, ...] = (
    "mean_surprise",
    "mean_goal_nll",
    "final_position",
    "final_error",
    "final_control",
)

#: Per-episode fields compared per agent by :func:`summarize`'s paired block.
PAIRED_FIELDS: tuple[str, ...] = ("mean_surprise", "mean_goal_nll", "final_error")

_CHUNK = 1 << 16  # terms per vectorised block of the binomial tail sum
_TAIL_RTOL = 1e-17  # stop the tail sum once the remainder is below this share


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


def _wilson(successes: int, n: int) -> tuple[float, float]:
    """Wilson score 95% interval ``(lo, hi)`` for ``successes`` out of ``n > 0``."""
    p = successes / n
    z2 = Z95 * Z95
    denom = 1.0 + z2 / n
    center = (p + z2 / (2.0 * n)) / denom
    half = Z95 * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, center - half)
    hi = 1.0 if successes == n else min(1.0, center + half)
    return lo, hi


def proportion_ci(successes: int, n: int) -> dict[str, Any]:
    """Share of successes with a Wilson score 95% confidence interval.

    Method: Wilson score interval
    ``(p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)`` with
    ``z = Z95``; it is exact at the ends (lower bound 0 at 0 successes, upper
    bound 1 at ``n`` successes) and never leaves [0, 1].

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
    lo, hi = _wilson(s, n)
    return {"share": s / n, "ci95": [lo, hi], "n": n}


def _nested(a: np.ndarray, ok: np.ndarray) -> list:
    """``a`` as nested Python lists of floats, ``None`` where ``~ok``."""
    flat = [float(x) if good else None for x, good in zip(a.ravel().tolist(), ok.ravel().tolist())]
    if a.ndim == 0:
        return flat[0]
    out: list = flat
    for size in reversed(a.shape[1:]):
        out = [out[i : i + size] for i in range(0, len(out), size)]
    return out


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
    return {"mean": _nested(mean, ok_mean), "ci95_lo": _nested(lo, ok_band), "ci95_hi": _nested(hi, ok_band)}


def _nonzero_finite(diff: Any) -> np.ndarray:
    """The finite, non-zero entries of ``diff`` as a float64 1-D array."""
    d = np.asarray(diff, dtype=np.float64).ravel()
    return d[np.isfinite(d) & (d != 0.0)]


def _log_half_binom_cdf(m: int, n: int) -> float:
    """``log P(X <= m)`` for ``X ~ Binomial(n, 1/2)`` and ``0 <= m <= n / 2``.

    Sums the terms ``pmf(j)`` from ``j = m`` down in relative form
    ``pmf(j) / pmf(m)`` (ratios ``pmf(j-1)/pmf(j) = j / (n - j + 1) < 1``, built
    by cumulative sums of logs in vectorised blocks) and stops once a geometric
    bound on the remainder is below ``_TAIL_RTOL`` of the sum, so a tail with
    ``n`` up to 10^7 costs a few blocks.
    """
    log_pmf_m = math.lgamma(n + 1) - math.lgamma(m + 1) - math.lgamma(n - m + 1) - n * math.log(2.0)
    total = 1.0  # pmf(m) / pmf(m)
    log_rel = 0.0  # log pmf(j_hi) / pmf(m)
    j_hi = m
    while j_hi > 0:
        j = np.arange(j_hi, max(0, j_hi - _CHUNK), -1, dtype=np.float64)
        log_ratio = np.log(j) - np.log(n - j + 1.0)  # log pmf(j-1)/pmf(j)
        cum = log_rel + np.cumsum(log_ratio)  # log pmf(j-1)/pmf(m)
        total += float(np.exp(cum).sum())
        log_rel = float(cum[-1])
        j_hi = int(j[-1]) - 1
        if j_hi <= 0:
            break
        r = j_hi / (n - j_hi + 1.0)  # largest ratio of the remaining terms
        remainder = math.exp(log_rel) * r / (1.0 - r)
        if remainder < _TAIL_RTOL * total:
            break
    return log_pmf_m + math.log(total)


def sign_test_p(diff: Any) -> float | None:
    """Two-sided exact sign test of a zero median of paired differences.

    Method: zeros (and non-finite entries) are dropped; with ``k`` positive out
    of ``n`` remaining, ``p = min(1, 2 * min(P(X <= k), P(X >= k)))`` for
    ``X ~ Binomial(n, 1/2)``. The tail is summed exactly in log space (no
    normal approximation), which is stable for ``n`` up to 10^7 and more; a
    p-value below the smallest double underflows to 0.0. The test is
    conservative (its size is at most the nominal level).

    Args:
        diff: 1-D array-like of paired differences.

    Returns:
        The p-value, or ``None`` if there is no non-zero difference.
    """
    d = _nonzero_finite(diff)
    n = int(d.size)
    if n == 0:
        return None
    k = int(np.count_nonzero(d > 0))
    m = min(k, n - k)  # P(X >= k) = P(X <= n - k) by symmetry
    p = 2.0 * math.exp(_log_half_binom_cdf(m, n))
    return float(min(1.0, p))


def wilcoxon_p(diff: Any) -> float | None:
    """Two-sided Wilcoxon signed-rank test of a symmetric-about-zero difference.

    Method (large-sample form, meant for ``n >= 20`` or so non-zero
    differences): zeros (and non-finite entries) are dropped; ``|diff|`` is
    ranked with average ranks for ties; ``W+`` is the rank sum of the positive
    differences, with ``E = n(n+1)/4`` and tie-corrected variance
    ``V = n(n+1)(2n+1)/24 - sum(t^3 - t)/48`` over tie groups of size ``t``;
    ``z = max(|W+ - E| - 1/2, 0) / sqrt(V)`` (continuity correction) and
    ``p = 2 (1 - Phi(z))``. One sort, so ``O(n log n)``.

    Args:
        diff: 1-D array-like of paired differences.

    Returns:
        The p-value, or ``None`` if there is no non-zero difference.
    """
    d = _nonzero_finite(diff)
    n = int(d.size)
    if n == 0:
        return None
    order = np.argsort(np.abs(d), kind="stable")
    a = np.abs(d)[order]
    new_group = np.empty(n, dtype=bool)
    new_group[0] = True
    np.not_equal(a[1:], a[:-1], out=new_group[1:])
    starts = np.flatnonzero(new_group)
    counts = np.diff(np.append(starts, n)).astype(np.float64)
    avg_rank = starts + (counts + 1.0) / 2.0  # 1-based ranks start+1 .. start+count
    ranks = avg_rank[np.cumsum(new_group) - 1]
    w_plus = float(ranks[d[order] > 0].sum())
    nf = float(n)
    expected = nf * (nf + 1.0) / 4.0
    var = nf * (nf + 1.0) * (2.0 * nf + 1.0) / 24.0 - float(np.sum(counts**3 - counts)) / 48.0
    if not var > 0.0:  # cannot happen for n >= 1; kept as a guard
        return 1.0
    z = max(abs(w_plus - expected) - 0.5, 0.0) / math.sqrt(var)
    return float(min(1.0, math.erfc(z / math.sqrt(2.0))))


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


def _finite_mask(summaries: Mapping[str, Any]) -> np.ndarray:
    """The (E,) bool ``finite`` flags of a condition's summaries."""
    finite = np.asarray(summaries["finite"]).astype(bool)
    if finite.ndim != 1:
        raise ValueError(f"summaries['finite'] must be 1-D (episodes,), got shape {finite.shape}")
    return finite


def _field(summaries: Mapping[str, Any], name: str, episodes: int) -> np.ndarray:
    """A (E, A) summary field, checked against the episode count."""
    a = np.asarray(summaries[name])
    if a.ndim != 2 or a.shape[0] != episodes:
        raise ValueError(f"summaries[{name!r}] must have shape (episodes={episodes}, agents), got {a.shape}")
    return a


def _n_agents(summaries: Mapping[str, Any], episodes: int) -> int:
    return int(_field(summaries, "mean_surprise", episodes).shape[1])


def condition_summary(summaries: Mapping[str, Any], per_step: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Per-agent statistics of one condition over its finite episodes.

    Method: episodes with ``finite == False`` are counted as diverged and
    excluded. Per agent, each per-episode field gets a normal-theory CI
    (:func:`mean_ci`); "settled" is the share of finite episodes with
    ``settle_step >= 1`` (Wilson CI, :func:`proportion_ci`), and the settle
    step's mean (normal CI) and median are over the settled finite episodes
    only. Per-step curves come from :func:`per_step_ci`.

    Args:
        summaries: per-episode arrays ``mean_surprise``, ``mean_goal_nll``,
            ``final_position``, ``final_error``, ``final_control`` (E, A) float,
            ``settle_step`` (E, A) int (1-based, -1 if never settled) and
            ``finite`` (E,) bool.
        per_step: field -> ``{"s1": (T, A), "s2": (T, A), "n": (T,)}`` sums
            over the finite episodes.

    Returns:
        ``{"episodes", "diverged", "agents": [...], "per_step": {...}}`` (see
        the module docstring for the JSON guarantees).
    """
    finite = _finite_mask(summaries)
    episodes = int(finite.size)
    n_agents = _n_agents(summaries, episodes)
    fields = {name: _field(summaries, name, episodes).astype(np.float64) for name in SUMMARY_FIELDS}
    settle = _field(summaries, "settle_step", episodes)
    n_finite = int(finite.sum())
    agents = []
    for i in range(n_agents):
        row: dict[str, Any] = {"agent": i}
        for name in SUMMARY_FIELDS:
            row[name] = mean_ci(fields[name][finite, i])
        s = np.asarray(settle[finite, i], dtype=np.float64)
        settled = s[np.isfinite(s) & (s >= 1)]
        row["settled"] = proportion_ci(int(settled.size), n_finite)
        row["settle_step"] = mean_ci(settled)
        row["settle_step_median"] = float(np.median(settled)) if settled.size else None
        agents.append(row)
    curves = {str(k): per_step_ci(v["s1"], v["s2"], v["n"]) for k, v in per_step.items()}
    return {"episodes": episodes, "diverged": episodes - n_finite, "agents": agents, "per_step": curves}


def summarize(
    conditions: Mapping[str, tuple[Mapping[str, Any], Mapping[str, Mapping[str, Any]]]],
    *,
    pair: Sequence[str] = ("coupled", "uncoupled"),
) -> dict[str, Any]:
    """Summary of every condition, plus a paired comparison of two of them.

    Method: each condition via :func:`condition_summary`. When both names in
    ``pair`` are present, episodes are paired by row index (same seed and
    noise), any episode diverged in either condition is excluded, and per
    agent ``mean_surprise``, ``mean_goal_nll`` and ``final_error`` are compared
    with :func:`paired` (``diff = second - first``).

    Args:
        conditions: name -> ``(summaries, per_step)`` as taken by
            :func:`condition_summary`.
        pair: ``(first, second)`` condition names to compare.

    Returns:
        ``{"conditions": {name: condition_summary}}`` and, if both of ``pair``
        ran, ``"paired": {"first", "second", "episodes", "agents": [...]}``.

    Raises:
        ValueError: if the paired conditions differ in episodes or agents.
    """
    out: dict[str, Any] = {
        "conditions": {str(name): condition_summary(s, ps) for name, (s, ps) in conditions.items()}
    }
    first, second = pair
    if first in conditions and second in conditions:
        sa, sb = conditions[first][0], conditions[second][0]
        fa, fb = _finite_mask(sa), _finite_mask(sb)
        if fa.shape != fb.shape:
            raise ValueError(f"cannot pair {first!r} ({fa.size} episodes) with {second!r} ({fb.size} episodes)")
        episodes = int(fa.size)
        n_agents = _n_agents(sa, episodes)
        if _n_agents(sb, episodes) != n_agents:
            raise ValueError(f"cannot pair {first!r} and {second!r}: different numbers of agents")
        ok = fa & fb
        agents = []
        for i in range(n_agents):
            row: dict[str, Any] = {"agent": i}
            for name in PAIRED_FIELDS:
                xa = _field(sa, name, episodes).astype(np.float64)[ok, i]
                xb = _field(sb, name, episodes).astype(np.float64)[ok, i]
                row[name] = paired(xa, xb)
            agents.append(row)
        out["paired"] = {"first": str(first), "second": str(second), "episodes": int(ok.sum()), "agents": agents}
    return out
