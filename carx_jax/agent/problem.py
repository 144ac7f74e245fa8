"""The planning problem of one minimisation: J over a plan v in a box, its closed-form gradient
and Hessian, and its Gram form.

:func:`carx_jax.agent.plan.objective` writes every agent's horizon-H expected free energy as
affine maps of the joint plan: each agent's residuals res = d + g v and regressor images
z = f + F v (z = L^-1 phi, Lambda = L L'), so J is a sum of squares of affine maps and of
ln(1 + |affine|^2). A :class:`Problem` holds the small matrices of one minimisation (one
agent's best response, or the team's sum), and :func:`value`, :func:`grad_hess` are their
closed forms. Newton's iterations use the same closed forms on the Gram form (:class:`Gram`:
F'F, F'f, f'f formed once per problem); the line search scores its trial plans from J's
polynomial part as one quadratic form and each step's q_t from symmetric (upper) forms
(:func:`gram_value`). Every J of more than one step takes one logarithm per 8 steps
(:func:`log_product`), by an elementwise float64 logarithm (:func:`log`). An agent's own
problem is causal (step t holds the plan's controls up to v_t only): with its prefix
(:func:`causal_prefix`) the Gram form skips the exact zeros of the later controls.
:func:`symmetric` reads from the problem whether J(-v) = J(v) holds exactly (the one-step
agents' symmetric phase).

Sums over the small static axes are written out (:mod:`carx_jax.linalg`), so an episode's
numbers never depend on how many episodes run beside it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax.linalg import apply as _apply
from carx_jax.linalg import sum_axis as _sum
from carx_jax.types import Array


class Problem(NamedTuple):
    """min over v in [lo, hi]^P of sum_k sum_t [a_k res_kt^2 + b_k (1 + q_kt) - c_k ln(1 + q_kt)] + sum_p e_p v_p^2
    with res_kt = d_kt + g_kt . v and q_kt = |f_kt + F_kt v|^2 (k: the agents whose J is summed)."""

    d: Array  # (K, H)
    g: Array  # (K, H, P)
    f: Array  # (K, H, D)
    F: Array  # (K, H, D, P)
    a: Array  # (K,)
    b: Array  # (K,)
    c: Array  # (K,)
    e: Array  # (P,)
    lo: Array  # (P,)
    hi: Array  # (P,)


def value(pb: Problem, v: Array) -> Array:
    """The objective at the plan v (P,)."""
    res = pb.d + _apply(pb.g, v)  # (K, H)
    z = pb.f + _apply(pb.F, v)  # (K, H, D)
    return _objective(pb, v, res, _sum(z * z, -1))


def _objective(pb: Problem, v: Array, res: Array, q: Array) -> Array:
    """The objective from the residuals res (K, H) and the quadratic forms q (K, H) at v."""
    per = pb.a[:, None] * res * res + pb.b[:, None] * (q + 1.0)
    if q.shape[-1] == 1:  # one step: the one-step agents' arithmetic, term by term
        per = per - pb.c[:, None] * jnp.log1p(q)
        return _sum(_sum(per, -1), 0) + _sum(pb.e * v * v, 0)
    return _sum(_sum(per, -1), 0) - _sum(pb.c * log_product(q), 0) + _sum(pb.e * v * v, 0)


LOG_CHUNK = 8  # factors multiplied before one logarithm is taken
LOG_CAP = 2.0 ** 127  # each factor's cap: 8 capped factors stay under 2^1016, far from overflow


def log_product(q: Array) -> Array:
    """sum_t ln(1 + q_t) over the last axis, with one logarithm per 8 terms: ln prod_t (1 + q_t).

    The planner's line search scores 11 trial plans per Newton iteration, and a logarithm
    costs several multiply-adds: one per 8 steps instead of one per step was most of the
    planner's time at H = 5 (docs/planning.md, Speed). Each factor is
    capped at 2^127 (1.7e38) so a product of 8 cannot overflow: a cap that binds means a
    regressor 1e19 times the prior's scale, where the variance term outweighs the log by
    dozens of orders of magnitude.
    """
    return _log_of_factors([q[..., t] for t in range(q.shape[-1])])


def _log_of_factors(q: list[Array]) -> Array:
    """:func:`log_product` of the steps' quadratic forms given one array per step."""
    factors = [jnp.minimum(1.0 + qt, LOG_CAP) for qt in q]
    total = None
    for k in range(0, len(factors), LOG_CHUNK):
        prod = factors[k]
        for x in factors[k + 1:k + LOG_CHUNK]:
            prod = prod * x
        part = log(prod)
        total = part if total is None else total + part
    return total


