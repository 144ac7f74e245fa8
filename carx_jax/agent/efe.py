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

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import linalg
from carx_jax.agent import belief as ng
from carx_jax.agent.roots import candidate_indices, cubic_roots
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


def grid_table(u_min: float, u_max: float, n: int) -> np.ndarray:
    """The control grid as a float64 NumPy table: u_i = c + h t_i, clipped to [u_min, u_max].

    c is the midpoint and h the half-width of the range. Computed once, on the host,
    one rounding per operation: it is exactly antisymmetric when c = 0 and holds 0
    when n is odd, its ends are the limits themselves, and the engine scores and
    returns these very numbers (a table, rather than c + h t in the compiled code,
    where XLA may fuse a multiply-add in one place and not in another). The limits
    must be concrete numbers (they are static settings of the agent).
    """
    return _grid_table(_concrete(u_min, "u_min"), _concrete(u_max, "u_max"), n)


@functools.lru_cache(maxsize=64)
def _grid_table(lo: float, hi: float, n: int) -> np.ndarray:
    # built once per (limits, n): act looks it up several times while tracing
    table = np.clip(0.5 * (hi + lo) + 0.5 * (hi - lo) * grid_unit(n), lo, hi)
    table.flags.writeable = False  # shared by every caller
    return table


def _concrete(value, name: str) -> float:
    try:
        return float(value)
    except (TypeError, jax.errors.ConcretizationTypeError):
        raise TypeError(f"{name} must be a concrete number (the grid is built at trace time), got {value!r}") from None


def control_grid(u_min, u_max, n: int, dtype=jnp.float64) -> Array:
    """:func:`grid_table` as an array of ``dtype``."""
    return jnp.asarray(grid_table(u_min, u_max, n), dtype=dtype)


def efe_grid(
    belief: ng.NormalGamma,
    x0: Array,
    j: int,
    limits: tuple[Array, Array],
    params: EFEParams,
    *,
    n_grid: int,
    form: str = "paper",
    terms: tuple[str, ...] = TERMS,
) -> Array:
    """J(u) at every point of ``control_grid(*limits, n_grid)``, from the scalar form (limits concrete)."""
    mom = moments(belief, x0, j)
    j_minus, j_plus = efe_mirrored(mom, np.arange(_upper_count(n_grid)), limits, n_grid, belief, params, form, terms)
    # for inspection and tests: a symmetric J shows exactly symmetric values
    j_minus = jnp.where(exactly_symmetric(mom, limits, params, terms), j_plus, j_minus)
    return _assemble(j_minus, j_plus, n_grid)


def _upper_count(n: int) -> int:
    """Grid indices with t >= 0: the last ceil(n/2); index i's mirror is n-1-i."""
    return (n + 1) // 2


def efe_mirrored(mom, half_pos, limits, n, belief, params, form, terms) -> tuple[Array, Array]:
    """J at the mirror grid points u = c - h t and u = c + h t (t >= 0) of the half positions."""
    table = control_grid(*limits, n, dtype=mom.m0.dtype)
    upper = (n - _upper_count(n)) + jnp.asarray(half_pos)
    return (
        efe_at(mom, table[n - 1 - upper], belief, params, form=form, terms=terms),
        efe_at(mom, table[upper], belief, params, form=form, terms=terms),
    )


def exactly_symmetric(mom: Moments, limits: tuple[Array, Array], params: EFEParams | None = None,
                      terms: tuple[str, ...] = TERMS) -> Array:
    """True while the computed J(u) equals J(-u): the range is centred (c = 0), the goal
    residual m(u) - m* is even in u, and so is q(u) = q0 + 2 w u + p u^2.

    The exact case is mu_j = 0 and w = 0 (every past control 0). The other case is a
    coefficient so small that the odd part rounds away: m0 + mu_j u - m* (or q0 + 2 w u)
    rounds to one number over the whole grid (rounding is monotone, so equal at both ends
    means equal throughout). J is then symmetric in the arithmetic that computes it, and
    comparing the two halves would let XLA's per-element rounding pick the side (the
    property tests found mu_j = 3e-166 and, through a precision entry of 3e-207, w = 1e-207).
    Without ``params`` (or with the goal term off) only mu_j = 0 makes the goal term even.
    """
    lo, hi = _concrete(limits[0], "u_min"), _concrete(limits[1], "u_max")
    even_m = mom.s == 0
    if "goal" not in terms:
        even_m = jnp.ones_like(even_m)  # J does not depend on m(u)
    elif params is not None:
        residual = lambda u: (mom.m0 + mom.s * u) - params.goal_mean  # noqa: E731
        even_m = even_m | (residual(lo) == residual(hi))
    linear = lambda u: mom.q0 + 2.0 * mom.w * u  # noqa: E731  (efe_at's order: q0 + 2 w u, then + p u^2)
    even_q = (mom.w == 0) | (linear(lo) == linear(hi))
    return even_m & even_q & (lo + hi == 0)


