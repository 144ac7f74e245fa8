"""Tests of carx_jax.stats: interval coverage, test sizes and power, exact references and
edge cases. The sign test, the Wilcoxon test and the Wilson interval are scipy.stats
behind our wrappers; these tests say what their numbers must be, and compare them with
the pre-redesign hand-written code (tests/reference_stats_v1.py). Summaries and their
Markdown are tested in test_aggregate.py and test_tables.py.

Simulation tolerances are explicit: a rate estimated from R independent replications
must lie within 4.5 binomial standard errors, sqrt(q (1 - q) / R), of its target q.
All random draws are seeded, so the tests are deterministic.
"""

import itertools
import json
import math

import numpy as np
import pytest

import reference_stats_v1 as old
from carx_jax import aggregate, stats, tables
from carx_jax.stats import (
    Z95,
    mean_ci,
    paired,
    per_step_ci,
    proportion_ci,
    sign_test_p,
    wilcoxon_p,
)

K_SE = 4.5

EPS = np.finfo(np.float64).eps
# The Wilson bounds are center -+ delta with center, delta <= 1 computed by scipy (Newcombe's
# form) and by the old code (the textbook form) in about ten roundings each: they agree to a
# few ulp of 1. Measured: 1.5 eps at most over every k for n <= 2000 and 10^6.
WILSON_ATOL = 4.5 * EPS
# Old sign test: exp of lgamma(n + 1) - ..., whose absolute error of a few ulp of n log n
# (~ 2e-13 for n = 300) becomes a relative error of p; scipy's binomial CDF is exact to ~1e-14.
SIGN_RTOL_SMALL_N = 1e-12
# Wilcoxon: both compute the same z to a few roundings; p = erfc(z / sqrt 2) amplifies a
# relative error of z by about z^2 (z <= 40 above the underflow of p): < 2e-13.
WILCOXON_RTOL = 1e-12


def se_rate(q, reps):
    """Binomial standard error of a rate q estimated from reps replications."""
    return math.sqrt(q * (1.0 - q) / reps)


def dumps_strict(obj):
    """json.dumps that fails on NaN/inf and on numpy scalars or arrays."""
    return json.dumps(obj, allow_nan=False)


# ----------------------------------------------------------------------------- constants


def test_z95_is_the_normal_0975_quantile():
    assert 0.5 * math.erfc(-Z95 / math.sqrt(2.0)) == pytest.approx(0.975, abs=1e-14)


# ----------------------------------------------------------------------------- mean_ci


@pytest.mark.parametrize(
    "draw, true_mean",
    [
        (lambda rng, size: rng.exponential(2.0, size), 2.0),  # skewed (skewness 2)
        (lambda rng, size: rng.normal(-1.0, 3.0, size), -1.0),
    ],
    ids=["exponential", "normal"],
)
def test_mean_ci_coverage(draw, true_mean):
    reps, n = 2000, 200
    rng = np.random.default_rng(1234)
    data = draw(rng, (reps, n))
    covered = 0
    for row in data:
        r = mean_ci(row)
        lo, hi = r["ci95"]
        covered += lo <= true_mean <= hi
    rate = covered / reps
    assert abs(rate - 0.95) <= K_SE * se_rate(0.95, reps), rate


def test_mean_ci_values_match_definition():
    x = np.array([1.0, 2.0, 4.0, 7.0, np.nan, np.inf, -np.inf])
    r = mean_ci(x)
    f = x[:4]
    se = f.std(ddof=1) / 2.0
    assert r["n"] == 4
    assert r["mean"] == pytest.approx(3.5)
    assert r["se"] == pytest.approx(se)
    assert r["ci95"] == pytest.approx([3.5 - Z95 * se, 3.5 + Z95 * se])
    assert all(type(v) is float for v in (r["mean"], r["se"], *r["ci95"]))
    assert type(r["n"]) is int