_LN2_HI = 6.93147180369123816490e-01  # ln 2 in two parts: this one ends in 21 zero bits (k ln2_hi exact, |k| < 2^21)
_LN2_LO = 1.90821492927058770002e-10
_ATANH_TERMS = 11  # 2 atanh(s) = 2 sum_k s^(2k+1)/(2k+1): 11 terms past the first reach 1e-18 at |s| <= 0.172


def log(x: Array) -> Array:
    """The natural logarithm of positive normal float64 numbers as elementwise arithmetic (no library call).

    XLA's CPU backend takes a float64 logarithm by a scalar library call, several times the cost of
    the multiply-adds around it; this one vectorises. x = 2^k m with m in [1/sqrt 2, sqrt 2) (the
    exponent and mantissa read from the bits), then ln m = 2 atanh(s), s = (m - 1)/(m + 1), by its
    odd series, and ln x = k ln 2 + ln m. Within 1 ulp of the correctly rounded logarithm (tested
    against NumPy over 600 orders of magnitude). NaN stays NaN; zero, negatives, infinities and
    subnormals are outside its domain (the planner's arguments are products of factors in [1, 2^127]).
    """
    bits = jax.lax.bitcast_convert_type(x, jnp.int64)
    k = (bits >> 52) - 1023
    m = jax.lax.bitcast_convert_type((bits & ((1 << 52) - 1)) | (1023 << 52), x.dtype)  # [1, 2)
    high = m > 1.4142135623730951
    m = jnp.where(high, 0.5 * m, m)
    k = jnp.where(high, k + 1, k).astype(x.dtype)
    f = m - 1.0
    s = f / (2.0 + f)
    z = s * s
    series = 2.0 / (2 * _ATANH_TERMS + 1)
    for j in range(_ATANH_TERMS - 1, 0, -1):
        series = series * z + 2.0 / (2 * j + 1)
    # 2 atanh(s) = 2 s + s z series, and 2 s = f - s f: ln m = f - s (f - z series), f exact
    ln_m = f - s * (f - z * series)
    out = k * _LN2_HI + (ln_m + k * _LN2_LO)
    return jnp.where(jnp.isnan(x), x, out)


def hessian_parts(pb: Problem) -> tuple[Array, Array]:
    """The parts of the Hessian that do not move with v: (F'F per agent and step (K, H, P, P),
    sum 2a g g' + 2 diag(e) (P, P)). An iterative method computes them once."""
    ftf = _sum(pb.F[..., :, None] * pb.F[..., None, :], -3)
    gg = 2.0 * pb.a[:, None, None, None] * (pb.g[..., :, None] * pb.g[..., None, :])
    return ftf, _sum(_sum(gg, 1), 0) + 2.0 * jnp.diag(pb.e)


def grad_hess(pb: Problem, v: Array, parts: tuple[Array, Array] | None = None) -> tuple[Array, Array]:
    """(gradient (P,), Hessian (P, P)) of :func:`value` at v, in closed form:

        grad = sum 2a res g + (2b - 2c/r) F'z + 2 e v
        hess = sum 2a g g' + (2b - 2c/r) F'F + (4c/r^2) (F'z)(F'z)' + 2 diag(e),   r = 1 + q.

    ``parts``: :func:`hessian_parts` of ``pb``, if already at hand.
    """
    ftf, fixed = hessian_parts(pb) if parts is None else parts
    res, y, r = _direct_terms(pb, v)
    grad, w = _gradient_from(pb, v, res, y, r)
    return grad, _hessian_from(pb, y, r, w, ftf, fixed)


def gradient(pb: Problem, v: Array) -> Array:
    """The gradient alone (what the first-order methods use): no Hessian is formed."""
    res, y, r = _direct_terms(pb, v)
    return _gradient_from(pb, v, res, y, r)[0]


def _direct_terms(pb: Problem, v: Array) -> tuple[Array, Array, Array]:
    """(res = d + g v (K, H), y = F'z (K, H, P), r = 1 + |z|^2 (K, H)) at v, with z = f + F v formed."""
    res = pb.d + _apply(pb.g, v)
    z = pb.f + _apply(pb.F, v)
    return res, _sum(pb.F * z[..., None], -2), 1.0 + _sum(z * z, -1)


def _gradient_from(pb: Problem, v: Array, res: Array, y: Array, r: Array) -> tuple[Array, Array]:
    """(gradient, w = 2b - 2c/r (K, H)) from the residuals, F'z and r at v (either form)."""
    w = 2.0 * pb.b[:, None] - 2.0 * pb.c[:, None] / r
    ga = 2.0 * pb.a[:, None] * res
    return _sum(_sum(ga[..., None] * pb.g + w[..., None] * y, 1), 0) + 2.0 * pb.e * v, w


