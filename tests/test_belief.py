"""Normal-Gamma filter: recursive = batch posterior, predictive = sampling, invariants."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import belief_from
from oracle import batch_posterior

from carx_jax.agent import belief as ng
from carx_jax.episode import gaussian_nll

RTOL = 1e-10
Z_BOUND = 4.5  # |estimate - truth| / SE for Monte Carlo checks (false alarm ~ 7e-6 each)


def run_filter(X, y, mu0, lam0, a0, b0, jit=True):
    b = belief_from(jnp.asarray(mu0), jnp.asarray(lam0), jnp.asarray(a0), jnp.asarray(b0))
    upd = jax.jit(ng.update) if jit else ng.update
    for x, yy in zip(X, y):
        b = upd(b, jnp.asarray(x), jnp.asarray(yy))
    return b


@pytest.mark.parametrize("jit", [True, False])
@pytest.mark.parametrize("d,n", [(1, 5), (4, 30), (6, 90)])
def test_recursive_equals_batch_posterior(d, n, jit, rng):
    X = rng.standard_normal((n, d))
    y = X @ rng.standard_normal(d) + 0.3 * rng.standard_normal(n)
    mu0 = rng.standard_normal(d)
    A = rng.standard_normal((d, d))
    lam0 = A @ A.T + d * np.eye(d)
    a0, b0 = 2.0, 3.0
    post = run_filter(X, y, mu0, lam0, a0, b0, jit=jit)
    mu, lam, a, b = batch_posterior(X, y, mu0, lam0, a0, b0)
    np.testing.assert_allclose(post.mean, mu, rtol=RTOL, atol=1e-12)
    np.testing.assert_allclose(ng.precision(post), lam, rtol=RTOL, atol=1e-12)
    assert float(post.alpha) == a
    np.testing.assert_allclose(float(post.beta), b, rtol=RTOL)


def test_beta_grows_and_precision_stays_pd(rng):
    d = 4
    b = belief_from(jnp.zeros(d), jnp.eye(d), jnp.asarray(2.0), jnp.asarray(3.0))
    upd = jax.jit(ng.update)
    betas = [float(b.beta)]
    for _ in range(500):
        x = rng.standard_normal(d) * 10.0
        b = upd(b, jnp.asarray(x), jnp.asarray(rng.standard_normal() * 10.0))
        betas.append(float(b.beta))
    assert np.all(np.diff(betas) >= 0)
    lam = np.asarray(ng.precision(b))
    np.testing.assert_array_equal(lam, lam.T)
    assert np.all(np.linalg.eigvalsh(lam) > 0)
    assert np.all(np.diag(np.asarray(b.chol)) > 0)


def test_rank_one_update_matches_cholesky_and_keeps_exact_zeros(rng):
    d = 6
    A = rng.standard_normal((3, 3))
    lam = np.zeros((d, d))
    lam[:3, :3] = A @ A.T + 3 * np.eye(3)
    lam[3:, 3:] = np.eye(3) * 2.0
    x = np.concatenate([rng.standard_normal(3), np.zeros(3)])  # zeros in the second block
    L = ng.chol_rank1_update(jnp.linalg.cholesky(jnp.asarray(lam)), jnp.asarray(x))
    np.testing.assert_allclose(L, np.linalg.cholesky(lam + np.outer(x, x)), rtol=1e-12, atol=1e-14)
    assert np.all(np.asarray(L)[3:, :3] == 0.0)  # exactly, not approximately
    assert np.all(np.asarray(L)[3:, 3:] == np.asarray(jnp.linalg.cholesky(jnp.asarray(lam)))[3:, 3:])


def test_student_t_predictive_matches_posterior_sampling(rng):
    """Sample tau ~ Gamma, theta ~ N(mu, (tau Lambda)^-1), y ~ N(theta'x, 1/tau); compare."""
    d = 3
    X = rng.standard_normal((8, d))
    y = X @ np.array([0.5, -1.0, 0.3]) + 0.5 * rng.standard_normal(8)
    post = run_filter(X, y, np.zeros(d), np.eye(d), 2.0, 3.0)
    x_new = np.array([0.7, -0.2, 1.1])
    pred = ng.predictive(post, jnp.asarray(x_new))

    n = 400_000
    mu, lam = np.asarray(post.mean), np.asarray(ng.precision(post))
    a, b = float(post.alpha), float(post.beta)
    tau = rng.gamma(a, 1.0 / b, size=n)
    cov = np.linalg.inv(lam)
    theta = mu + (rng.standard_normal((n, d)) @ np.linalg.cholesky(cov).T) / np.sqrt(tau)[:, None]
    ys = theta @ x_new + rng.standard_normal(n) / np.sqrt(tau)

    # Mean and variance of a Student-t: loc and scale2 * nu / (nu - 2).
    nu, loc, s2 = float(pred.dof), float(pred.loc), float(pred.scale2)
    var = s2 * nu / (nu - 2)
    assert abs(ys.mean() - loc) < Z_BOUND * ys.std() / np.sqrt(n)
    # Compare tail probabilities (robust for heavy tails): P(|y - loc| < k s) for a few k.
    from math import gamma as G

    grid = np.linspace(-40, 40, 400_001)
    dens = G((nu + 1) / 2) / (G(nu / 2) * np.sqrt(nu * np.pi * s2)) * (1 + grid**2 / (nu * s2)) ** (-(nu + 1) / 2)
    for k in (0.5, 1.0, 2.0):
        inside = np.abs(grid) < k * np.sqrt(s2)
        p_t = np.trapezoid(dens * inside, grid)
        p_mc = np.mean(np.abs(ys - loc) < k * np.sqrt(s2))
        se = np.sqrt(p_t * (1 - p_t) / n)
        assert abs(p_mc - p_t) < Z_BOUND * se, (k, p_mc, p_t)
    # Variance: the sample variance has relative SE sqrt((2 + excess kurtosis) / n),
    # excess kurtosis 6 / (nu - 4) for a Student-t (finite for nu > 4, as here).
    assert nu > 4
    rel_se = np.sqrt((2 + 6 / (nu - 4)) / n)
    assert abs(ys.var() / var - 1) < Z_BOUND * rel_se


def test_logpdf_integrates_to_one_and_matches_formula():
    pred = ng.Predictive(dof=jnp.asarray(7.0), loc=jnp.asarray(0.3), scale2=jnp.asarray(0.8))
    grid = np.linspace(-60, 60, 600_001)
    dens = np.exp(np.asarray(jax.vmap(lambda v: ng.student_t_logpdf(v, pred))(jnp.asarray(grid))))
    np.testing.assert_allclose(np.trapezoid(dens, grid), 1.0, rtol=1e-6)
    nll = gaussian_nll(jnp.asarray(1.5), jnp.asarray(1.0), jnp.asarray(2.0))
    np.testing.assert_allclose(float(nll), 0.5 * np.log(2 * np.pi * 2.0) + 0.25 / 4.0 * 1.0, rtol=1e-14)
