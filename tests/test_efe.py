"""EFE grid: equals the paper's formula point by point; argmin with the lowest-index tie rule."""

import jax
import jax.numpy as jnp
import numpy as np
from conftest import belief_from
import pytest

import carx_jax
from carx_jax.agent import efe

RTOL = 1e-12


def random_belief(rng, d, zero_block=None):
    A = rng.standard_normal((d, d))
    lam = A @ A.T + np.eye(d)
    mu = rng.standard_normal(d)
    if zero_block is not None:  # the state while every past control is 0
        lam[zero_block, :] = 0.0
        lam[:, zero_block] = 0.0
        lam[zero_block, zero_block] = 1.0
        mu[zero_block] = 0.0
    b = belief_from(jnp.asarray(mu), jnp.asarray(lam), jnp.asarray(2.0 + rng.random() * 5), jnp.asarray(0.1 + rng.random()))
    return b, mu, lam


def paper_J(u, x0, j, mu, lam, a, b, m_star, v_star, eta, form="paper"):
    """The paper's final EFE equation plus -ln p(u), one point at a time, with the full x(u)."""
    x = x0.copy()
    x[j] = u
    q = x @ np.linalg.solve(lam, x)
    s = 1.0 if form == "paper" else 2.0
    return s * ((mu @ x - m_star) ** 2 + b / (a - 1) * (q + 1)) / (2 * v_star) - s * 0.5 * np.log(q + 1) + eta / 2 * u**2


@pytest.mark.parametrize("form", ["paper", "legacy"])
def test_grid_values_equal_pointwise_formula(rng, form):
    d, j = 6, 4
    limits = (jnp.asarray(-1.0), jnp.asarray(1.0))
    grid = efe.control_grid(*limits, 101)
    for _ in range(5):
        b, mu, lam = random_belief(rng, d)
        x0 = rng.standard_normal(d)
        x0[j] = 0.0
        p = efe.EFEParams(goal_mean=jnp.asarray(1.3), goal_var=jnp.asarray(0.7), eta=jnp.asarray(0.01))
        got = efe.efe_grid(b, jnp.asarray(x0), j, limits, p, n_grid=101, form=form)
        want = [paper_J(float(u), x0, j, mu, lam, float(b.alpha), float(b.beta), 1.3, 0.7, 0.01, form) for u in grid]
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=1e-12)


def test_chosen_control_is_first_argmin(rng):
    d, j = 4, 2
    limits = (jnp.asarray(-2.0), jnp.asarray(1.0))
    grid = efe.control_grid(*limits, 57)
    p = efe.EFEParams(goal_mean=jnp.asarray(0.5), goal_var=jnp.asarray(1.0), eta=jnp.asarray(1e-3))
    act = jax.jit(lambda b, x: efe.act(b, x, j, limits, p, n_grid=57))
    for _ in range(20):
        b, mu, lam = random_belief(rng, d)
        x0 = rng.standard_normal(d)
        x0[j] = 0.0
        u, info = act(b, jnp.asarray(x0))
        values = np.asarray(efe.efe_grid(b, jnp.asarray(x0), j, limits, p, n_grid=57))
        k = int(np.flatnonzero(values == values.min())[0])
        assert int(info.index) == k
        np.testing.assert_allclose(float(u), float(grid[k]), rtol=1e-15, atol=1e-15)
        assert -2.0 <= float(u) <= 1.0
        x = x0.copy()
        x[j] = float(u)
        np.testing.assert_allclose(float(info.pred_mean), mu @ x, rtol=RTOL)
        want_var = float(b.beta) / (float(b.alpha) - 1) * (x @ np.linalg.solve(lam, x) + 1)
        np.testing.assert_allclose(float(info.pred_var), want_var, rtol=RTOL)