def test_mean_ci_edge_cases():
    assert mean_ci([]) == {"mean": None, "se": None, "ci95": [None, None], "n": 0}
    assert mean_ci([np.nan, np.inf]) == {"mean": None, "se": None, "ci95": [None, None], "n": 0}
    assert mean_ci([2.5]) == {"mean": 2.5, "se": None, "ci95": [None, None], "n": 1}
    assert mean_ci([np.nan, 2.5]) == {"mean": 2.5, "se": None, "ci95": [None, None], "n": 1}
    const = mean_ci(np.full(10, 3.0))
    assert const["se"] == 0.0 and const["ci95"] == [3.0, 3.0]
    with pytest.raises(ValueError):
        mean_ci(np.zeros((3, 2)))
    dumps_strict([mean_ci([]), mean_ci([1.0]), mean_ci([1e308, 1e308, -1e308])])


# ----------------------------------------------------------------------------- proportion_ci


def test_proportion_ci_coverage_by_simulation():
    reps, n, p = 2000, 100, 0.1
    rng = np.random.default_rng(99)
    k = rng.binomial(n, p, size=reps)
    covered = 0
    for kk in k:
        lo, hi = proportion_ci(int(kk), n)["ci95"]
        covered += lo <= p <= hi
    rate = covered / reps
    assert abs(rate - 0.95) <= K_SE * se_rate(0.95, reps), rate


def test_proportion_ci_exact_coverage_is_near_nominal():
    """Exact coverage (sum of binomial pmf over covering k) of the Wilson interval."""
    for n, p in [(100, 0.1), (50, 0.5), (200, 0.03)]:
        cov = 0.0
        for k in range(n + 1):
            lo, hi = proportion_ci(k, n)["ci95"]
            if lo <= p <= hi:
                cov += math.comb(n, k) * p**k * (1 - p) ** (n - k)
        assert 0.925 <= cov <= 0.975, (n, p, cov)


def test_proportion_ci_known_value_and_ends():
    r = proportion_ci(3, 10)
    assert r["share"] == pytest.approx(0.3)
    assert r["ci95"] == pytest.approx([0.1077913, 0.6032219], abs=1e-6)  # Wilson, z = 1.96
    zero, full = proportion_ci(0, 40), proportion_ci(40, 40)
    assert zero["share"] == 0.0 and zero["ci95"][0] == 0.0 and 0.0 < zero["ci95"][1] < 0.15
    assert full["share"] == 1.0 and full["ci95"][1] == 1.0 and 0.85 < full["ci95"][0] < 1.0
    # Symmetry of the Wilson interval: CI(n - k) = 1 - CI(k) mirrored.
    a, b = proportion_ci(7, 31)["ci95"], proportion_ci(24, 31)["ci95"]
    assert a == pytest.approx([1 - b[1], 1 - b[0]], abs=1e-12)
    assert proportion_ci(0, 0) == {"share": None, "ci95": [None, None], "n": 0}
    with pytest.raises(ValueError):
        proportion_ci(5, 3)


# ----------------------------------------------------------------------------- per_step_ci


