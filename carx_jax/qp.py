"""A batched box-constrained convex QP solver in pure JAX: the dual active-set method.

Solves::

    min_v 0.5 v' H v + g' v   subject to   lo <= v <= hi

for a symmetric positive definite ``H`` fixed per run (prepared once on the host,
:func:`prepare`, which also inverts it) and a ``g``, ``lo``, ``hi`` that change every
call, as the linear MPC's condensed QP does (``carx_jax.controllers.mpc``).

The method is Goldfarb and Idnani's dual active-set method (1983, "A numerically
stable dual method for solving strictly convex quadratic programs", Math. Programming
27), specialised to bounds. It starts at the unconstrained minimiser ``-H^-1 g`` with
no bound active and, one step at a time, pushes the most violated bound ``j`` onto
its limit while every active bound stays on its own: the primal point moves along
``z = W e_j - W_.A (W_AA)^-1 W_Aj`` (``W = H^-1``), the active bounds' multipliers
change along ``(W_AA)^-1 W_Aj``. A step either lands ``v_j`` on its limit (``j``
joins the active set) or first brings an active bound's multiplier to zero (that
bound leaves, and the push on ``j`` goes on). Every multiplier stays >= 0, so when
no bound is violated the point is the exact minimiser (the KKT conditions hold);
the method ends after finitely many steps, about as many as the bounds active at
the solution (4 to 11 on the paper plant's MPC, on 9 000 measured QPs).

``(W_AA)^-1``, padded to n x n with the identity on the free bounds, is kept as a
sum of the rank-one terms each step adds (one per step: a bound joining or
leaving changes it by one), never factorised: a step costs a few n x n
multiply-adds and no solve. Fixed shapes and a fixed step count (``iters``), so
it runs inside ``lax.scan``; a problem that finishes early stays as it is.

**Layout.** Under ``vmap`` (the engine's episodes) :func:`solve` runs the whole batch
with the episodes on the *last* axis (a ``custom_vmap`` rule), so that every
multiply-add is one vector operation across episodes (5x faster than the same code
vmapped with the episodes first, measured). Every episode's numbers are the same
whatever the batch and the device count: only elementwise operations, with the
sums over the small dimensions spelled out (as in :mod:`carx_jax.linalg`; a
``jnp.sum`` there gave a lone problem other bits than the same one in a batch).

Why not a library: qpax (maintained, pure JAX) is a primal-dual interior-point
method for general ``Gx <= h``: it refactorises a KKT system every iteration and
runs 10-20 of them; jaxopt (``BoxOSQP``, ``BoxCDQP``) is in maintenance mode, and
its ADMM and coordinate-descent solvers converge linearly, too slowly for a 1e-6
agreement at this problem's conditioning (r = 1e-3 against q = 1). The primal-dual
active-set and projected-Newton solver this module held before needed 8-10
factorisations per QP on the same problems (measured) and was 4x slower.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax.types import Array


class BoxQP(NamedTuple):
    """The fixed part of the QP, prepared on the host (NumPy arrays, so a pytree of params)."""

    h: Array  # (n, n) symmetric positive definite
    w: Array  # (n, n) its inverse


class Solution(NamedTuple):
    v: Array  # (n,) the minimiser (within [lo, hi] to rounding where converged)
    converged: Array  # () bool: no bound violated and no push unfinished after the last step


def prepare(h, dtype=np.float64) -> BoxQP:
    """Check ``h`` (square, symmetric, positive definite), invert it in float64 and bind both.

    Host NumPy, nothing compiled.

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
        chol = np.linalg.cholesky(h)
    except np.linalg.LinAlgError:
        raise ValueError("H must be positive definite") from None
    inv_chol = np.linalg.solve(chol, np.eye(len(h)))
    w = inv_chol.T @ inv_chol
    return BoxQP(h=h.astype(dtype), w=(0.5 * (w + w.T)).astype(dtype))


# --------------------------------------------------------------------------- the batch-last kernel
# Arrays carry the episodes on the last axis: vectors (n, B), the matrix W (n, n) or (n, n, B).


