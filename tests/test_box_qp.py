"""The box-constrained QP solver (carx_jax.qp) against SciPy's bounded least squares on random QPs.

The oracle: with H = L L', 0.5 v'Hv + g'v = 0.5 |L'v + L^-1 g|^2 + const, so the QP is the
bounded least-squares problem min |A v - b|, A = L', b = -L^-1 g, on the same box, solved by
``scipy.optimize.lsq_linear(method="bvls")`` (an active-set method written independently of
ours). Each oracle answer is checked to have converged and to satisfy the KKT conditions.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import lsq_linear

import carx_jax  # noqa: F401  (float64)
from carx_jax import qp

QP_TOL = 1e-6  # the solution against the oracle's, max abs
KKT_TOL = 1e-8  # the oracle's own KKT residual, relative


def random_qp(rng, n, cond, box="mixed"):
    u, _ = np.linalg.qr(rng.standard_normal((n, n)))
    ev = np.exp(rng.uniform(0.0, np.log(cond), n))
    h = u @ np.diag(ev) @ u.T
    h = 0.5 * (h + h.T)
    g = rng.standard_normal(n) * np.sqrt(ev.max()) * rng.uniform(0.2, 5.0)
    if box == "mixed":
        lo, hi = -rng.uniform(0.0, 1.0, n), rng.uniform(0.0, 1.0, n)
    elif box == "wide":  # no bound can be active
        x = np.linalg.solve(h, -g)
        lo, hi = x - 1.0 - rng.uniform(0, 1, n), x + 1.0 + rng.uniform(0, 1, n)
    elif box == "tight":  # every bound active: the unconstrained minimiser lies far outside a small box
        x = np.linalg.solve(h, -g)
        lo = rng.uniform(-1e-3, 0.0, n)
        hi = lo + 1e-3
        g = g + h @ (-x) + np.sign(rng.standard_normal(n)) * 1e3 * ev.max()  # push every coordinate out
    return h, g, lo, hi


def oracle(h, g, lo, hi):
    chol = np.linalg.cholesky(h)
    res = lsq_linear(chol.T, -np.linalg.solve(chol, g), bounds=(lo, hi), method="bvls", tol=1e-15,
                     max_iter=10_000)
    assert res.status > 0, res.message
    v = res.x
    grad = h @ v + g  # KKT: grad >= 0 at lo, <= 0 at hi, 0 between
    scale = 1.0 + np.abs(g).max()
    free = (v > lo + 1e-12) & (v < hi - 1e-12)
    assert np.all(np.abs(grad[free]) <= KKT_TOL * scale * np.abs(h).max()), "oracle off its KKT point"
    return v


solve = jax.jit(qp.solve, static_argnames=("iters",))


def steps_for(n):
    """Enough dual active-set steps for any of these random problems: every bound may join, and a few leave."""
    return 3 * n + 4


def assert_kkt(h, g, lo, hi, v, tol=1e-7):
    """Our own optimality check, independent of the oracle: in the box, and the gradient pointing out of it."""
    scale = (1.0 + np.abs(g).max()) * tol
    assert np.all(v >= lo - 1e-12) and np.all(v <= hi + 1e-12)
    grad = h @ v + g
    at_lo, at_hi = np.isclose(v, lo, rtol=0, atol=1e-10), np.isclose(v, hi, rtol=0, atol=1e-10)
    assert np.all(np.abs(grad[~at_lo & ~at_hi]) <= scale)
    assert np.all(grad[at_lo & ~at_hi] >= -scale) and np.all(grad[at_hi & ~at_lo] <= scale)


def test_prepare_rejects_what_is_not_positive_definite_and_binds_the_inverse():
    with pytest.raises(ValueError, match="positive definite"):
        qp.prepare(np.diag([1.0, 0.0]))
    with pytest.raises(ValueError, match="symmetric"):
        qp.prepare(np.array([[2.0, 1.0], [0.0, 2.0]]))
    with pytest.raises(ValueError, match="square"):
        qp.prepare(np.ones((2, 3)))
    h, *_ = random_qp(np.random.default_rng(0), 12, 1e4)
    p = qp.prepare(h)
    np.testing.assert_allclose(p.h @ p.w, np.eye(12), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(p.w, p.w.T)


def test_one_dimension_is_the_clipped_minimiser():
    p = qp.prepare(np.array([[4.0]]))
    for g, want in [(-2.0, 0.5), (-8.0, 1.0), (8.0, -1.0)]:
        s = solve(p, jnp.array([g]), jnp.array([-1.0]), jnp.array([1.0]))
        assert float(s.v[0]) == pytest.approx(want, abs=1e-15) and bool(s.converged)


@pytest.mark.parametrize("seed", range(4))
def test_random_qps_match_the_oracle(seed):
    rng = np.random.default_rng(seed)
    active_seen = inactive_seen = 0
    for _ in range(30):
        n = int(rng.choice([1, 3, 8, 20, 30]))  # a few sizes: one compile each
        h, g, lo, hi = random_qp(rng, n, 10 ** rng.uniform(0, 6))
        want = oracle(h, g, lo, hi)
        got = solve(qp.prepare(h), g, lo, hi, iters=steps_for(n))
        v = np.asarray(got.v)
        np.testing.assert_allclose(v, want, rtol=0, atol=QP_TOL)
        assert bool(got.converged)
        assert_kkt(h, g, lo, hi, v)
        at_bound = np.isclose(want, lo, atol=1e-12, rtol=0) | np.isclose(want, hi, atol=1e-12, rtol=0)
        active_seen += at_bound.sum()
        inactive_seen += (~at_bound).sum()
    assert active_seen > 50 and inactive_seen > 50  # both kinds of coordinate were exercised


def test_no_bound_active_is_the_unconstrained_minimiser_after_no_step():
    rng = np.random.default_rng(10)
    for _ in range(10):
        h, g, lo, hi = random_qp(rng, 20, 1e4, box="wide")
        p = qp.prepare(h)
        got = solve(p, g, lo, hi, iters=1)  # the start is the answer: the one step changes nothing
        assert bool(got.converged)
        np.testing.assert_allclose(np.asarray(got.v), np.linalg.solve(h, -g), rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(got.v), oracle(h, g, lo, hi), rtol=0, atol=QP_TOL)


def test_every_bound_active_is_the_box_corner_the_gradient_points_to():
    rng = np.random.default_rng(11)
    for _ in range(10):
        h, g, lo, hi = random_qp(rng, 20, 1e3, box="tight")
        want = oracle(h, g, lo, hi)
        assert np.all(np.isclose(want, lo, rtol=0, atol=1e-12) | np.isclose(want, hi, rtol=0, atol=1e-12))
        got = solve(qp.prepare(h), g, lo, hi, iters=steps_for(20))
        assert bool(got.converged)
        np.testing.assert_allclose(np.asarray(got.v), want, rtol=0, atol=QP_TOL)


@pytest.mark.slow  # compiles the solver at four step counts (about 30 s)
def test_too_few_steps_say_so_and_more_steps_than_needed_change_nothing():
    rng = np.random.default_rng(12)
    short = 0
    for _ in range(20):
        h, g, lo, hi = random_qp(rng, 20, 1e4)
        p = qp.prepare(h)
        want = oracle(h, g, lo, hi)
        active = int((np.isclose(want, lo, rtol=0, atol=1e-12) | np.isclose(want, hi, rtol=0, atol=1e-12)).sum())
        if active >= 2:  # each step adds at most one bound: fewer steps than active bounds cannot finish
            few = solve(p, g, lo, hi, iters=active - 1)
            assert not bool(few.converged)
            short += 1
        enough = solve(p, g, lo, hi, iters=steps_for(20))
        more = solve(p, g, lo, hi, iters=steps_for(20) + 7)
        assert bool(enough.converged)
        np.testing.assert_array_equal(np.asarray(enough.v), np.asarray(more.v))  # a finished problem stays put
    assert short >= 10


def test_batched_under_vmap_and_scan_each_problem_as_alone():
    rng = np.random.default_rng(13)
    n, batch = 12, 16
    h, *_ = random_qp(rng, n, 1e3)
    p = qp.prepare(h)
    gs = rng.standard_normal((batch, n)) * 30.0
    lo, hi = -np.ones(n), np.ones(n)
    batched = jax.jit(jax.vmap(lambda g: qp.solve(p, g, lo, hi)))(gs)
    assert np.all(np.asarray(batched.converged))
    for b in range(batch):
        np.testing.assert_allclose(np.asarray(batched.v[b]), oracle(h, gs[b], lo, hi), rtol=0, atol=QP_TOL)
        np.testing.assert_array_equal(np.asarray(batched.v[b]), np.asarray(solve(p, gs[b], lo, hi).v))
    # a batch of another size, and per-problem boxes: the same bits for the same problem
    part = jax.jit(jax.vmap(lambda g, lo, hi: qp.solve(p, g, lo, hi)))(gs[:5], np.tile(lo, (5, 1)), np.tile(hi, (5, 1)))
    np.testing.assert_array_equal(np.asarray(part.v), np.asarray(batched.v[:5]))
    # inside a scan, as the MPC calls it
    _, path = jax.jit(lambda gs: jax.lax.scan(lambda c, g: (c, qp.solve(p, g, lo, hi).v), 0.0, gs))(jnp.asarray(gs))
    np.testing.assert_array_equal(np.asarray(path), np.asarray(batched.v))


def test_a_matrix_per_problem_and_two_nested_batches_each_problem_as_alone():
    """Stacked conditions give each episode its own H; a vectorised sweep adds an outer batch."""
    rng = np.random.default_rng(15)
    n = 8
    ps = [qp.prepare(random_qp(rng, n, 1e3)[0]) for _ in range(3)]
    stacked = jax.tree.map(lambda *a: np.stack(a), *ps)
    gs = rng.standard_normal((3, n)) * 30.0
    lo, hi = -np.ones(n), np.ones(n)
    per = jax.jit(jax.vmap(lambda p, g: qp.solve(p, g, lo, hi)))(stacked, gs)
    nested = jax.jit(jax.vmap(lambda p, g: jax.vmap(lambda g: qp.solve(p, g, lo, hi))(g)))(
        stacked, np.stack([gs] * 3, axis=1))
    for k in range(3):
        alone = np.asarray(solve(ps[k], gs[k], lo, hi).v)
        np.testing.assert_array_equal(np.asarray(per.v[k]), alone)
        np.testing.assert_array_equal(np.asarray(nested.v[k, k]), alone)
        np.testing.assert_allclose(alone, oracle(np.asarray(ps[k].h), gs[k], lo, hi), rtol=0, atol=QP_TOL)


def test_jit_and_no_jit_agree_and_float32_runs():
    rng = np.random.default_rng(14)
    h, g, lo, hi = random_qp(rng, 10, 100.0)
    p = qp.prepare(h)
    a, b = qp.solve(p, g, lo, hi), solve(p, g, lo, hi)
    np.testing.assert_array_equal(np.asarray(a.v), np.asarray(b.v))
    p32 = qp.prepare(h, np.float32)
    s32 = solve(p32, g.astype(np.float32), lo.astype(np.float32), hi.astype(np.float32))
    assert s32.v.dtype == jnp.float32 and bool(s32.converged)
    np.testing.assert_allclose(np.asarray(s32.v), oracle(h, g, lo, hi), rtol=0, atol=1e-3)
