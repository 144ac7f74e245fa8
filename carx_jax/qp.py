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
residual check. Under ``vmap`` the ``while_loop`` runs until every episode of the batch
has stopped (at most ``max_iter`` steps); an episode that stopped keeps its answer.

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
    iterations: Array  # () int32: projected Newton steps taken (0 when the start is already the answer)
    converged: Array  # () bool: stopped by the tolerance (residual or step), not by max_iter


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


def _newton_direction(qp: BoxQP, grad: Array, free: Array) -> Array:
    """-H_FF^-1 grad_F on the free set F, -c grad on the rest: one Cholesky solve of the masked
    matrix D_F H D_F + D_A (fixed shape whatever the set)."""
    f = free.astype(qp.h.dtype)
    m = qp.h * f[:, None] * f[None, :] + jnp.diag(1.0 - f)
    chol = jnp.linalg.cholesky(m)
    d_free = jax.scipy.linalg.cho_solve((chol, True), -grad * f)
    return jnp.where(free, d_free, -qp.c * grad)


def solve(qp: BoxQP, g: Array, lo: Array, hi: Array, v0: Array | None = None, max_iter: int = 20,
          tol: float = 1e-10, steps: int = 16) -> Solution:
    """min 0.5 v'Hv + g'v on lo <= v <= hi (one problem; ``vmap`` it for a batch).

    Args:
      qp: the prepared ``H`` (:func:`prepare`).
      g: (n,) the linear term.
      lo, hi: (n,) the box, lo <= hi.
      v0: (n,) a warm start (e.g. the shifted previous solution), clipped to the box; None
        starts from the box point nearest 0.
      max_iter: the most projected Newton steps (static); each is one Cholesky solve of size n.
      tol: stop once the scaled projected gradient ``max |v - clip(v - c (Hv + g))|``, or the last
        step's largest change, is at most ``tol (1 + max |v|)`` (relative to the solution's size).
      steps: step lengths tried per iteration, 1, 1/2, ..., 2^(1 - steps) (static).

    Returns:
      :class:`Solution`: ``v`` in the box, the steps taken and whether the residual reached ``tol``.
    """
    v = jnp.clip(jnp.zeros_like(g) if v0 is None else v0, lo, hi)
    alphas = 0.5 ** jnp.arange(steps, dtype=g.dtype)

    def measure(v):
        grad = linalg.matvec(qp.h, v) + g
        return grad, _residual(qp, v, grad, lo, hi)

    def body(carry):
        v, grad, res, k, _ = carry
        eps = jnp.minimum(res, 1e-3 * jnp.max(hi - lo))  # Bertsekas' eps-active set, shrinking with the residual
        active = ((v <= lo + eps) & (grad > 0)) | ((v >= hi - eps) & (grad < 0))
        d = _newton_direction(qp, grad, ~active)
        trial = jnp.clip(v[None, :] + alphas[:, None] * d[None, :], lo, hi)  # (steps, n): the projected arc
        f = jax.vmap(lambda t: _objective(qp, t, g))(trial)
        best = jnp.argmin(f)
        improved = f[best] < _objective(qp, v, g)
        v_new = jnp.where(improved, trial[best], v)
        grad_new, res_new = measure(v_new)
        moved = jnp.max(jnp.abs(v_new - v))
        return v_new, grad_new, res_new, k + 1, moved <= tol * (1.0 + jnp.max(jnp.abs(v_new)))

    def cond(carry):
        v, _, res, k, stalled = carry
        return (res > tol * (1.0 + jnp.max(jnp.abs(v)))) & (k < max_iter) & ~stalled

    grad, res = measure(v)
    start = (v, grad, res, jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    v, _, res, k, stalled = jax.lax.while_loop(cond, body, start)
    return Solution(v=v, iterations=k, converged=(res <= tol * (1.0 + jnp.max(jnp.abs(v)))) | stalled)


__all__ = ["BoxQP", "Solution", "prepare", "solve"]