def test_per_step_ci_coverage_and_values():
    """T * A independent per-step intervals from running sums of simulated episodes."""
    rng = np.random.default_rng(7)
    T, A, E = 1000, 2, 200
    t = np.arange(T)
    mu = np.stack([np.sin(0.01 * t), 1.0 + 0.001 * t], axis=1)  # (T, A) known means
    sd = np.stack([np.full(T, 0.5), 1.0 + 0.002 * t], axis=1)
    x = mu + sd * rng.standard_exponential((E, T, A)) - sd  # skewed, mean mu
    s1, s2 = x.sum(axis=0), (x**2).sum(axis=0)
    n = np.full(T, E)
    r = per_step_ci(s1, s2, n)
    dumps_strict(r)
    lo, hi, mean = (np.array(r[k], dtype=float) for k in ("ci95_lo", "ci95_hi", "mean"))
    assert lo.shape == hi.shape == mean.shape == (T, A)
    np.testing.assert_allclose(mean, x.mean(axis=0), rtol=1e-12, atol=1e-12)
    half = Z95 * x.std(axis=0, ddof=1) / math.sqrt(E)
    np.testing.assert_allclose(hi - mean, half, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(mean - lo, half, rtol=1e-7, atol=1e-12)
    reps = T * A
    rate = float(np.mean((lo <= mu) & (mu <= hi)))
    assert abs(rate - 0.95) <= K_SE * se_rate(0.95, reps), rate


def test_per_step_ci_small_n_and_clipping():
    s1 = np.array([[0.0, 1.0], [2.0, 3.0], [3.0, 3.0], [1.0, 1.0]])
    s2 = np.array([[0.0, 1.0], [4.0, 9.0], [3.0, 3.0 - 1e-15], [1.0, 1.0]])
    n = np.array([0, 1, 3, 2])
    r = per_step_ci(s1, s2, n)
    dumps_strict(r)
    assert r["mean"][0] == [None, None]
    assert r["mean"][1] == [2.0, 3.0]
    assert r["ci95_lo"][0] == r["ci95_hi"][0] == [None, None]
    assert r["ci95_lo"][1] == r["ci95_hi"][1] == [None, None]
    # Step 2: all three values equal 1 -> variance 0 (rounding below 0 is clipped).
    assert r["mean"][2] == [1.0, 1.0]
    assert r["ci95_lo"][2] == [1.0, 1.0] and r["ci95_hi"][2] == [1.0, 1.0]
    # Step 3: values {1, 0}: mean 0.5, sd sqrt(0.5).
    half = Z95 * math.sqrt(0.5 / 2)
    assert r["ci95_lo"][3] == pytest.approx([0.5 - half] * 2)
    assert r["ci95_hi"][3] == pytest.approx([0.5 + half] * 2)


# ----------------------------------------------------------------------------- sign test


def brute_sign_p(k, n):
    lower = sum(math.comb(n, j) for j in range(k + 1))
    upper = sum(math.comb(n, j) for j in range(k, n + 1))
    return min(1.0, 2.0 * min(lower, upper) / 2**n)


def test_sign_test_matches_brute_force_binomial():
    rng = np.random.default_rng(3)
    for n in list(range(1, 26)) + [40, 63]:
        for k in range(n + 1):
            d = np.concatenate([rng.uniform(0.1, 2, k), -rng.uniform(0.1, 2, n - k), np.zeros(3)])
            rng.shuffle(d)
            ref = brute_sign_p(k, n)
            got = sign_test_p(d)
            assert type(got) is float
            assert got == pytest.approx(ref, rel=1e-10, abs=0.0), (n, k, got, ref)


def test_sign_test_matches_brute_force_at_every_k_of_larger_n():
    """Every k of larger n (both tails, the centre, the far ends), exact integer references."""
    for n in (64, 201, 1000):
        cum = list(itertools.accumulate(math.comb(n, j) for j in range(n + 1)))  # cum[k] = sum_{j<=k} C(n, j)
        for k in range(n + 1):
            lower, upper = cum[k], cum[n] - (cum[k - 1] if k else 0)
            ref = min(1.0, 2.0 * min(lower, upper) / 2**n)
            d = np.where(np.arange(n) < k, 1.0, -1.0)
            assert sign_test_p(d) == pytest.approx(ref, rel=1e-10, abs=0.0), (n, k)


def test_sign_test_large_n_is_stable():
    n = 10**7
    k = n // 2 + 3000
    d = np.where(np.arange(n) < k, 1.0, -1.0)
    p = sign_test_p(d)
    # Normal approximation with continuity correction is accurate to O(1/sqrt(n)) here.
    approx = math.erfc((2 * 3000 - 1) / math.sqrt(n) / math.sqrt(2))
    assert p == pytest.approx(approx, rel=1e-3)
    # Far tail: exp(lgamma...) in log space, no overflow; tiny but finite, or underflow to 0.
    k2 = n // 2 + 20000
    p2 = sign_test_p(np.where(np.arange(n) < k2, 1.0, -1.0))
    assert 0.0 <= p2 < 1e-30
    assert sign_test_p(np.ones(2000)) == pytest.approx(2.0 ** (1 - 2000), rel=1e-9)
    assert sign_test_p(np.ones(n)) == 0.0  # 2^(1-n) underflows to 0.0, never NaN


# ----------------------------------------------------------------------------- Wilcoxon


def flips_and_ranks(n):
    """All 2^n sign patterns (rows, 1 = positive) and the ranks 1..n."""
    return np.array(list(itertools.product([0.0, 1.0], repeat=n))), np.arange(1.0, n + 1.0)


def exact_wilcoxon_p(d, w_all):
    """Exact two-sided permutation p-value of W+ (no ties) given all 2^n flipped W+ values."""
    n = len(d)
    ranks = np.argsort(np.argsort(np.abs(d))) + 1.0
    w_obs = ranks[d > 0].sum()
    e = n * (n + 1) / 4
    return float(np.mean(np.abs(w_all - e) >= abs(w_obs - e) - 1e-9))


def test_wilcoxon_close_to_exact_permutation_p_n16():
    """Large-sample form vs the exact permutation p-value (all 2^16 sign flips).

    Checked for every attainable W+ at n = 16. The normal approximation with
    continuity correction is within 0.01 of the exact p wherever the exact p is
    <= 0.3 (within 0.0035 for p <= 0.1); its largest error at this n, 0.01036,
    is in the middle of the range (exact p ~ 0.46), so the overall bound is 0.0105.
    """
    n = 16
    signs, ranks = flips_and_ranks(n)
    w_all = signs @ ranks
    e = n * (n + 1) / 4
    worst = {0.1: 0.0, 0.3: 0.0, 1.0: 0.0}
    values, first = np.unique(w_all, return_index=True)
    assert values.size == n * (n + 1) // 2 + 1
    for w, idx in zip(values, first):
        d = np.where(signs[idx] > 0, ranks, -ranks) * 0.37  # |d| ranks 1..16, W+ = w
        exact = float(np.mean(np.abs(w_all - e) >= abs(w - e) - 1e-9))
        err = abs(wilcoxon_p(d) - exact)
        for thr in worst:
            if exact <= thr:
                worst[thr] = max(worst[thr], err)
    assert worst[0.1] <= 0.0035, worst
    assert worst[0.3] <= 0.01, worst
    assert worst[1.0] <= 0.0105, worst
    # And on random continuous data (no ties), small p-values included.
    rng = np.random.default_rng(11)
    for shift in [0.0, 0.3, 0.6, 0.9, 1.2]:
        for _ in range(3):
            d = rng.normal(shift, 1.0, n)
            exact = exact_wilcoxon_p(d, w_all)
            tol = 0.01 if exact <= 0.3 else 0.0105
            assert abs(wilcoxon_p(d) - exact) <= tol, (shift, wilcoxon_p(d), exact)


def brute_wilcoxon_p(d):
    """O(n^2) reference: average ranks by counting, tie-corrected variance, continuity."""
    d = np.asarray([x for x in d if x != 0], dtype=float)
    a = np.abs(d)
    n = len(d)
    ranks = np.array([np.sum(a < x) + (np.sum(a == x) + 1) / 2 for x in a])
    w = ranks[d > 0].sum()
    _, t = np.unique(a, return_counts=True)
    var = n * (n + 1) * (2 * n + 1) / 24 - np.sum(t**3 - t) / 48
    z = max(abs(w - n * (n + 1) / 4) - 0.5, 0) / math.sqrt(var)
    return math.erfc(z / math.sqrt(2))


def test_wilcoxon_matches_reference_with_ties_and_zeros():
    rng = np.random.default_rng(5)
    for shift in [0.0, 0.3, -0.7]:
        d = np.round(rng.normal(shift, 1.0, 300) * 2) / 2  # heavy ties and zeros
        assert np.sum(d == 0) > 0
        assert wilcoxon_p(d) == pytest.approx(brute_wilcoxon_p(d), rel=1e-12)
    # Hand-computed: d = [1, 2, -3, 4]: W+ = 7, E = 5, V = 7.5, z = 1.5 / sqrt(7.5).
    assert wilcoxon_p([1.0, 2.0, -3.0, 4.0]) == pytest.approx(math.erfc(1.5 / math.sqrt(7.5) / math.sqrt(2)))
    # All |d| tied: W+ = 2.5 * 3 = 7.5, E = 5, V = 4*5*9/24 - 60/48 = 6.25.
    assert wilcoxon_p([1.0, 1.0, 1.0, -1.0]) == pytest.approx(math.erfc(2.0 / 2.5 / math.sqrt(2)))


def test_wilcoxon_handles_a_million_values():
    rng = np.random.default_rng(8)
    d = rng.normal(0.01, 1.0, 10**6)
    p = wilcoxon_p(d)
    assert type(p) is float and p < 1e-10  # shift of 0.01 sd is detected at n = 1e6
    p0 = wilcoxon_p(rng.normal(0.0, 1.0, 10**6))
    assert 0.0 <= p0 <= 1.0


# ----------------------------------------------------------------------------- test sizes and power


@pytest.mark.parametrize("ties", [False, True], ids=["continuous", "rounded_ties"])
def test_sign_and_wilcoxon_size_under_null(ties):
    reps, n = 2000, 60
    rng = np.random.default_rng(2024 + ties)
    data = rng.normal(0.0, 1.0, (reps, n))
    if ties:
        data = np.round(data * 2) / 2  # symmetric, with ties and zeros
    rej_sign = rej_wil = 0
    for d in data:
        rej_sign += sign_test_p(d) < 0.05
        rej_wil += wilcoxon_p(d) < 0.05
    se = se_rate(0.05, reps)
    rate_sign, rate_wil = rej_sign / reps, rej_wil / reps
    assert rate_sign <= 0.05 + K_SE * se, rate_sign  # exact test: conservative
    assert abs(rate_wil - 0.05) <= K_SE * se, rate_wil
    if not ties:
        # Without zeros the sign test's size is known exactly: P(p(K) < 0.05), K ~ Bin(n, 1/2).
        size = sum(math.comb(n, k) for k in range(n + 1) if brute_sign_p(k, n) < 0.05) / 2**n
        assert abs(rate_sign - size) <= K_SE * se_rate(size, reps), (rate_sign, size)


def test_sign_and_wilcoxon_power_under_shift():
    reps, n = 500, 60
    rng = np.random.default_rng(77)
    data = rng.normal(0.8, 1.0, (reps, n))
    assert np.mean([sign_test_p(d) < 0.05 for d in data]) >= 0.98
    assert np.mean([wilcoxon_p(d) < 0.05 for d in data]) >= 0.99
    assert np.mean([wilcoxon_p(-d) < 0.05 for d in data]) >= 0.99  # two-sided


def test_tests_with_no_nonzero_difference():
    for d in ([], np.zeros(10), [0.0, np.nan]):
        assert sign_test_p(d) is None
        assert wilcoxon_p(d) is None


# ----------------------------------------------------------------------------- paired


def test_paired_values():
    rng = np.random.default_rng(4)
    a = rng.normal(1.0, 1.0, 400)
    b = a + rng.normal(0.3, 0.5, 400)
    b[:5] = a[:5]  # a few exact ties
    r = paired(a, b)
    dumps_strict(r)
    diff = b - a
    assert r["n"] == 400
    assert r["diff"] == mean_ci(diff)
    assert r["share_first_better"] == pytest.approx(np.mean(diff > 0))
    assert r["share_first_better_ci95"] == proportion_ci(int(np.sum(diff > 0)), 400)["ci95"]
    assert r["sign_test_p"] == sign_test_p(diff)
    assert r["wilcoxon_p"] == wilcoxon_p(diff)
    assert r["sign_test_p"] < 1e-10 and r["wilcoxon_p"] < 1e-10
    with pytest.raises(ValueError):
        paired(a, b[:-1])


def test_paired_all_zero_and_empty():
    x = np.arange(10.0)
    r = paired(x, x)
    dumps_strict(r)
    assert r["diff"]["mean"] == 0.0 and r["diff"]["ci95"] == [0.0, 0.0]
    assert r["share_first_better"] == 0.0
    assert r["sign_test_p"] is None and r["wilcoxon_p"] is None
    e = paired([], [])
    dumps_strict(e)
    assert e["n"] == 0 and e["share_first_better"] is None and e["share_first_better_ci95"] == [None, None]
    assert e["diff"]["mean"] is None and e["sign_test_p"] is None


# ----------------------------------------------------------------------------- scipy behind the wrappers


def random_differences(rng, n):
    """Paired differences of one of four kinds: continuous, heavy ties and zeros, light ties, many zeros."""
    kind = int(rng.integers(4))
    x = rng.normal(float(rng.choice([0.0, 0.1, 0.3, 1.0])), 1.0, n)
    if kind == 1:
        x = np.round(x * 2) / 2
    elif kind == 2:
        x = np.round(x * 20) / 20
    elif kind == 3:
        x[rng.random(n) < 0.2] = 0.0
    return x


def test_tests_match_the_pre_redesign_code_on_random_inputs():
    rng = np.random.default_rng(31)
    for n in rng.integers(1, 300, 400):
        d = random_differences(rng, int(n))
        for new_p, old_p, rtol in ((sign_test_p(d), old.sign_test_p(d), SIGN_RTOL_SMALL_N),
                                   (wilcoxon_p(d), old.wilcoxon_p(d), WILCOXON_RTOL)):
            if old_p is None:
                assert new_p is None
            else:
                assert type(new_p) is float and new_p == pytest.approx(old_p, rel=rtol, abs=0.0), (n, new_p, old_p)


def test_wilson_matches_the_pre_redesign_code_at_every_k():
    for n in (1, 2, 3, 10, 57, 100, 999, 2000):
        for k in range(n + 1):
            new, ref = proportion_ci(k, n), old.proportion_ci(k, n)
            assert new["share"] == ref["share"] and new["n"] == ref["n"]
            assert new["ci95"] == pytest.approx(ref["ci95"], rel=0.0, abs=WILSON_ATOL), (k, n)
            lo, hi = new["ci95"]
            assert type(lo) is float and type(hi) is float
            assert 0.0 <= lo <= k / n <= hi <= 1.0
            assert (lo == 0.0) == (k == 0) and (hi == 1.0) == (k == n), (k, n, lo, hi)  # exact ends, only there
    n = 10**6
    for k in (1, 2, 17, n // 2, n - 1):
        assert proportion_ci(k, n)["ci95"] == pytest.approx(old.proportion_ci(k, n)["ci95"], rel=0.0, abs=WILSON_ATOL)


def test_p_values_are_plain_floats_in_the_unit_interval():
    balanced = np.array([1.0, -1.0] * 20)  # k = n / 2: sign-test p is exactly 1
    assert sign_test_p(balanced) == 1.0 and type(sign_test_p(balanced)) is float
    assert wilcoxon_p(balanced) == 1.0  # W+ = E: z = 0
    assert wilcoxon_p([1.0]) == 1.0 and sign_test_p([1.0]) == 1.0  # one difference: no evidence
    rng = np.random.default_rng(32)
    for n in (2, 5, 30, 500):
        for shift in (0.0, 0.5, 3.0):
            d = rng.normal(shift, 1.0, n)
            for p in (sign_test_p(d), wilcoxon_p(d)):
                assert type(p) is float and 0.0 <= p <= 1.0


def test_tests_drop_non_finite_values():
    rng = np.random.default_rng(33)
    d = np.round(rng.normal(0.2, 1.0, 200) * 4) / 4
    dirty = np.concatenate([d[:50], [np.nan, np.inf], d[50:], [-np.inf]])
    assert sign_test_p(dirty) == sign_test_p(d)
    assert wilcoxon_p(dirty) == wilcoxon_p(d)
    assert wilcoxon_p(np.concatenate([d, np.zeros(30)])) == wilcoxon_p(d)  # zeros dropped (zero_method "wilcox")


def test_stats_re_exports_the_summary_builders():
    from carx_jax.stats import PAIRED_FIELDS, SUMMARY_FIELDS, summarize, summary_markdown

    assert summarize is aggregate.summarize and summary_markdown is tables.summary_markdown
    assert SUMMARY_FIELDS == aggregate.SUMMARY_FIELDS and PAIRED_FIELDS == aggregate.PAIRED_FIELDS
    assert set(stats.__all__) >= {"mean_ci", "proportion_ci", "per_step_ci", "sign_test_p", "wilcoxon_p",
                                  "paired", "summarize", "summary_markdown", "Z95"}
    for name in stats.__all__:
        assert getattr(stats, name) is not None
    with pytest.raises(AttributeError, match="no_such_thing"):
        stats.no_such_thing  # noqa: B018
