"""Exact Normal-Gamma filtering for the ARX likelihood y = theta' x + e, e ~ N(0, 1/tau).

Prior and posterior (paper, eqs. for the prior and the exact posterior, Sec. 3.2):

    theta | tau ~ N(mu, (tau Lambda)^-1),   tau ~ Gamma(alpha, beta).

After one observation (x, y) the paper writes

    Lambda' = Lambda + x x',   mu' = Lambda'^-1 (x y + Lambda mu),
    alpha'  = alpha + 1/2,     beta' = beta + (y^2 - mu''Lambda'mu' + mu'Lambda mu)/2.

We compute the same posterior in an equivalent, numerically sound form. With
r = x' Lambda^-1 x and the prediction error e = y - mu' x,

    mu'   = mu + Lambda^-1 x e / (1 + r),     beta' = beta + e^2 / (2 (1 + r)),

so beta only ever grows (no cancellation of large quadratic forms), and Lambda
is carried as its lower Cholesky factor L (Lambda = L L'), updated in place by a
rank-one Cholesky update: no inverse of a growing matrix is ever formed, and
Lambda stays symmetric positive definite by construction.

The posterior predictive of y for a regressor x is Student-t with 2 alpha
degrees of freedom, location mu' x and squared scale beta/alpha (1 + x' Lambda^-1 x)
(paper, posterior predictive equation).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular
from jax.scipy.special import gammaln

from carx_jax.types import Array


class NormalGamma(NamedTuple):
    """Normal-Gamma belief over (theta, tau) of one agent."""

    mean: Array  # (D,)     mu
    chol: Array  # (D, D)   lower Cholesky factor of the precision Lambda
    alpha: Array  # ()
    beta: Array  # ()


class Predictive(NamedTuple):
    """Student-t posterior predictive of y for one regressor."""

    dof: Array
    loc: Array
    scale2: Array


def init(mean0: Array, precision0: Array, alpha0: Array, beta0: Array) -> NormalGamma:
    """Belief from prior parameters (precision0 must be symmetric positive definite)."""
    return NormalGamma(mean=mean0, chol=jnp.linalg.cholesky(precision0), alpha=alpha0, beta=beta0)


def precision(belief: NormalGamma) -> Array:
    """Lambda = L L'."""
    return belief.chol @ belief.chol.T


def solve(belief: NormalGamma, x: Array) -> Array:
    """Lambda^-1 x by two triangular solves (x may be (D,) or (D, K))."""
    w = solve_triangular(belief.chol, x, lower=True)
    return solve_triangular(belief.chol.T, w, lower=False)


def quad(belief: NormalGamma, x: Array) -> Array:
    """x' Lambda^-1 x = |L^-1 x|^2."""
    w = solve_triangular(belief.chol, x, lower=True)
    return jnp.dot(w, w)


def chol_rank1_update(chol: Array, x: Array) -> Array:
    """Lower Cholesky factor of L L' + x x' (classic rank-one update, O(D^2)).

    Exact zeros are kept: where x and the matching column of L are zero, the
    rotation is the identity (c = 1, s = 0), so a block-diagonal factor stays
    block-diagonal to the bit.
    """
    d = chol.shape[0]
    rows = jnp.arange(d)
    for k in range(d):  # D is small and static: unrolled
        lkk = chol[k, k]
        r = jnp.sqrt(lkk * lkk + x[k] * x[k])
        c = r / lkk
        s = x[k] / lkk
        below = rows > k
        col = jnp.where(below, (chol[:, k] + s * x) / c, chol[:, k]).at[k].set(r)
        x = jnp.where(below, c * x - s * col, x)
        chol = chol.at[:, k].set(col)
    return chol


def update(belief: NormalGamma, x: Array, y: Array) -> NormalGamma:
    """Posterior after observing y with regressor x (exact conjugate update)."""
    gain = solve(belief, x)
    r = jnp.dot(x, gain)
    err = y - jnp.dot(belief.mean, x)
    denom = 1.0 + r
    return NormalGamma(
        mean=belief.mean + gain * (err / denom),
        chol=chol_rank1_update(belief.chol, x),
        alpha=belief.alpha + 0.5,
        beta=belief.beta + 0.5 * err * err / denom,
    )


def predictive(belief: NormalGamma, x: Array) -> Predictive:
    """Student-t predictive of y for regressor x."""
    return Predictive(
        dof=2.0 * belief.alpha,
        loc=jnp.dot(belief.mean, x),
        scale2=belief.beta / belief.alpha * (1.0 + quad(belief, x)),
    )


def student_t_logpdf(y: Array, pred: Predictive) -> Array:
    """log of the location-scale Student-t density at y."""
    nu = pred.dof
    z2 = (y - pred.loc) ** 2 / (nu * pred.scale2)
    return (
        gammaln(0.5 * (nu + 1.0))
        - gammaln(0.5 * nu)
        - 0.5 * jnp.log(jnp.pi * nu * pred.scale2)
        - 0.5 * (nu + 1.0) * jnp.log1p(z2)
    )


def gaussian_nll(y: Array, mean: Array, var: Array) -> Array:
    """-log N(y; mean, var)."""
    return 0.5 * jnp.log(2.0 * jnp.pi * var) + 0.5 * (y - mean) ** 2 / var