def choose_index(j_minus: Array, j_plus: Array, upper: Array, n: int, symmetric: Array) -> tuple[Array, Array]:
    """(J, grid index) of the first minimum over mirror pairs (lower index, upper index).

    While J is exactly symmetric, the mirror values are equal in exact arithmetic,
    but XLA's CPU code need not round two elements of a vector alike (vector body
    or scalar remainder, fused multiply-add or not, a producer recomputed inside
    each consumer), so comparing them would let round-off break the tie. Then we
    use the upper half alone: its minimiser with the largest u has, as its mirror,
    the lowest index of all minima, the rule's answer (the negative control).
    """
    lower = n - 1 - upper
    best_any, index_any = lowest_index_min(jnp.concatenate([j_minus, j_plus]), jnp.concatenate([lower, upper]))
    best_sym, neg_upper = lowest_index_min(j_plus, -upper)  # ties: the largest upper index
    index_sym = n - 1 + neg_upper  # its mirror, n - 1 - upper
    return jnp.where(symmetric, best_sym, best_any), jnp.where(symmetric, index_sym, index_any)


def choose_candidate(mom, cand, limits, n, belief, params, form, terms, symmetric) -> tuple[Array, Array]:
    """:func:`choose_index` over the grid points ``cand`` only, one J per candidate.

    Each candidate is scored at its own grid point. While J is exactly symmetric,
    every candidate is scored at its upper mirror instead and the tie rule of
    :func:`choose_index` applies (the candidate set is then symmetric itself, since
    the cubic's roots are).
    """
    base = n - _upper_count(n)  # index of the first grid point with t >= 0
    upper = jnp.where(cand >= base, cand, n - 1 - cand)  # the candidate or its mirror, t >= 0
    at = jnp.where(symmetric, upper, cand)
    values = efe_at(mom, control_grid(*limits, n, dtype=mom.m0.dtype)[at], belief, params, form=form, terms=terms)
    # one reduction: ties go to the lowest index or, while symmetric, to the largest upper index
    best, key = lowest_index_min(values, jnp.where(symmetric, -upper, cand))
    return best, jnp.where(symmetric, n - 1 + key, key)


def lowest_index_min(values: Array, indices: Array) -> tuple[Array, Array]:
    """(min value, lowest index among the minima), in one reduction.

    One pass matters: comparing ``values == values.min()`` lets XLA compute
    ``values`` twice, and two copies of the same expression need not round alike.
    """

    def pick(a, b):
        (va, ia), (vb, ib) = a, b
        take_a = (va < vb) | ((va == vb) & (ia < ib))
        return jnp.where(take_a, va, vb), jnp.where(take_a, ia, ib)

    init = (jnp.asarray(jnp.inf, values.dtype), jnp.asarray(np.iinfo(np.int32).max, indices.dtype))
    return jax.lax.reduce((values, indices), init, pick, (0,))


def _assemble(j_minus: Array, j_plus: Array, n: int) -> Array:
    """The full grid's values, in index order, from the mirrored halves."""
    lower = j_minus[1:][::-1] if n % 2 else j_minus[::-1]  # an odd grid's midpoint is in both halves
    return jnp.concatenate([lower, j_plus])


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


class Moments(NamedTuple):
    """The scalars that fix J over the whole grid: m(u) = m0 + s u, q(u) = q0 + 2 w u + p u^2."""

    m0: Array
    s: Array
    q0: Array
    w: Array
    p: Array


