"""Small fixed-size linear algebra written as elementwise operations.

Under ``vmap`` XLA turns ``jnp.dot`` of tiny vectors into a batched dot kernel
whose summation order depends on the batch size, so the same episode could
differ in its last bits between a chunk of 144 and one of 2000 episodes. These
helpers spell out the sums (left to right, over a small static dimension) as
elementwise multiply-adds, which are the same for every element whatever the
batch: one episode's numbers never depend on how many run beside it.
"""

from __future__ import annotations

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


__all__ = ["dot", "matvec"]