def _matvec(m: Array, x: Array) -> Array:
    """m @ x per episode, the sum spelled out: m (n, k) or (n, k, B), x (k, B)."""
    column = (lambda k: m[:, k, None]) if m.ndim == 2 else (lambda k: m[:, k])
    acc = column(0) * x[0][None]
    for k in range(1, m.shape[1]):
        acc = acc + column(k) * x[k][None]
    return acc


def _pick(x: Array, onehot: Array) -> Array:
    """x[j_b, b] for a one-hot (n, B) mask: a sum of zeros and one value, exact."""
    return jnp.sum(jnp.where(onehot, x, 0.0), axis=0)


def _lanes(w: Array, g: Array, lo: Array, hi: Array, iters: int) -> tuple[Array, Array]:
    """The dual active-set steps for a batch of problems on the last axis: (v (n, B), converged (B,))."""
    n, lanes = g.shape
    dt = g.dtype
    lo, hi = jnp.broadcast_to(lo, (n, lanes)), jnp.broadcast_to(hi, (n, lanes))
    tol = 64 * jnp.finfo(dt).eps * (1.0 + jnp.maximum(jnp.abs(lo), jnp.abs(hi)))
    index = jnp.arange(n)[:, None]
    zeros = jnp.zeros((n, lanes), dt)

    def inverse_times(terms, coef, b):
        """(W_AA)^-1 b for b (n, B) zero off A, from the rank-one terms (iters, n, B), unused ones 0:
        sum_k coef_k t_k (t_k . b)."""
        dots = terms[:, 0] * b[0][None]  # (iters, B): t_k . b, the sum spelled out
        for q in range(1, n):
            dots = dots + terms[:, q] * b[q][None]
        dots = dots * coef
        acc = terms[0] * dots[0][None]
        for q in range(1, terms.shape[0]):
            acc = acc + terms[q] * dots[q][None]
        return acc

    def step(k, state):
        v, mu, active, side, terms, coef, pushing, sign, pushed = state
        excess = jnp.where(active, 0.0, jnp.maximum(v - hi, lo - v)) - tol
        worst = jnp.argmax(excess, axis=0)  # the most violated bound (lowest index on a tie)
        busy = pushing >= 0
        j = jnp.where(busy, pushing, worst)
        on_j = index == j[None]
        moving = busy | (_pick(excess, on_j) > 0)  # else this episode is done: nothing changes
        v_j, hi_j, lo_j = _pick(v, on_j), _pick(hi, on_j), _pick(lo, on_j)
        sign = jnp.where(busy, sign, jnp.where(v_j > hi_j, 1.0, -1.0))  # +1: push v_j down onto hi
        limit = jnp.where(sign > 0, hi_j, lo_j)
        w_j = _matvec(w, on_j.astype(dt))  # W e_j
        r = jnp.where(active, inverse_times(terms, coef, jnp.where(active, w_j, 0.0)), 0.0)  # (W_AA)^-1 W_Aj
        z = w_j - _matvec(w, r)  # the primal move per unit push; z_A = 0, z_j > 0
        z_j = _pick(z, on_j)
        full = (v_j - limit) * sign / z_j  # the push that lands v_j on its limit
        fall = sign * side * r  # how fast each active multiplier falls per unit push
        falling = active & (fall > 0)
        ratio = jnp.where(falling, mu / jnp.where(falling, fall, 1.0), jnp.inf)
        i = jnp.argmin(ratio, axis=0)  # the first active multiplier to reach zero
        partial = jnp.min(ratio, axis=0)
        joins = moving & (full <= partial)
        leaves = moving & ~joins
        t = jnp.where(moving, jnp.where(joins, full, partial), 0.0)
        on_i = index == i[None]
        add, drop = on_j & joins[None], on_i & leaves[None]
        v = jnp.where(add, limit[None], v - (t * sign)[None] * z)
        mu = jnp.where(add, (pushed + t)[None], jnp.where(drop, 0.0, jnp.where(active, mu - t[None] * fall, mu)))
        side = jnp.where(add, sign[None], jnp.where(drop, 0.0, side))
        # the rank-one change of (W_AA)^-1: j joins: (r - e_j)(r - e_j)' / z_j; i leaves: -y y' / y_i
        # with y = (W_AA)^-1 e_i (and the identity's e_i e_i' on the free bounds, never used)
        y_col = jnp.where(active, inverse_times(terms, coef, (on_i & active).astype(dt)), 0.0)
        y_ii = _pick(y_col, on_i)
        term = jnp.where(joins[None], jnp.where(on_j, -1.0, r), y_col)
        weight = jnp.where(joins, 1.0 / z_j, jnp.where(leaves, -1.0 / jnp.where(leaves, y_ii, 1.0), 0.0))
        terms = terms.at[k].set(jnp.where(moving[None], term, 0.0))
        coef = coef.at[k].set(weight)
        active = jnp.where(add, True, jnp.where(drop, False, active))
        pushed = jnp.where(leaves, pushed + t, 0.0)
        pushing = jnp.where(leaves, j, -1)
        return v, mu, active, side, terms, coef, pushing, sign, pushed

    state = (-_matvec(w, g), zeros, jnp.zeros((n, lanes), bool), zeros, jnp.zeros((iters, n, lanes), dt),
             jnp.zeros((iters, lanes), dt), jnp.full((lanes,), -1), jnp.zeros((lanes,), dt), jnp.zeros((lanes,), dt))
    state = jax.lax.fori_loop(0, iters, step, state)
    v, _, active, _, _, _, pushing, _, _ = state
    violated = jnp.where(active, 0.0, jnp.maximum(v - hi, lo - v)) > tol
    return v, (pushing < 0) & ~jnp.any(violated, axis=0)