def moments(belief: ng.NormalGamma, x0: Array, j: int) -> Moments:
    """With f = L^-1 x0 and g = L^-1 e_j: q0 = |f|^2, w = e_j' Lambda^-1 x0 = f.g, p = |g|^2."""
    ej = jnp.zeros_like(x0).at[j].set(1.0)
    fg = ng.forward(belief.chol, jnp.stack([x0, ej], axis=1))  # one substitution, two right-hand sides
    f, g = fg[:, 0], fg[:, 1]
    return Moments(
        m0=linalg.dot(belief.mean, x0), s=belief.mean[j], q0=linalg.dot(f, f), w=linalg.dot(f, g), p=linalg.dot(g, g)
    )


def efe_at(mom: Moments, u: Array, belief, params: EFEParams, *, form, terms) -> Array:
    """J at the controls u (any shape), from the moments."""
    m = mom.m0 + mom.s * u
    q = mom.q0 + 2.0 * mom.w * u + mom.p * u * u
    return efe_from_moments(m, q, belief, params, form=form, terms=terms, u=u)


def stationary_cubic(mom: Moments, belief, params: EFEParams, *, form, terms) -> Array:
    """Coefficients (c3, c2, c1, c0) of (q(u) + 1) J'(u), whose real roots are J's stationary points.

    With J = A (d + s u)^2 + B (q + 1) - C ln(q + 1) + E u^2 (d = m0 - m*, each of
    A, B, C, E zero when its term is off): (q+1) J' = L(u) (q(u)+1) - 2C (w + p u),
    L(u) = 2(A s d + B w) + 2(A s^2 + B p + E) u.
    """
    scale = 1.0 if form == "paper" else 2.0
    zero = jnp.zeros_like(mom.m0)
    a = scale / (2.0 * params.goal_var) if "goal" in terms else zero
    b = scale * belief.beta / (belief.alpha - 1.0) / (2.0 * params.goal_var) if "variance" in terms else zero
    c = scale * 0.5 if "info_gain" in terms else zero
    e = 0.5 * params.eta if "control_prior" in terms else zero
    d = mom.m0 - params.goal_mean
    l0 = 2.0 * (a * mom.s * d + b * mom.w)
    l1 = 2.0 * (a * mom.s * mom.s + b * mom.p + e)
    q0, q1, q2 = mom.q0 + 1.0, 2.0 * mom.w, mom.p
    return jnp.stack([l1 * q2, l0 * q2 + l1 * q1, l0 * q1 + l1 * q0 - 2.0 * c * mom.p, l0 * q0 - 2.0 * c * mom.w])


def grid_value(index: Array, u_min, u_max, n: int, dtype=jnp.float64) -> Array:
    """The grid point of an index: ``control_grid(u_min, u_max, n)[index]`` (one table lookup)."""
    return control_grid(u_min, u_max, n, dtype=dtype)[index]


def exact_choice(mom: Moments, coef: Array, limits, belief, params: EFEParams, form, terms, symmetric,
                 rising_only: bool) -> tuple[Array, Array]:
    """(J, u) of the exact minimiser of J on [u_min, u_max]: the limits and J's stationary points
    (the cubic's real roots) scored, the lowest J kept, the smaller u on a tie.

    While J is exactly symmetric the candidates are 0, u_max and the positive stationary point
    (each mirror has the same J in exact arithmetic, not always in round-off), ties go to the
    largest, and the answer is -u: the smaller of the two mirror minimisers, as the grid's
    lowest index.
    """
    lo, hi = _concrete(limits[0], "u_min"), _concrete(limits[1], "u_max")
    roots = [r for r, _ in cubic_roots(coef, lo, hi, rising_only)]
    ends = [jnp.full_like(roots[0], lo), jnp.full_like(roots[0], hi)]
    # Symmetric J (mu_j = w = 0, so the cubic is c3 u^3 + c1 u): its stationary points are
    # exactly 0 and +-sqrt(-c1/c3). A root-finder would return 0 as some +-1e-17 and move
    # the agent off the exact zeros that keep J symmetric; here 0 is 0.
    pos = jnp.sqrt(jnp.clip(jnp.nan_to_num(-coef[2] / coef[0], nan=0.0, posinf=0.0, neginf=0.0), 0.0, hi * hi))
    zero = jnp.zeros_like(roots[0])
    sym = [zero, ends[1], jnp.minimum(pos, hi)] + [zero] * (len(roots) - 1)
    at = jnp.where(symmetric, jnp.stack(sym), jnp.stack(ends + roots))
    values = efe_at(mom, at, belief, params, form=form, terms=terms)
    best, key = lowest_index_min(values, jnp.where(symmetric, -at, at))  # ties: the smaller key, which is u
    return best, jnp.where(key == 0.0, jnp.zeros_like(key), key)  # +0, never -0 (the key of 0 is -0)