def _hessian_from(pb: Problem, y: Array, r: Array, w: Array, ftf: Array, fixed: Array) -> Array:
    """The Hessian from F'z, r and w at v and the fixed parts (F'F per agent and step, and the rest)."""
    u = 4.0 * pb.c[:, None] / (r * r)
    yy = y[..., :, None] * y[..., None, :]
    return fixed + _sum(_sum(w[..., None, None] * ftf + u[..., None, None] * yy, 1), 0)


# --------------------------------------------------------------------------- the Gram form


class Gram(NamedTuple):
    """The parts of a :class:`Problem` that Newton's iterations need, formed once per problem: with
    z = f + F v, F'z = c + A v and |z|^2 = s + v'(c + F'z), so an iteration never forms z (a
    D-vector per agent and step) and costs P^2 per agent and step instead of 2 D P. The line search
    needs only J: its polynomial part sum a res^2 + b (1 + q) + e v^2 is one quadratic form in v
    (poly0-2), and q = s + 2 c'v + v'A v is scored from A's upper form (half the products)."""

    A: Array  # (K, H, P, P) F'F
    c: Array  # (K, H, P) F'f
    s: Array  # (K, H) f'f
    fixed: Array  # (P, P) sum 2a g g' + 2 diag(e)
    upper: Array  # (K, H, P, P) F'F in upper form (:func:`_upper`)
    poly0: Array  # () J's polynomial part at v = 0: sum a d^2 + b (1 + f'f)
    poly1: Array  # (P,) its linear coefficients, halved: sum a d g + b F'f
    poly2: Array  # (P, P) its quadratic form sum a g g' + b F'F + diag(e), in upper form


def gram(pb: Problem) -> Gram:
    ftf, fixed = hessian_parts(pb)
    ftf_f = _sum(pb.F * pb.f[..., :, None], -2)
    ff = _sum(pb.f * pb.f, -1)
    a, b = pb.a[:, None], pb.b[:, None]
    poly0 = _sum(_sum(a * pb.d * pb.d + b * (1.0 + ff), -1), 0)
    poly1 = _sum(_sum(a[..., None] * pb.d[..., None] * pb.g + b[..., None] * ftf_f, 1), 0)
    gg = a[..., None, None] * (pb.g[..., :, None] * pb.g[..., None, :]) + b[..., None, None] * ftf
    poly2 = _sum(_sum(gg, 1), 0) + jnp.diag(pb.e)
    return Gram(A=ftf, c=ftf_f, s=ff, fixed=fixed, upper=_upper(ftf), poly0=poly0, poly1=poly1, poly2=_upper(poly2))


def _upper(m: Array) -> Array:
    """A symmetric matrix's (last two axes) upper form: the diagonal, the upper triangle doubled, zeros below."""
    p = m.shape[-1]
    above = np.arange(p)[None, :] - np.arange(p)[:, None]  # j - i
    return jnp.where(above > 0, 2.0 * m, jnp.where(above == 0, m, 0.0))


def _form(const: Array, lin: Array, upper: Array, v: Array, n: int) -> Array:
    """const + 2 lin'v + v'M v over the first n variables, from M's upper form (:func:`_upper`):
    const + sum_i v_i (2 lin_i + M_ii v_i + 2 sum_{j>i} M_ij v_j), n(n + 1)/2 + n products instead
    of n^2 + 2n. Leading axes (agents, steps) of const, lin (..., P) and upper (..., P, P) are kept."""
    total = const
    for i in range(n):
        inner = 2.0 * lin[..., i] + upper[..., i, i] * v[..., i]
        for j in range(i + 1, n):
            inner = inner + upper[..., i, j] * v[..., j]
        total = total + v[..., i] * inner
    return total


def causal_prefix(pb: Problem) -> tuple[int, ...]:
    """The prefix lengths of one agent's own problem (P = H): step t's regressor holds the plan's
    controls up to v_t only (receding horizon: the other agents' predicted means and the agent's
    own depend on earlier controls), so g_t and F_t are exactly zero beyond column t, and so are
    F'F's rows and columns and F'f's entries. Newton's iterations skip those exact zeros
    (``prefix``): the same sums in the same order, without the terms that add 0."""
    h, p = pb.g.shape[-2:]
    if p != h:
        raise ValueError(f"the causal prefix needs one agent's own plan (P = H), got P = {p}, H = {h}")
    return tuple(range(1, h + 1))