@functools.cache
def _solver(iters: int):
    """The solver for ``iters`` steps: one problem as a batch of one, and a batch (under ``vmap``)
    with the episodes moved to the last axis."""

    @jax.custom_batching.custom_vmap
    def solve_one(w, g, lo, hi):
        v, ok = _lanes(w, g[:, None], lo[:, None], hi[:, None], iters)
        return v[:, 0], ok[0]

    @solve_one.def_vmap
    def solve_batch(axis_size, in_batched, w, g, lo, hi):
        w_b, g_b, lo_b, hi_b = in_batched
        w = jnp.moveaxis(w, 0, -1) if w_b else w
        g = jnp.moveaxis(g, 0, -1) if g_b else jnp.broadcast_to(g[:, None], (g.shape[0], axis_size))
        lo = jnp.moveaxis(lo, 0, -1) if lo_b else lo[:, None]
        hi = jnp.moveaxis(hi, 0, -1) if hi_b else hi[:, None]
        v, ok = _lanes(w, g, lo, hi, iters)
        return (v.T, ok), (True, True)

    return solve_one


def solve(qp: BoxQP, g: Array, lo: Array, hi: Array, iters: int = 16) -> Solution:
    """min 0.5 v'Hv + g'v on lo <= v <= hi (one problem; ``vmap`` it for a batch).

    Args:
      qp: the prepared ``H`` and its inverse (:func:`prepare`).
      g: (n,) the linear term.
      lo, hi: (n,) the box, lo <= hi.
      iters: dual active-set steps (static): each adds a bound to the active set or drops one;
        a problem needs about as many as the bounds active at its solution (plus the drops).
        The cost grows as ``iters**2`` (every step reads the rank-one terms so far). On the CPU
        with jax 0.10.2, counts below 16 compiled to code 4-6x slower than 16 itself (measured:
        XLA seems to unroll short loops), so 16 is both the default and the cheapest.

    Returns:
      :class:`Solution`: ``v`` and whether the steps sufficed (every bound satisfied, to 64 ulp of
      its size, and the last push finished); where they did, ``v`` is the exact minimiser to
      rounding.
    """
    v, ok = _solver(int(iters))(qp.w, g, lo, hi)
    return Solution(v=v, converged=ok)


__all__ = ["BoxQP", "Solution", "prepare", "solve"]
