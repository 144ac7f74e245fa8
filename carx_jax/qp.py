"""A batched box-constrained convex QP solver in pure JAX: the primal-dual active-set method.

Solves::

    min_v 0.5 v' H v + g' v   subject to   lo <= v <= hi

for a symmetric positive definite ``H`` fixed per run (prepared once on the host,
:func:`prepare`) and a ``g``, ``lo``, ``hi`` that change every call, as the linear
MPC's condensed QP does (``carx_jax.controllers.mpc``). Fixed shapes and no
Python branch on traced values: :func:`solve` runs under ``vmap`` over episodes
and inside ``lax.scan``.

The method is Bertsekas' projected Newton method (1982, "Projected Newton methods
for optimization problems with simple constraints", SIAM J. Control Optim. 20(2);
*Nonlinear Programming*, 3rd ed., Sec. 3.4). At an iterate ``v`` (in the box) with
gradient ``grad = H v + g`` and scaled projected-gradient residual
``res = max |v - clip(v - c grad)|`` (``c = 1 / diag H``; 0 exactly at the solution),
the eps-active set, eps = min(res, 1e-3 * box width),

    A = {i : v_i <= lo_i + eps and grad_i > 0} U {i : v_i >= hi_i - eps and grad_i < 0},

gets the scaled gradient step ``d_A = -c_A grad_A`` and the free rest the Newton step
``d_F = -H_FF^-1 grad_F`` (one Cholesky solve of the masked matrix ``D_F H D_F + D_A``:
fixed shape whatever the set). The next iterate is the best point of the projected arc
``clip(v + alpha d)`` over ``alpha = 1, 1/2, ..., 2^(1 - steps)``, all evaluated at once
(a matvec each, far cheaper than the solve), kept only if it lowers the objective: the
method is monotone and converges for any positive definite ``H``. Once the active set
is identified the full step ``alpha = 1`` lands on the exact minimiser (the objective is
quadratic), so the loop ends with ``res`` at rounding level. A warm start ``v0`` (the
shifted previous MPC solution) usually has the right active set: one step, plus the
residual check. In :func:`solve` the primal-dual active-set steps (below) come first and this
monotone loop is the safeguard after them; both run fixed step counts.

A plain primal-dual active-set loop (Hintermüller, Ito & Kunisch 2002), cheaper per
step, was tried first: it cycles on ill-conditioned H (condition 1e4-1e6) and never
converges there, so the monotone projected arc is what this solver relies on.

Why not a library: qpax (maintained, pure JAX) is a primal-dual interior-point
method for general ``Gx <= h``: it refactorises a KKT system every iteration, runs
10-20 of them and cannot use a warm start, which is where this loop saves most of
its time; jaxopt (``BoxOSQP``, ``BoxCDQP``) is in maintenance mode, and its ADMM and
coordinate-descent solvers converge linearly, too slowly for a 1e-6 agreement at
this problem's conditioning (r = 1e-3 against q = 1) within the speed target.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import linalg
from carx_jax.types import Array


class BoxQP(NamedTuple):
    """The fixed part of the QP, prepared on the host (NumPy arrays, so a pytree of params)."""

    h: Array  # (n, n) symmetric positive definite
    c: Array  # (n,) 1 / diag(H): the scaling of the gradient step on the active set and of the residual


class Solution(NamedTuple):
    v: Array  # (n,) the minimiser, within [lo, hi]
    held: Array  # () bool: the active-set steps ended on sets that held (v exact, to rounding)
    converged: Array  # () bool: the scaled projected gradient at v is at most tol (1 + max |v|)


def prepare(h, dtype=np.float64) -> BoxQP:
    """Check ``h`` (square, symmetric, positive definite) and bind it; host NumPy, nothing compiled.

    Raises:
      ValueError: ``h`` is not a symmetric positive definite matrix.
    """
    h = np.asarray(h, dtype=np.float64)
    if h.ndim != 2 or h.shape[0] != h.shape[1]:
        raise ValueError(f"H must be a square matrix, got shape {h.shape}")
    if not np.all(np.isfinite(h)):
        raise ValueError("H must be finite")
    if not np.allclose(h, h.T, rtol=1e-12, atol=1e-12 * np.abs(h).max()):
        raise ValueError("H must be symmetric")
    h = 0.5 * (h + h.T)
    try:
        np.linalg.cholesky(h)
    except np.linalg.LinAlgError:
        raise ValueError("H must be positive definite") from None
    return BoxQP(h=h.astype(dtype), c=(1.0 / np.diag(h)).astype(dtype))


def _objective(qp: BoxQP, v: Array, g: Array) -> Array:
    return linalg.dot(v, 0.5 * linalg.matvec(qp.h, v) + g)


def _residual(qp: BoxQP, v: Array, grad: Array, lo: Array, hi: Array) -> Array:
    """max_i |v_i - clip(v_i - c_i grad_i)|: zero exactly at the solution (scaled projected gradient)."""
    return jnp.max(jnp.abs(v - jnp.clip(v - qp.c * grad, lo, hi)))


def _spd_solve(m: Array, b: Array) -> Array:
    """m^-1 b for a symmetric positive definite m, by Gauss-Jordan elimination without pivoting
    (stable for such m: every pivot is a Schur complement's diagonal, > 0).

    Spelled out as n whole-matrix elementwise updates rather than LAPACK: under ``vmap`` each is
    one vector operation over the batch, the same bits whatever the batch size (see
    :mod:`carx_jax.linalg`), and a LAPACK call (Cholesky or LU) in the engine's program sharded
    over two host devices hung it (measured with jax 0.10.2).
    """
    n = m.shape[0]
    a = jnp.concatenate([m, b[:, None]], axis=1)  # (n, n + 1)
    for k in range(n):
        row = a[k] / a[k, k]
        a = a - a[:, k:k + 1] * row[None, :]
        a = a.at[k].set(row)
    return a[:, n]


def _masked_solve(qp: BoxQP, rhs: Array, free: Array) -> Array:
    """H_FF^-1 rhs_F on the free set F, 0 elsewhere: one solve of the masked matrix
    D_F H D_F + D_A (fixed shape whatever the set)."""
    f = free.astype(qp.h.dtype)
    m = qp.h * f[:, None] * f[None, :] + jnp.diag(1.0 - f)
    return _spd_solve(m, rhs * f)


def _pdas(qp: BoxQP, g: Array, lo: Array, hi: Array, v: Array, warm: bool, iters: int):
    """``iters`` primal-dual active-set steps: (the last iterate, unclipped; whether its sets held).
    A step whose sets held is repeated unchanged, so a fixed count costs nothing in accuracy."""

    def sets(v):
        trial = v - qp.c * (linalg.matvec(qp.h, v) + g)
        return trial < lo, trial > hi

    def body(_, carry):
        _, at_lo, at_hi, _ = carry
        active = at_lo | at_hi
        fixed = jnp.where(at_lo, lo, jnp.where(at_hi, hi, 0.0))
        v = fixed + _masked_solve(qp, -(g + linalg.matvec(qp.h, fixed)), ~active)
        new_lo, new_hi = sets(v)
        return v, new_lo, new_hi, jnp.all(new_lo == at_lo) & jnp.all(new_hi == at_hi)

    # a warm start's own bounds are the first guess (the shifted last plan's active set)
    at_lo, at_hi = (v <= lo, v >= hi) if warm else sets(v)
    v, _, _, held = jax.lax.fori_loop(0, iters, body, (v, at_lo, at_hi, jnp.zeros((), bool)))
    return v, held


def _safeguard(qp: BoxQP, g: Array, lo: Array, hi: Array, v: Array, iters: int, steps: int) -> Array:
    """``iters`` monotone steps from ``v`` (in the box): the best point of two projected arcs, kept
    only where it lowers the objective (so a converged ``v`` stays as it is)."""
    alphas = 0.5 ** jnp.arange(steps, dtype=g.dtype)

    def body(_, v):
        grad = linalg.matvec(qp.h, v) + g
        trial = v - qp.c * grad
        at_lo, at_hi = trial < lo, trial > hi
        d_fixed = jnp.where(at_lo, lo - v, jnp.where(at_hi, hi - v, 0.0))
        d = d_fixed + _masked_solve(qp, -(grad + linalg.matvec(qp.h, d_fixed)), ~(at_lo | at_hi))
        newton = v[None, :] + alphas[:, None] * d[None, :]
        gradient = v[None, :] - alphas[:, None] * (qp.c * grad)[None, :]
        arcs = jnp.clip(jnp.concatenate([newton, gradient]), lo, hi)  # (2 steps, n)
        f = jax.vmap(lambda t: _objective(qp, t, g))(arcs)
        best = jnp.argmin(f)
        return jnp.where(f[best] < _objective(qp, v, g), arcs[best], v)

    return jax.lax.fori_loop(0, iters, body, v)


def solve(qp: BoxQP, g: Array, lo: Array, hi: Array, v0: Array | None = None, iters: int = 20,
          safeguard: int = 20, tol: float = 1e-10, steps: int = 16) -> Solution:
    """min 0.5 v'Hv + g'v on lo <= v <= hi (one problem; ``vmap`` it for a batch).

    Fixed step counts, no data-dependent loop: under ``vmap`` a ``while_loop`` would run every
    episode until the slowest stops anyway, and over sharded host devices its batch-wide stopping
    test hung the engine (measured), so the cost is set by ``iters + safeguard`` alone.

    Args:
      qp: the prepared ``H`` (:func:`prepare`).
      g: (n,) the linear term.
      lo, hi: (n,) the box, lo <= hi.
      v0: (n,) a warm start (e.g. the shifted previous solution), clipped to the box; its bounds
        are the first active-set guess. None starts from the box point nearest 0.
      iters: primal-dual active-set steps (static), one Cholesky solve of size n each.
      safeguard: monotone projected-arc steps after them (static), one Cholesky solve each: where
        the active-set steps cycled (ill-conditioned H), these converge regardless.
      tol: ``converged`` when the scaled projected gradient ``max |v - clip(v - c (Hv + g))|`` is at
        most ``tol (1 + max |v|)`` at the end.
      steps: step lengths tried on each safeguard arc, 1, 1/2, ..., 2^(1 - steps) (static).

    Returns:
      :class:`Solution`: ``v`` in the box, whether the active-set steps ended on sets that held
      (then ``v`` is exact), and whether the residual test passed at the end.
    """
    v = jnp.clip(jnp.zeros_like(g) if v0 is None else v0, lo, hi)
    w, held = _pdas(qp, g, lo, hi, v, v0 is not None, iters)
    v = _safeguard(qp, g, lo, hi, jnp.clip(w, lo, hi), safeguard, steps)
    res = _residual(qp, v, linalg.matvec(qp.h, v) + g, lo, hi)
    return Solution(v=v, held=held, converged=res <= tol * (1.0 + jnp.max(jnp.abs(v))))


__all__ = ["BoxQP", "Solution", "prepare", "solve"]