def _gram_terms(pb: Problem, gm: Gram, v: Array, prefix: tuple[int, ...] | None = None
                ) -> tuple[Array, Array | list[Array], Array]:
    """(res = d + g v (K, H), y = F'z (K, H, P), q = |z|^2 (K, H)) at v, from the Gram form.

    ``prefix`` (:func:`causal_prefix`): step t's terms use the first prefix[t] variables only, and y is
    the list of step t's (K, prefix[t]) leading entries (the rest are exact zeros)."""
    if prefix is None:
        res = pb.d + _apply(pb.g, v)
        y = gm.c + _apply(gm.A, v)
        q = gm.s + _apply(gm.c + y, v)
        return res, y, jnp.maximum(q, 0.0)
    res, y, q = [], [], []
    for t, n in enumerate(prefix):
        vt = v[:n]
        res.append(pb.d[:, t] + _apply(pb.g[:, t, :n], vt))
        yt = gm.c[:, t, :n] + _apply(gm.A[:, t, :n, :n], vt)
        y.append(yt)
        q.append(gm.s[:, t] + _apply(gm.c[:, t, :n] + yt, vt))
    return jnp.stack(res, -1), y, jnp.maximum(jnp.stack(q, -1), 0.0)


def gram_value(pb: Problem, gm: Gram, v: Array, prefix: tuple[int, ...] | None = None) -> Array:
    """:func:`value` from the Gram form, as the line search scores a trial plan: J's polynomial part
    (the goal and variance terms and the control prior, a quadratic in v) as one quadratic form
    (Gram.poly0-2), and each step's q_t from its own prefix of the plan, for the logarithm only (so
    XLA computes it once). The same J up to rounding, relative to the size of its terms: the
    expanded forms cancel where a residual or q is small against its parts (tested to 1e-12)."""
    h, p = pb.d.shape[-1], v.shape[-1]
    lengths = (p,) * h if prefix is None else prefix
    q = [jnp.maximum(_form(gm.s[:, t], gm.c[:, t], gm.upper[:, t], v, n), 0.0) for t, n in enumerate(lengths)]
    logs = jnp.log1p(q[0]) if h == 1 else _log_of_factors(q)  # one step: the one-step agents' log1p
    return _form(gm.poly0, gm.poly1, gm.poly2, v, p) - _sum(pb.c * logs, 0)


def gram_grad_hess(pb: Problem, gm: Gram, v: Array, prefix: tuple[int, ...] | None = None
                   ) -> tuple[Array, Array]:
    """:func:`grad_hess` from the Gram form (the same up to rounding)."""
    res, y, q = _gram_terms(pb, gm, v, prefix)
    r = 1.0 + q
    if prefix is None:
        grad, w = _gradient_from(pb, v, res, y, r)
        return grad, _hessian_from(pb, y, r, w, gm.A, gm.fixed)
    p = v.shape[-1]
    dense = jnp.stack([_pad(yt, p) for yt in y], 1)  # (K, H, P): the gradient's terms cost P per step
    grad, w = _gradient_from(pb, v, res, dense, r)
    u = 4.0 * pb.c[:, None] / (r * r)
    acc = None  # sum over t of step t's leading block, left to right as in _hessian_from
    for t, (n, yt) in enumerate(zip(prefix, y)):
        term = w[:, t, None, None] * gm.A[:, t, :n, :n] + u[:, t, None, None] * (yt[..., :, None] * yt[..., None, :])
        acc = term if acc is None else _pad(acc, n, 2) + term
    return grad, gm.fixed + _sum(_pad(acc, p, 2), 0)


def _pad(x: Array, n: int, axes: int = 1) -> Array:
    """x with exact zeros appended to its last ``axes`` axes, up to length n."""
    extra = n - x.shape[-1]
    if extra == 0:
        return x
    return jnp.pad(x, [(0, 0)] * (x.ndim - axes) + [(0, extra)] * axes)


def symmetric(pb: Problem) -> Array:
    """Whether J(-v) = J(v) holds exactly, by the problem's structure: a centred box, every residual
    either free of v (g = 0) or zero at v = 0 (d = 0), and every F'f zero (no term of q odd in v)."""
    odd_res = jnp.any(pb.g != 0, axis=-1) & (pb.d != 0)
    cross = _sum(pb.F * pb.f[..., :, None], -2)  # F'f (K, H, P)
    return jnp.all(pb.lo == -pb.hi) & ~jnp.any(odd_res) & ~jnp.any(cross != 0)


__all__ = ["Problem", "Gram", "value", "log_product", "hessian_parts", "grad_hess", "gradient", "gram",
           "gram_value", "gram_grad_hess", "causal_prefix", "symmetric", "log", "LOG_CHUNK", "LOG_CAP"]