def act(
    belief: ng.NormalGamma,
    x0: Array,
    j: int,
    limits: tuple[Array, Array],
    params: EFEParams,
    *,
    n_grid: int,
    form: str = "paper",
    terms: tuple[str, ...] = TERMS,
    search: str = "full",
) -> tuple[Array, ActInfo]:
    """MAP control u* = argmin_grid J (lowest index on ties) and its one-step prediction.

    ``search="full"`` scores every grid point; ``"stationary"`` scores only the
    candidates of :func:`candidate_indices` (the ends and the cells around J's
    stationary points) with the same per-point arithmetic, and picks the same point.
    ``"exact"`` drops the grid: the exact minimiser on [u_min, u_max] (:func:`exact_choice`;
    ``index`` is then -1).
    """
    return act_on_moments(moments(belief, x0, j), belief, limits, params, n_grid=n_grid, form=form, terms=terms,
                          search=search)


def act_on_moments(
    mom: Moments,
    belief: ng.NormalGamma,
    limits: tuple[Array, Array],
    params: EFEParams,
    *,
    n_grid: int,
    form: str = "paper",
    terms: tuple[str, ...] = TERMS,
    search: str = "full",
) -> tuple[Array, ActInfo]:
    """:func:`act` from J's moments (:func:`moments`), however they were computed; of the belief only
    alpha and beta are read."""
    u_min, u_max = limits
    n = n_grid
    n_upper = _upper_count(n)
    symmetric = exactly_symmetric(mom, limits, params, terms)
    if search == "full":
        half = jnp.arange(n_upper, dtype=jnp.int32)
        j_minus, j_plus = efe_mirrored(mom, half, limits, n, belief, params, form, terms)
        best, index = choose_index(j_minus, j_plus, half + (n - n_upper), n, symmetric)
    elif search == "stationary":
        coef = stationary_cubic(mom, belief, params, form=form, terms=terms)
        # with the variance term on, the cubic's leading coefficient is > 0 (beta > 0,
        # alpha > 1, v* > 0 and (Lambda^-1)_jj > 0): only its rising pieces can matter
        rising_only = "variance" in terms
        cand = candidate_indices(coef, _concrete(u_min, "u_min"), _concrete(u_max, "u_max"), n, rising_only)
        best, index = choose_candidate(mom, cand, limits, n, belief, params, form, terms, symmetric)
    elif search == "exact":
        coef = stationary_cubic(mom, belief, params, form=form, terms=terms)
        best, u = exact_choice(mom, coef, limits, belief, params, form, terms, symmetric, "variance" in terms)
        pred_var = belief.beta / (belief.alpha - 1.0) * (mom.q0 + 2.0 * mom.w * u + mom.p * u * u + 1.0)
        index = jnp.asarray(-1, jnp.int32)
        return u, ActInfo(index=index, pred_mean=mom.m0 + mom.s * u, pred_var=pred_var, efe=best)
    else:
        raise ValueError(f"agent.grid_search = {search!r}: must be one of full, stationary, exact")
    u = grid_value(index, u_min, u_max, n, dtype=mom.m0.dtype)  # the very number that was scored
    pred_var = belief.beta / (belief.alpha - 1.0) * (mom.q0 + 2.0 * mom.w * u + mom.p * u * u + 1.0)
    return u, ActInfo(index=index, pred_mean=mom.m0 + mom.s * u, pred_var=pred_var, efe=best)
