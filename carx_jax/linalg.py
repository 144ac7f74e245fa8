"""Small fixed-size linear algebra written as elementwise operations.

Under ``vmap`` XLA turns ``jnp.dot`` of tiny vectors into a batched dot kernel
whose summation order depends on the batch size, so the same episode could
differ in its last bits between a chunk of 144 and one of 2000 episodes. These
helpers spell out the sums (left to right, over a small static dimension) as
elementwise multiply-adds, which are the same for every element whatever the
batch: one episode's numbers never depend on how many run beside it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from carx_jax.types import Array


def dot(a: Array, b: Array) -> Array:
    """sum_k a[k] b[k] over the first axis (extra trailing axes broadcast)."""
    acc = a[0] * b[0]
    for k in range(1, a.shape[0]):
        acc = acc + a[k] * b[k]
    return acc


def matvec(m: Array, x: Array) -> Array:
    """m @ x for a (n, k) matrix and a (k,) vector."""
    acc = m[:, 0] * x[0]
    for k in range(1, m.shape[1]):
        acc = acc + m[:, k] * x[k]
    return acc


def sum_axis(x: Array, axis: int) -> Array:
    """Sum over one small static axis, left to right (no reduction kernel)."""
    acc = jax.lax.index_in_dim(x, 0, axis, keepdims=False)  # slices, not a transpose: XLA fuses them
    for k in range(1, x.shape[axis]):
        acc = acc + jax.lax.index_in_dim(x, k, axis, keepdims=False)
    return acc


def prod_axis(x: Array, axis: int) -> Array:
    """Product over one small static axis, left to right."""
    acc = jax.lax.index_in_dim(x, 0, axis, keepdims=False)
    for k in range(1, x.shape[axis]):
        acc = acc * jax.lax.index_in_dim(x, k, axis, keepdims=False)
    return acc


def apply(m: Array, v: Array) -> Array:
    """m @ v over the last axis of m, any leading axes on either (broadcast)."""
    acc = m[..., 0] * v[..., 0]
    for k in range(1, m.shape[-1]):
        acc = acc + m[..., k] * v[..., k]
    return acc


# --------------------------------------------------------------------------- small dense factorisations


def cholesky(m: list[list[Array]], floor: Array | None = None) -> list[list[Array]]:
    """The lower Cholesky factor of a small symmetric matrix given entry by entry, written out.

    ``m[i][j]`` (j <= i) is the lower triangle, each entry an array of the same shape (under ``vmap``,
    one number per problem); the factor comes back the same way, ``L[i][j]`` for j <= i. Entry by
    entry, not as (P, P) blocks: under ``vmap`` each entry is then one contiguous batch vector, and
    XLA's CPU code reads it without striding through the batch's matrices (the planner's Newton
    iterations alone 1.2x faster on one core than with masked column blocks: docs/planning.md, Speed).

    ``floor`` given: a modified factorisation of an indefinite m (Gill-Murray style): each pivot
    is replaced by max(|pivot|, floor), so L L' is positive definite and a Newton direction is
    a descent direction; where m is safely positive definite nothing changes. Without it a
    non-positive pivot gives NaN.
    """
    n = len(m)
    L: list[list[Array]] = [[None] * (i + 1) for i in range(n)]
    for j in range(n):
        col = [m[i][j] for i in range(j, n)]  # column j from the diagonal down
        for k in range(j):
            col = [col[r] - L[j + r][k] * L[j][k] for r in range(len(col))]
        piv = col[0] if floor is None else jnp.maximum(jnp.abs(col[0]), floor)
        root = jnp.sqrt(piv)
        L[j][j] = root
        for r in range(1, len(col)):
            L[j + r][j] = col[r] / root
    return L


def cho_solve(L: list[list[Array]], b: list[Array]) -> list[Array]:
    """(L L')^-1 b from :func:`cholesky`'s factor, entry by entry (b and the result: one array per entry)."""
    n = len(L)
    y, rem = [], list(b)
    for j in range(n):
        yj = rem[j] / L[j][j]
        y.append(yj)
        for i in range(j + 1, n):
            rem[i] = rem[i] - yj * L[i][j]
    x: list[Array] = [None] * n
    for j in reversed(range(n)):
        acc = y[j]
        for k in range(j + 1, n):
            acc = acc - L[k][j] * x[k]
        x[j] = acc / L[j][j]
    return x


def lower(m: Array) -> list[list[Array]]:
    """The lower triangle of a (P, P) matrix entry by entry, as :func:`cholesky` takes it."""
    return [[m[i, j] for j in range(i + 1)] for i in range(m.shape[-1])]


def ldl_solve(m: Array, b: Array) -> Array:
    """m^-1 b for a symmetric m, by an unpivoted L D L' factorisation written out (D may hold
    negative pivots: m need not be positive definite)."""
    n = m.shape[-1]
    idx = jnp.arange(n)
    cols: list[Array] = []
    piv: list[Array] = []
    for j in range(n):
        col = m[:, j]
        for k in range(j):
            col = col - cols[k] * (cols[k][j] * piv[k])
        piv.append(col[j])
        cols.append(jnp.where(idx > j, col / col[j], jnp.where(idx == j, 1.0, 0.0)))
    rem, y = b, []
    for j in range(n):
        y.append(rem[j])
        rem = rem - rem[j] * cols[j]
    x = [None] * n
    for j in reversed(range(n)):
        acc = y[j] / piv[j]
        for k in range(j + 1, n):
            acc = acc - cols[j][k] * x[k]
        x[j] = acc
    return jnp.stack(x)


__all__ = ["dot", "matvec", "sum_axis", "prod_axis", "apply", "cholesky", "cho_solve", "lower", "ldl_solve"]
