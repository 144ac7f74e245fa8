"""Expected free energy over a control grid and the MAP control (paper Sec. 3.2).

For a candidate control u the control-time regressor is x(u) = x0 + u e_j, where
x0 holds the memories with 0 in the current-control slot j. With the belief
(mu, Lambda, alpha, beta), m(u) = mu' x(u) and q(u) = x(u)' Lambda^-1 x(u), the
paper's final EFE plus the control prior -ln p(u) is (constants dropped)

    J(u) = (m(u) - m*)^2 / (2 v*)                    [goal]
         + beta/(alpha-1) (q(u) + 1) / (2 v*)          [variance]
         - ln(q(u) + 1) / 2                            [info_gain]
         + eta u^2 / 2                                 [control_prior]

``efe_form="legacy"`` is the published code's objective: the first three terms
doubled, the control prior unchanged (equivalently, the paper's with eta/2).

Only one entry of x(u) moves with u, so m is affine and q quadratic in u:

    m(u) = mu'x0 + mu_j u,   q(u) = x0'w + 2 w_j u + P_jj u^2,
    w = Lambda^-1 x0,  P_jj = (Lambda^-1)_jj,

and the whole grid costs a handful of scalars per agent, not a D-vector per
point. While every past control is 0, mu_j and w_j are exactly 0, so J is exactly
symmetric in u; the grid is built exactly symmetric and ``jnp.argmin`` keeps the
lowest index, which decides the first exploratory move (the negative one).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from carx_jax.agent import belief as ng
from carx_jax.types import Array

TERMS = ("goal", "variance", "info_gain", "control_prior")


class EFEParams(NamedTuple):
    """Per-agent goal prior and control prior (traced)."""

    goal_mean: Array  # ()
    goal_var: Array  # ()
    eta: Array  # ()


class ActInfo(NamedTuple):
    """Diagnostics of one control choice."""

    index: Array  # grid index of the chosen control
    pred_mean: Array  # mu' x(u*)
    pred_var: Array  # beta/(alpha-1) (x(u*)' Lambda^-1 x(u*) + 1)
    efe: Array  # J(u*)


def grid_unit(n: int) -> np.ndarray:
    """t_i = (2i - (n-1)) / (n-1), i = 0..n-1: exactly antisymmetric, holds 0 when n is odd."""
    i = np.arange(n, dtype=np.float64)
    return (2.0 * i - (n - 1)) / (n - 1)


def control_grid(u_min: Array, u_max: Array, n: int, dtype=None) -> Array:
    """u_i = c + h t_i with c the midpoint and h the half-width of [u_min, u_max]."""
    dtype = dtype if dtype is not None else jnp.result_type(u_min)
    c = 0.5 * (u_max + u_min)
    h = 0.5 * (u_max - u_min)
    return c + h * jnp.asarray(grid_unit(n), dtype=dtype)


def efe_grid(
    belief: ng.NormalGamma,
    x0: Array,
    j: int,
    grid: Array,
    params: EFEParams,
    *,
    form: str = "paper",
    terms: tuple[str, ...] = TERMS,
) -> Array:
    """J(u) at every grid point, from the scalar (affine/quadratic in u) form."""
    w = ng.solve(belief, x0)
    ej = jnp.zeros_like(x0).at[j].set(1.0)
    p_jj = ng.quad(belief, ej)
    m = jnp.dot(belief.mean, x0) + belief.mean[j] * grid
    q = jnp.dot(x0, w) + 2.0 * w[j] * grid + p_jj * grid * grid
    return efe_from_moments(m, q, belief, params, form=form, terms=terms, u=grid)


def efe_from_moments(m, q, belief, params: EFEParams, *, form, terms, u) -> Array:
    """J from the predictive mean m and quadratic form q (shared by grid and pointwise use)."""
    scale = 1.0 if form == "paper" else 2.0
    total = jnp.zeros_like(m)
    if "goal" in terms:
        total = total + scale * (m - params.goal_mean) ** 2 / (2.0 * params.goal_var)
    if "variance" in terms:
        total = total + scale * belief.beta / (belief.alpha - 1.0) * (q + 1.0) / (2.0 * params.goal_var)
    if "info_gain" in terms:
        total = total - scale * 0.5 * jnp.log1p(q)
    if "control_prior" in terms:
        total = total + 0.5 * params.eta * u * u
    return total


def act(
    belief: ng.NormalGamma,
    x0: Array,
    j: int,
    grid: Array,
    params: EFEParams,
    *,
    form: str = "paper",
    terms: tuple[str, ...] = TERMS,
) -> tuple[Array, ActInfo]:
    """MAP control u* = argmin_grid J (lowest index on ties) and its one-step prediction."""
    values = efe_grid(belief, x0, j, grid, params, form=form, terms=terms)
    index = jnp.argmin(values)
    u = grid[index]
    x = x0.at[j].set(u)
    pred_var = belief.beta / (belief.alpha - 1.0) * (ng.quad(belief, x) + 1.0)
    return u, ActInfo(index=index, pred_mean=jnp.dot(belief.mean, x), pred_var=pred_var, efe=values[index])
