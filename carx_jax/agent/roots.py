"""The real roots of the EFE's stationary cubic on an interval, for the one-step agents' control search
(:mod:`carx_jax.agent.efe`).

J'(u) of the one-step objective is a cubic (:func:`carx_jax.agent.efe.stationary_cubic`). The search
splits [lo, hi] into the cubic's (at most three) monotone pieces at the roots of its derivative,
brackets a root on each by bisection, and then either names the grid indices that must hold the
grid's argmin (:func:`candidate_indices`, the default ``stationary`` search) or polishes each root
to full precision (:func:`cubic_roots`, the ``exact`` optimiser).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax.types import Array


def horner(coef: Array, u: Array) -> Array:
    """The cubic coef[0] u^3 + coef[1] u^2 + coef[2] u + coef[3] at u, by Horner's scheme."""
    return ((coef[0] * u + coef[1]) * u + coef[2]) * u + coef[3]


def _monotone_pieces(coef: tuple, lo, hi) -> list[tuple[Array, Array]]:
    """The cubic's three monotone pieces of [lo, hi], split at the roots of its derivative
    c'(u) = da u^2 + db u + dc (an empty piece where a root falls outside, or none is real).

    The pieces are separate scalar chains (not a stacked axis of length 3), which XLA fuses
    into far fewer, denser loops."""
    da, db, dc = 3.0 * coef[0], 2.0 * coef[1], coef[2]
    disc = db * db - 4.0 * da * dc
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    qq = -0.5 * (db + jnp.where(db >= 0, sq, -sq))
    r1 = jnp.where(disc >= 0, qq / da, lo)
    r2 = jnp.where(disc >= 0, dc / qq, lo)
    r1, r2 = (jnp.clip(jnp.nan_to_num(r, nan=lo, posinf=hi, neginf=lo), lo, hi) for r in (r1, r2))
    c_lo, c_hi = jnp.minimum(r1, r2), jnp.maximum(r1, r2)
    return [(jnp.full_like(c_lo, lo), c_lo), (c_lo, c_hi), (c_hi, jnp.full_like(c_hi, hi))]


def _bisected(coef: tuple, a: Array, b: Array, iters: int) -> tuple[Array, Array, Array, Array]:
    """``iters`` bisections of [a, b] on a monotone piece of the cubic: (a, b, whether the piece
    brackets a root, whether the cubic rises on it)."""
    bracket, rising = _bracket_head(coef, a, b)
    for _ in range(iters):
        a, b = _bisect_step(coef, a, b, rising)
    return a, b, bracket, rising


def _bracket_head(coef: tuple, a: Array, b: Array) -> tuple[Array, Array]:
    """(whether [a, b] brackets a root of the cubic, whether the cubic rises on it)."""
    f_a = horner(coef, a)
    return f_a * horner(coef, b) <= 0.0, f_a <= 0.0


def _bisect_step(coef: tuple, a: Array, b: Array, rising: Array) -> tuple[Array, Array]:
    """One bisection of [a, b]: the half that keeps the root."""
    mid = 0.5 * (a + b)
    go_right = (horner(coef, mid) <= 0.0) == rising
    return jax.lax.select(go_right, mid, a), jax.lax.select(go_right, b, mid)


def _bisected_in_loop(coef: tuple, pieces: list[tuple[Array, Array]], iters: int) -> list[tuple[Array, Array, Array]]:
    """:func:`_bisected` of every piece at once, the steps in a ``fori_loop``: [(a, b, whether the piece
    brackets a root)].

    The same comparisons as the unrolled steps, but XLA keeps the loop out of the fusion that
    gathers the candidates: unrolled, the ten-odd dependent steps were fused into the candidates'
    concatenation, and the engine's step ran 4-8% slower (2 x 10 000 episodes, in-process A/B).
    """
    heads = [_bracket_head(coef, a, b) for a, b in pieces]

    def step(_, brackets):
        return tuple(_bisect_step(coef, a, b, rising) for (a, b), (_, rising) in zip(brackets, heads))

    ends = jax.lax.fori_loop(0, iters, step, tuple(pieces))
    return [(a, b, bracket) for (a, b), (bracket, _) in zip(ends, heads)]


def candidate_bisections(n: int) -> int:
    """Bisections of :func:`candidate_indices` on an n-point grid: the final bracket under half a cell."""
    return int(np.ceil(np.log2(n))) + 1


