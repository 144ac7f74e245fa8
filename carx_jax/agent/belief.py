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
rank-one Cholesky update in product form (:func:`chol_rank1_update`): no
inverse of a growing matrix is ever formed, and Lambda stays symmetric positive
definite by construction.

The posterior predictive of y for a regressor x is Student-t with 2 alpha
degrees of freedom, location mu' x and squared scale beta/alpha (1 + x' Lambda^-1 x)
(paper, posterior predictive equation).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
from jax.scipy.special import gammaln

from carx_jax import linalg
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


def precision(belief: NormalGamma) -> Array:
    """Lambda = L L', exactly symmetric (the lower triangle mirrored from the upper one).

    XLA's product need not round (i, j) and (j, i) alike inside a compiled function.
    """
    full = belief.chol @ belief.chol.T
    upper = jnp.triu(full)
    return upper + jnp.triu(full, 1).T


def forward(chol: Array, b: Array) -> Array:
    """L^-1 b by forward substitution, unrolled over the (small, static) dimension.

    Written out rather than calling a triangular-solve kernel: under vmap this is a
    handful of elementwise vector operations, where a batched LAPACK solve would be
    one tiny library call per episode.
    """
    d = chol.shape[0]
    out = []
    for i in range(d):
        acc = b[i]
        for k in range(i):
            acc = acc - chol[i, k] * out[k]
        out.append(acc / chol[i, i])
    return jnp.stack(out)


def backward(chol: Array, b: Array) -> Array:
    """L'^-1 b by back substitution (L lower triangular)."""
    d = chol.shape[0]
    out = [None] * d
    for i in reversed(range(d)):
        acc = b[i]
        for k in range(i + 1, d):
            acc = acc - chol[k, i] * out[k]
        out[i] = acc / chol[i, i]
    return jnp.stack(out)


def quad(belief: NormalGamma, x: Array) -> Array:
    """x' Lambda^-1 x = |L^-1 x|^2."""
    w = forward(belief.chol, x)
    return linalg.dot(w, w)


def chol_rank1_update(chol: Array, x: Array, z: Array | None = None) -> Array:
    """Lower Cholesky factor of L L' + x x', in product form: L' = L M.

    With z = L^-1 x, L L' + x x' = L (I + z z') L', and the Cholesky factor M of
    I + z z' is known in closed form: with t_0 = 1 and t_k = t_{k-1} + z_k^2,

        M_kk = d_k = sqrt(t_k / t_{k-1}),   M_ik = z_i v_k (i > k),  v_k = z_k / sqrt(t_k t_{k-1}).

    So column k of L M is d_k L_k + v_k S_k with S_k = sum_{i>k} z_i L_i (L_i the
    columns of L): O(D^2) work, the suffix sums S_k built from the last column back.
    Every quantity is positive (no cancellation), and exact zeros are kept: where
    z_k = 0, d_k = 1 and v_k = 0, so column k is unchanged, and a block-diagonal L
    stays block-diagonal to the bit.
    """
    z = forward(chol, x) if z is None else z
    d = chol.shape[0]
    t = [jnp.ones_like(z[0])]
    for k in range(d):
        t.append(t[-1] + z[k] * z[k])  # sequential: the same additions in every program
    cols = [None] * d
    suffix = jnp.zeros_like(chol[:, 0])
    for k in reversed(range(d)):
        diag = jnp.sqrt(t[k + 1] / t[k])
        cols[k] = diag * chol[:, k] + (z[k] / jnp.sqrt(t[k + 1] * t[k])) * suffix
        suffix = suffix + z[k] * chol[:, k]
    return jnp.stack(cols, axis=1)


def update(belief: NormalGamma, x: Array, y: Array) -> NormalGamma:
    """Posterior after observing y with regressor x (exact conjugate update)."""
    return observe(belief, x, y)[0]


def observe(belief: NormalGamma, x: Array, y: Array) -> tuple[NormalGamma, Predictive]:
    """The predictive of y before the update, and the updated belief, sharing one solve."""
    z = forward(belief.chol, x)
    r = linalg.dot(z, z)
    gain = backward(belief.chol, z)
    loc = linalg.dot(belief.mean, x)
    err = y - loc
    denom = 1.0 + r
    pred = Predictive(dof=2.0 * belief.alpha, loc=loc, scale2=belief.beta / belief.alpha * denom)
    post = NormalGamma(
        mean=belief.mean + gain * (err / denom),
        chol=chol_rank1_update(belief.chol, x, z),
        alpha=belief.alpha + 0.5,
        beta=belief.beta + 0.5 * err * err / denom,
    )
    return post, pred


def predictive(belief: NormalGamma, x: Array) -> Predictive:
    """Student-t predictive of y for regressor x."""
    return Predictive(
        dof=2.0 * belief.alpha,
        loc=linalg.dot(belief.mean, x),
        scale2=belief.beta / belief.alpha * (1.0 + quad(belief, x)),
    )


def student_t_log_norm(alpha):
    """ln Gamma(alpha + 1/2) - ln Gamma(alpha): the Student-t density's normaliser for dof 2 alpha.

    Computed in plain Python (``math.lgamma``) for host-side tables; see
    :func:`student_t_logpdf`.
    """
    return math.lgamma(alpha + 0.5) - math.lgamma(alpha)


def student_t_logpdf(y: Array, pred: Predictive, log_norm: Array | None = None) -> Array:
    """log of the location-scale Student-t density at y.

    ``log_norm`` is ln Gamma((nu+1)/2) - ln Gamma(nu/2) when known in advance. The
    filter's alpha after k readings is alpha0 + k/2 in every episode, so the engine
    passes a per-step table computed once on the host: XLA's lgamma, fused
    differently into differently shaped programs, does not round alike to the last
    bit, and the table keeps results independent of the batch and of the device count.
    """
    nu = pred.dof
    z2 = (y - pred.loc) ** 2 / (nu * pred.scale2)
    if log_norm is None:
        log_norm = gammaln(0.5 * (nu + 1.0)) - gammaln(0.5 * nu)
    return log_norm - 0.5 * jnp.log(jnp.pi * nu * pred.scale2) - 0.5 * (nu + 1.0) * jnp.log1p(z2)