@pytest.mark.parametrize("n", [3, 999, 1001])
def test_grid_is_exactly_symmetric_and_holds_midpoint(n):
    g = np.asarray(efe.control_grid(jnp.asarray(-1.0), jnp.asarray(1.0), n))
    assert g[0] == -1.0 and g[-1] == 1.0
    np.testing.assert_array_equal(g, -g[::-1])  # bitwise
    assert g[(n - 1) // 2] == 0.0
    assert np.all(np.diff(g) > 0)
    g2 = np.asarray(efe.control_grid(jnp.asarray(-0.5), jnp.asarray(1.5), n))
    assert g2[(n - 1) // 2] == 0.5 and g2[0] == -0.5 and g2[-1] == 1.5


def test_symmetric_tie_is_exact_and_lowest_index_wins(rng):
    """While past controls are 0 the control coefficients are exactly 0 and J is exactly symmetric."""
    d, j = 4, 2
    limits = (jnp.asarray(-1.0), jnp.asarray(1.0))
    grid = efe.control_grid(*limits, 999)
    # A belief whose variance scale is small, so the information gain pushes away from u = 0.
    b, _, _ = random_belief(rng, d, zero_block=[2, 3])
    b = b._replace(alpha=jnp.asarray(40.0), beta=jnp.asarray(0.5))
    x0 = np.array([0.8, -0.3, 0.0, 0.0])
    p = efe.EFEParams(goal_mean=jnp.asarray(1.0), goal_var=jnp.asarray(1.0), eta=jnp.asarray(1e-3))
    values = np.asarray(efe.efe_grid(b, jnp.asarray(x0), j, limits, p, n_grid=999))
    np.testing.assert_array_equal(values, values[::-1])  # exact symmetry, to the bit
    u, info = efe.act(b, jnp.asarray(x0), j, limits, p, n_grid=999)
    minima = np.flatnonzero(values == values.min())
    assert len(minima) == 2 and minima[0] + minima[1] == 998  # a genuine two-way tie
    assert int(info.index) == minima[0] and float(u) < 0
    assert float(u) == float(grid[minima[0]])  # the control grid's own value, to the bit


@pytest.mark.parametrize("s_j, m_shift", [(2.9526627e-166, 0.0), (1e-17, 0.25), (-3e-18, -0.5)])
def test_symmetric_to_working_precision_uses_the_tie_rule(s_j, m_shift):
    """A control coefficient too small to move m(u) - m* by one rounding: the computed J is
    symmetric, and every search returns the negative mirror (hypothesis found mu_j = 3e-166,
    where XLA's per-element rounding once let the full grid pick +1 and the stationary -1)."""
    d, j = 6, 4
    limits = (jnp.asarray(-1.0), jnp.asarray(1.0))
    mu = np.zeros(d)
    mu[0], mu[j] = m_shift, s_j
    b = belief_from(jnp.asarray(mu), jnp.asarray(0.31622777 * np.eye(d)), jnp.asarray(33.5), jnp.asarray(1.0))
    x0 = jnp.asarray([1.25, 2.75, 0.0, 0.0, 0.0, 0.0])
    p = efe.EFEParams(goal_mean=jnp.asarray(1.0), goal_var=jnp.asarray(10.0**0.5), eta=jnp.asarray(0.0))
    mom = efe.moments(b, x0, j)
    assert float(mom.s) != 0.0 and float(mom.w) == 0.0  # not the exact case
    assert bool(efe.exactly_symmetric(mom, limits, p))
    assert not bool(efe.exactly_symmetric(mom, limits))  # without the goal, only mu_j = 0 counts
    values = np.asarray(efe.efe_grid(b, x0, j, limits, p, n_grid=999))
    np.testing.assert_array_equal(values, values[::-1])
    minima = np.flatnonzero(values == values.min())
    assert len(minima) == 2 and minima[0] + minima[1] == 998  # the information gain pushes to the limits
    picks = {s: efe.act(b, x0, j, limits, p, n_grid=999, search=s) for s in ("full", "stationary", "exact")}
    for search, (u, info) in picks.items():
        assert float(u) == -1.0, search
        if search != "exact":
            assert int(info.index) == minima[0], search


def test_a_cross_precision_too_small_to_move_q_uses_the_tie_rule():
    """mu_j = 0 but w = (Lambda^-1 x0)_j = -1.3e-208 (a precision entry of 2.6e-207): q0 + 2 w u
    rounds to q0, the computed J is symmetric, and the negative mirror wins (the property tests'
    second near-tie, where the full and stationary searches once split)."""
    j = 4
    limits = (jnp.asarray(-0.05), jnp.asarray(0.05))
    lam = np.diag([4.30017641, 0.300176408, 0.300176408, 0.300176408, 0.300176408, 0.300176408])
    lam[0, 1:] = lam[1:, 0] = 2.61070973e-207
    mu = np.array([1.5, 1.5, 1.5, 1.5, 0.0, 1.5])
    b = belief_from(jnp.asarray(mu), jnp.asarray(lam), jnp.asarray(16.0), jnp.asarray(1.0))
    x0 = jnp.asarray([0.0625, 1.375, 1.75, 0.0, 0.0, 0.0])
    p = efe.EFEParams(goal_mean=jnp.asarray(0.0), goal_var=jnp.asarray(10.0**0.5), eta=jnp.asarray(0.0))
    mom = efe.moments(b, x0, j)
    assert float(mom.s) == 0.0 and float(mom.w) != 0.0
    assert bool(efe.exactly_symmetric(mom, limits, p)) and bool(efe.exactly_symmetric(mom, limits))
    values = np.asarray(efe.efe_grid(b, x0, j, limits, p, n_grid=999))
    np.testing.assert_array_equal(values, values[::-1])
    minima = np.flatnonzero(values == values.min())
    assert len(minima) == 2 and minima[0] + minima[1] == 998
    for search in ("full", "stationary", "exact"):
        u, info = efe.act(b, x0, j, limits, p, n_grid=999, search=search)
        assert float(u) == -0.05, search
        if search != "exact":
            assert int(info.index) == minima[0], search
    # a cross term that does move q breaks it
    lam[0, 1:] = lam[1:, 0] = 0.3
    b = belief_from(jnp.asarray(mu), jnp.asarray(lam), jnp.asarray(16.0), jnp.asarray(1.0))
    assert not bool(efe.exactly_symmetric(efe.moments(b, x0, j), limits, p))


def test_a_coefficient_that_moves_the_residual_breaks_the_symmetry():
    """Once mu_j u changes m(u) - m* by a rounding, J is asymmetric and the true side wins."""
    d, j = 6, 4
    limits = (jnp.asarray(-1.0), jnp.asarray(1.0))
    mu = np.zeros(d)
    mu[j] = 1e-6  # m(+1) is nearer the goal 1
    b = belief_from(jnp.asarray(mu), jnp.asarray(0.31622777 * np.eye(d)), jnp.asarray(33.5), jnp.asarray(1.0))
    x0 = jnp.asarray([1.25, 2.75, 0.0, 0.0, 0.0, 0.0])
    p = efe.EFEParams(goal_mean=jnp.asarray(1.0), goal_var=jnp.asarray(10.0**0.5), eta=jnp.asarray(0.0))
    assert not bool(efe.exactly_symmetric(efe.moments(b, x0, j), limits, p))
    for search in ("full", "stationary", "exact"):
        assert float(efe.act(b, x0, j, limits, p, n_grid=999, search=search)[0]) == 1.0, search
    # with the goal term off, m(u) does not enter J: symmetric again, the negative side wins
    terms = ("variance", "info_gain", "control_prior")
    assert bool(efe.exactly_symmetric(efe.moments(b, x0, j), limits, p, terms))
    for search in ("full", "stationary", "exact"):
        assert float(efe.act(b, x0, j, limits, p, n_grid=999, search=search, terms=terms)[0]) == -1.0, search


def test_first_exploratory_move_is_negative_in_rollout():
    """The paper's inactive start: u = 0 exactly until the tie breaks to the lowest index."""
    cfg = carx_jax.ExperimentConfig(episodes=8, steps=12)
    traj = carx_jax.simulate(cfg)
    u = np.asarray(traj.u)
    for e in range(u.shape[0]):
        for i in range(u.shape[2]):
            nz = np.flatnonzero(u[e, :, i] != 0.0)
            assert nz.size and nz[0] >= 1
            assert np.all(u[e, : nz[0], i] == 0.0)  # exactly zero, no round-off
            assert u[e, nz[0], i] < 0


def test_switchable_terms(rng):
    d, j = 4, 2
    limits = (jnp.asarray(-1.0), jnp.asarray(1.0))
    grid = efe.control_grid(*limits, 21)
    b, mu, lam = random_belief(rng, d)
    x0 = rng.standard_normal(d)
    x0[j] = 0.0
    p = efe.EFEParams(goal_mean=jnp.asarray(0.2), goal_var=jnp.asarray(0.5), eta=jnp.asarray(0.3))
    parts = {t: np.asarray(efe.efe_grid(b, jnp.asarray(x0), j, limits, p, n_grid=21, terms=(t,))) for t in efe.TERMS}
    total = np.asarray(efe.efe_grid(b, jnp.asarray(x0), j, limits, p, n_grid=21))
    np.testing.assert_allclose(sum(parts.values()), total, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(parts["control_prior"], 0.15 * np.asarray(grid) ** 2, rtol=1e-14)
    assert np.all(parts["info_gain"] <= 0)