def candidate_indices(coef: Array, lo: Array, hi: Array, n: int, rising_only: bool = False) -> Array:
    """Grid indices that must hold the grid argmin: the ends, and the grid point nearest
    each real root of the cubic in [lo, hi] with its two neighbours.

    If J(u_i) is no larger than at both neighbours, the continuous J has a local
    minimum, hence a root r of J', strictly between u_{i-1} and u_{i+1}. The roots are
    bracketed on the (at most three) intervals where the cubic is monotone, split
    at the roots of its derivative, and located by ceil(log2 n) + 1 bisections: the
    final bracket is under (n - 1) / (2n) cells wide, so its midpoint m is within a
    quarter cell of r. Then |m - i| < 1.25 cells, and the grid point nearest m is
    within 1.75 cells of u_i, hence at most one index away: the +-1 margin covers
    the grid minimiser with a quarter cell to spare for round-off in the cubic. (One
    bisection fewer and +-2 cells, 5 candidates per root instead of 3, cost more:
    the candidates' J, a logarithm each, are the larger part of the search.)

    ``coef`` is (4,) under ``vmap``, or (4, *batch) with the batch on trailing axes (the candidates
    are then (8 or 11, *batch)).

    ``rising_only``: the caller guarantees a positive leading coefficient (the
    variance term is on: see :func:`carx_jax.agent.efe.stationary_cubic`). The cubic then rises, falls
    between its critical points and rises again, and a root on the falling piece is
    a local maximum of J (J' goes from + to -), never next to a grid minimum: only
    the two rising pieces are searched (8 candidates instead of 11). When the cubic
    has no critical points the first two pieces are empty and the third is all of
    [lo, hi].
    """
    coef = tuple(coef[k] for k in range(4))  # indexed once (each index is an operation to trace)
    pieces = _monotone_pieces(coef, lo, hi)
    iters = candidate_bisections(n)  # final bracket: under half a cell (see above)
    cell = (hi - lo) / (n - 1)
    batch = jnp.shape(coef[0])  # () under vmap; trailing batch axes when called on them directly
    offsets = jnp.arange(-1, 2, dtype=jnp.int32).reshape((3,) + (1,) * len(batch))
    out = [jnp.broadcast_to(jnp.asarray([0, n - 1], jnp.int32).reshape((2,) + (1,) * len(batch)), (2,) + batch)]
    for a, b, bracket in _bisected_in_loop(coef, pieces[::2] if rising_only else pieces, iters):
        centre = jnp.where(bracket, jnp.round((0.5 * (a + b) - lo) / cell), 0.0).astype(jnp.int32)
        out.append(centre + offsets)
    return jnp.clip(jnp.concatenate(out), 0, n - 1)


def cubic_roots(coef: Array, lo: float, hi: float, rising_only: bool, iters: int = 8,
                 polish: int = 3) -> list[tuple[Array, Array]]:
    """The real roots of the cubic in [lo, hi] to full precision, one per monotone piece:
    ``[(root, found)]``. Each piece (split at the derivative's roots, as in
    :func:`candidate_indices`) is bracketed and bisected ``iters`` times, then polished by
    ``polish`` Newton steps kept inside the final bracket (a step leaving it bisects instead).
    ``rising_only`` searches only the pieces where the cubic rises (see candidate_indices)."""
    c = tuple(coef[k] for k in range(4))
    da, db, dc = 3.0 * c[0], 2.0 * c[1], c[2]  # c'(u) = da u^2 + db u + dc, for Newton's steps
    pieces = _monotone_pieces(c, lo, hi)
    out = []
    for a, b in pieces[::2] if rising_only else pieces:
        a, b, found, rising = _bisected(c, a, b, iters)
        x = 0.5 * (a + b)
        for _ in range(polish):
            fx = horner(c, x)
            go_right = (fx <= 0.0) == rising
            a, b = jax.lax.select(go_right, x, a), jax.lax.select(go_right, b, x)
            newton = x - fx / ((da * x + db) * x + dc)
            inside = (newton >= a) & (newton <= b)  # NaN (a zero slope) is not inside
            x = jnp.where(inside, newton, 0.5 * (a + b))
        out.append((jnp.where(found, x, lo), found))
    return out


__all__ = ["horner", "candidate_bisections", "candidate_indices", "cubic_roots"]
