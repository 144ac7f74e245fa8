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


def cholesky(m: Array, floor: Array | None = None) -> list[Array]:
    """Columns of the lower Cholesky factor of the (P, P) matrix m, written out.

    ``floor`` given: a modified factorisation of an indefinite m (Gill-Murray style): each pivot
    is replaced by max(|pivot|, floor), so L L' is positive definite and a Newton direction is
    a descent direction; where m is safely positive definite nothing changes. Without it a
    non-positive pivot gives NaN.
    """
    n = m.shape[-1]
    idx = jnp.arange(n)
    cols: list[Array] = []
    for j in range(n):
        col = m[:, j]
        for k in range(j):
            col = col - cols[k] * cols[k][j]
        piv = col[j]
        if floor is not None:
            piv = jnp.maximum(jnp.abs(piv), floor)
        root = jnp.sqrt(piv)
        cols.append(jnp.where(idx > j, col / root, jnp.where(idx == j, root, 0.0)))
    return cols


def cho_solve(cols: list[Array], b: Array) -> Array:
    """(L L')^-1 b from :func:`cholesky`'s columns."""
    n = len(cols)
    y, rem = [], b
    for j in range(n):
        yj = rem[j] / cols[j][j]
        y.append(yj)
        rem = rem - yj * cols[j]
    x = [None] * n
    for j in reversed(range(n)):
        acc = y[j]
        for k in range(j + 1, n):
            acc = acc - cols[j][k] * x[k]
        x[j] = acc / cols[j][j]
    return jnp.stack(x)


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


__all__ = ["dot", "matvec", "sum_axis", "prod_axis", "apply", "cholesky", "cho_solve", "ldl_solve"]
