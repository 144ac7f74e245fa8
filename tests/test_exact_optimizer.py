"""agent.optimizer = exact: the continuous minimiser of the one-step J on [u_min, u_max].

Checked against the grid (never a larger J, within a cell of its choice), against a plain NumPy
minimisation written here (a fine scan refined by SciPy's bounded scalar search), and on the
exactly symmetric states that decide the first exploratory move.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize_scalar
from test_grid_search import random_states

import carx_jax
from carx_jax.agent import efe

N, D, J_SLOT = 3000, 6, 4


def _numpy_j(mu, lam, alpha, beta, x0, j, goal_mean, goal_var, eta, form, terms):
    """J(u) of the module docstring of carx_jax.agent.efe, straight from its terms (vectorised in u)."""
    lam_inv = np.linalg.inv(lam)
    scale = 1.0 if form == "paper" else 2.0

    def value(u):
        u = np.atleast_1d(np.asarray(u, float))
        x = np.repeat(x0[None], u.size, axis=0)
        x[:, j] = u
        m = x @ mu
        q = np.einsum("ni,ij,nj->n", x, lam_inv, x)
        total = np.zeros(u.size)
        if "goal" in terms:
            total += scale * (m - goal_mean) ** 2 / (2 * goal_var)
        if "variance" in terms:
            total += scale * beta / (alpha - 1) * (q + 1) / (2 * goal_var)
        if "info_gain" in terms:
            total -= scale * 0.5 * np.log(q + 1)
        if "control_prior" in terms:
            total += 0.5 * eta * u**2
        return total

    return value


def _reference_min(value, lo, hi):
    """min J on [lo, hi]: a scan of 4001 points, each local minimum of the scan refined by a bounded
    Brent search on its two neighbouring cells; the ends count too."""
    u = np.linspace(lo, hi, 4001)
    v = value(u)
    best = min(v[0], v[-1])
    local = np.flatnonzero((v[1:-1] <= v[:-2]) & (v[1:-1] <= v[2:])) + 1
    for i in local:
        r = minimize_scalar(lambda t: value(t)[0], bounds=(u[i - 1], u[i + 1]), method="bounded",
                            options={"xatol": 1e-13})
        best = min(best, r.fun, v[i])
    return best


def _states(rng, zero_u_block):
    beliefs, x0, params = random_states(rng, N, D, J_SLOT, zero_u_block)
    return beliefs, x0, params


def _run(beliefs, x0, params, limits, n_grid, form, terms, search):
    lim = (jnp.asarray(limits[0]), jnp.asarray(limits[1]))
    f = jax.jit(jax.vmap(lambda b, x, p: efe.act(b, x, J_SLOT, lim, p, n_grid=n_grid, form=form, terms=terms,
                                                     search=search)))
    u, info = f(beliefs, x0, params)
    return np.asarray(u), np.asarray(info.efe)


@pytest.mark.parametrize("zero_u_block", [False, True], ids=["general", "exact-tie-state"])
@pytest.mark.parametrize("terms,limits,form", [
    (efe.TERMS, (-1.0, 1.0), "paper"),
    (efe.TERMS, (-0.3, 2.0), "legacy"),
    (("goal", "variance", "info_gain"), (-1.0, 1.0), "paper"),
    (("goal", "info_gain", "control_prior"), (-2.0, 0.5), "paper"),
], ids=["paper", "asymmetric-legacy", "no-prior", "no-variance"])
def test_exact_is_no_worse_than_the_grid_and_within_a_cell(rng, zero_u_block, terms, limits, form):
    beliefs, x0, params = _states(rng, zero_u_block)
    n_grid = 999
    u_g, j_g = _run(beliefs, x0, params, limits, n_grid, form, terms, "full")
    u_e, j_e = _run(beliefs, x0, params, limits, n_grid, form, terms, "exact")
    assert np.all(np.isfinite(u_e)) and np.all((u_e >= limits[0]) & (u_e <= limits[1]))
    scale = np.maximum(1.0, np.abs(j_g))
    assert np.all(j_e <= j_g + 1e-12 * scale), np.max(j_e - j_g)
    cell = (limits[1] - limits[0]) / (n_grid - 1)
    far = np.abs(u_e - u_g) > cell
    # far from the grid's choice only where another minimum is as low as the grid's to within the grid's own
    # quantisation error (J's curvature times a cell squared): two minima of nearly the same depth
    assert far.mean() < 0.01, far.mean()
    assert np.all(j_g[far] - j_e[far] < 1e-4 * scale[far])


@pytest.mark.parametrize("terms,limits", [(efe.TERMS, (-1.0, 1.0)), (("goal", "variance", "info_gain"), (-0.5, 1.5))],
                         ids=["paper", "asymmetric-no-prior"])
def test_exact_matches_a_numpy_scipy_minimisation(rng, terms, limits):
    beliefs, x0, params = _states(rng, False)
    u_e, j_e = _run(beliefs, x0, params, limits, 999, "paper", terms, "exact")
    chol = np.asarray(beliefs.chol)
    for i in range(200):
        value = _numpy_j(np.asarray(beliefs.mean[i]), chol[i] @ chol[i].T, float(beliefs.alpha[i]),
                         float(beliefs.beta[i]), np.asarray(x0[i]), J_SLOT, float(params.goal_mean[i]),
                         float(params.goal_var[i]), float(params.eta[i]), "paper", terms)
        ref = _reference_min(value, *limits)
        tol = 1e-9 * max(1.0, abs(ref))
        assert j_e[i] <= ref + tol, (i, j_e[i], ref)
        assert j_e[i] >= ref - tol, (i, j_e[i], ref)  # the reference is a true minimum: exact cannot go below it
        assert value(u_e[i])[0] == pytest.approx(j_e[i], rel=1e-10, abs=1e-10)  # its J is J at its u


def test_symmetric_states_pick_the_smaller_mirror_and_exact_zeros(rng):
    beliefs, x0, params = _states(rng, True)
    u_e, j_e = _run(beliefs, x0, params, (-1.0, 1.0), 999, "paper", efe.TERMS, "exact")
    assert np.all(u_e <= 0.0)  # the smaller of the mirror minimisers
    assert np.any(u_e < 0.0) and np.any(u_e == 0.0)  # both kinds occur in these states
    assert not np.any(np.signbit(u_e) & (u_e == 0.0))  # a zero is +0, never -0
    # J really is symmetric there: J(u) = J(-u) at the chosen u, by the moments
    mom = jax.vmap(lambda b, x: efe.moments(b, x, J_SLOT))(beliefs, x0)
    assert np.all(np.asarray(mom.s) == 0.0) and np.all(np.asarray(mom.w) == 0.0)


def test_exact_keeps_the_inactive_phase_exactly_zero():
    """The paper's agents start with every past control 0: the exact optimiser must keep u exactly 0
    while J's minimum is at 0 (as the grid does), not some +-1e-17 from a root-finder."""
    base = ["episodes=4", "steps=40", "output.figures=false"]
    noise = np.random.default_rng(0).standard_normal((4, 41, 2))
    grid = carx_jax.rollout(carx_jax.load_config(base), noise)
    exact = carx_jax.rollout(carx_jax.load_config(base + ["agent.optimizer=exact"]), noise)
    ug, ue = np.asarray(grid.u), np.asarray(exact.u)
    first_g = np.argmax(np.any(ug != 0, axis=2), axis=1)
    first_e = np.argmax(np.any(ue != 0, axis=2), axis=1)
    assert np.all(first_g > 0)
    np.testing.assert_array_equal(first_e, first_g)  # the same first move, at the same step
    assert np.all(ue[np.arange(4), first_e] <= 0)  # and negative or zero, per agent, as the grid's
    k = first_g.min()
    assert np.all(ue[:, :k] == 0.0) and not np.any(np.signbit(ue[:, :k]))


def test_optimizer_grid_is_grid_search_full_to_the_bit():
    noise = np.random.default_rng(1).standard_normal((3, 31, 2))
    base = ["steps=30", "output.figures=false"]
    a = carx_jax.rollout(carx_jax.load_config(base + ["agent.grid_search=full"]), noise)
    b = carx_jax.rollout(carx_jax.load_config(base + ["agent.optimizer=grid"]), noise)
    for name in a._fields:
        assert np.array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name))), name
