"""The optimisers of one planning problem (:class:`carx_jax.agent.problem.Problem`): projected
Newton on the closed-form gradient and Hessian, the optax optimisers, and the restarts whose
lowest J wins (:func:`minimise`, with the symmetric phase's exact zeros kept).

Every choice among candidates (trial steps, restarts) takes the lowest J and the lowest index
on a tie, by a chain of selects (:func:`lowest`), so the chosen plan's numbers are copied
exactly.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from carx_jax.agent.problem import Gram, Problem, gradient, gram, gram_grad_hess, gram_value, symmetric, value
from carx_jax.linalg import cho_solve, cholesky
from carx_jax.linalg import sum_axis as _sum
from carx_jax.types import Array

OPTIMIZERS = ("newton", "optax")
METHODS = ("adam", "sgd", "lbfgs")
CONSTRAINTS = ("project", "barrier")
START_NAMES = ("previous plan shifted", "u_min/2", "0", "u_max/2", "u_min", "u_max")
LINE_SEARCH = 10  # step sizes 1, 1/2, ..., 2^-9 (and 0) tried at once in each Newton iteration
TRIAL_LANES = 8  # the trial plans are padded to a multiple of this (more than 4 of them)


class PlanSpec(NamedTuple):
    """Static settings of the planner (shapes and branches): the optimiser's, and the nested solver's
    (``solver``, ``iters``: read by :func:`carx_jax.agent.plan.solve`)."""

    horizon: int
    optimizer: str = "newton"
    steps: int = 10
    restarts: int = 6
    solver: str = "jacobi"
    iters: int = 3
    method: str = "adam"
    learning_rate: float = 0.05
    constraint: str = "project"
    barrier: tuple[float, float] = (1e-2, 1e-10)
    line_search: int = LINE_SEARCH
    race: tuple[int, int] = (0, 0)
    later: tuple[int, int] = (0, 0)  # (restarts, steps) of the nested iterations after the first; 0: as the first

    def after_first(self) -> "PlanSpec | None":
        """The settings of the best responses after the first nested iteration, or None where they are the
        first's (``later`` (0, 0)). Their starts are the first ``later[0]`` of :data:`START_NAMES` (the warm
        start is the previous iteration's plan) and they run ``later[1]`` iterations, with no race."""
        if self.later == (0, 0):
            return None
        restarts, steps = self.later
        return self._replace(restarts=restarts or self.restarts, steps=steps or self.steps, race=(0, 0),
                             later=(0, 0))


def projected_gradient(pb: Problem, v: Array, grad: Array) -> Array:
    """v - clip(v - grad): zero exactly at a first-order (KKT) point of the box problem."""
    return v - jnp.clip(v - grad, pb.lo, pb.hi)


def first_minimum(values: Array) -> Array:
    """Index of the lowest value, the lowest index on ties; NaN counts as +inf."""
    return lowest(values)[0]


def lowest(values: Array, items: Array | None = None) -> tuple[Array, Array | None]:
    """(:func:`first_minimum` of ``values`` (n,), ``items[that index]``).

    A chain of n - 1 comparisons over the slices (n is small and static), not a reduction:
    XLA then computes ``values`` in one vectorised loop and the choice in another, where a
    reduction kernel evaluates its operand's whole expression element by element inside a
    scalar loop. The item is carried along by selects, not gathered: its numbers are copied
    exactly.
    """
    values = jnp.where(jnp.isnan(values), jnp.inf, values)
    best, index = values[0], jnp.zeros((), jnp.int32)
    item = None if items is None else items[0]
    for k in range(1, values.shape[0]):
        take = values[k] < best  # strictly lower: a tie keeps the earlier index
        best, index = jnp.where(take, values[k], best), jnp.where(take, k, index)
        if items is not None:
            item = jnp.where(take, items[k], item)
    return index, item


def pivot_floor(diagonal: list[Array]) -> Array:
    """The modified Cholesky factor's smallest pivot for a Hessian of this diagonal: 1e-12 (1 + max |entry|).

    The maximum is a chain of elementwise maxima (exact and NaN-propagating, as ``jnp.max``): XLA's
    CPU code sent ``jnp.max``'s reduction of P numbers per problem to a library kernel of its own,
    and the chain fuses with its neighbours (the same plans, 1.04x: docs/planning.md, Speed)."""
    top = jnp.abs(diagonal[0])
    for entry in diagonal[1:]:
        top = jnp.maximum(top, jnp.abs(entry))
    return 1e-12 * (1.0 + top)


def newton(pb: Problem, v0: Array, steps: int, line_search: int = LINE_SEARCH, gm: Gram | None = None,
           prefix: tuple[int, ...] | None = None) -> Array:
    """``steps`` iterations of projected Newton from v0 (inside [lo, hi]).

    Each iteration: the variables at a bound whose gradient points outward are held (they
    take the gradient as direction, which the projection cancels); the others take the
    modified-Cholesky Newton direction of their block of the Hessian; the plans
    clip(v - s d) for s = 1, 1/2, ..., 2^-(line_search - 1) and s = 0 are scored at once and the
    lowest J kept, so J never rises and the iterates never leave the box. J, its gradient and
    Hessian come from the problem's :class:`Gram` form (``gm``, formed here if not given), with the
    exact zeros of a causal problem skipped where ``prefix`` is given (:func:`carx_jax.agent.problem.causal_prefix`).
    """
    sizes = [2.0 ** -k for k in range(line_search)] + [0.0]
    # repeats of s = 0 up to a multiple of TRIAL_LANES: they never win (a tie keeps the earlier
    # trial), and XLA's CPU code scores a whole number of vector widths (11 trial plans took 2x the
    # time of 16: docs/planning.md, Speed)
    sizes += [0.0] * (-len(sizes) % TRIAL_LANES if len(sizes) > TRIAL_LANES // 2 else 0)
    steps_sizes = jnp.asarray(sizes, v0.dtype)
    gm = gram(pb) if gm is None else gm

    def body(_, v):
        grad, hess = gram_grad_hess(pb, gm, v, prefix)
        held = ((v <= pb.lo) & (grad > 0)) | ((v >= pb.hi) & (grad < 0))
        free = ~held
        p = v.shape[0]
        # the held variables' rows and columns replaced by the identity's, entry by entry (linalg.cholesky)
        m = [[jnp.where(free[i] & free[j], hess[i, j], 1.0 if i == j else 0.0) for j in range(i + 1)] for i in range(p)]
        floor = pivot_floor([hess[i, i] for i in range(p)])
        rhs = [jnp.where(free[i], grad[i], 0.0) for i in range(p)]
        direction = jnp.where(free, jnp.stack(cho_solve(cholesky(m, floor), rhs)), grad)
        trial = jnp.clip(v[None, :] - steps_sizes[:, None] * direction[None, :], pb.lo, pb.hi)
        scores = jax.vmap(lambda t: gram_value(pb, gm, t, prefix))(trial)
        return lowest(scores, trial)[1]

    return jax.lax.fori_loop(0, steps, body, v0)


def optax_run(pb: Problem, v0: Array, spec: PlanSpec) -> Array:
    """``spec.steps`` steps of an optax optimiser on the closed-form gradient, the limits kept by
    projection (a clip after every step) or by a log barrier whose weight falls geometrically
    from ``barrier[0]`` to ``barrier[1]``. The learning rate decays geometrically to 1e-4 of
    ``learning_rate`` over the run (a constant step leaves adam and sgd hovering around the
    minimum). The lowest J seen is returned (the iterates of these methods need not descend)."""
    import optax  # imported here: the one-step agents never need it

    n = spec.steps
    box = pb.hi > pb.lo
    width = jnp.where(box, pb.hi - pb.lo, 1.0)
    inner_lo, inner_hi = pb.lo + 1e-9 * width * box, pb.hi - 1e-9 * width * box
    barrier = spec.constraint == "barrier"
    mu0, mu1 = spec.barrier
    decay = (mu1 / mu0) ** (1.0 / max(n - 1, 1))

    def barrier_value(v, mu):
        logs = jnp.where(box, jnp.log(jnp.where(box, v - pb.lo, 1.0)) + jnp.log(jnp.where(box, pb.hi - v, 1.0)), 0.0)
        return value(pb, v) - mu * _sum(logs, 0)

    def barrier_grad(v, mu):
        g = gradient(pb, v)
        return g - mu * jnp.where(box, 1.0 / jnp.where(box, v - pb.lo, 1.0) - 1.0 / jnp.where(box, pb.hi - v, 1.0), 0.0)

    schedule = optax.exponential_decay(spec.learning_rate, transition_steps=max(n, 1), decay_rate=1e-4)
    if spec.method == "lbfgs":
        # a bounded backtracking search: under vmap a while loop runs until every episode is done
        opt = optax.lbfgs(learning_rate=None, linesearch=optax.scale_by_backtracking_linesearch(
            max_backtracking_steps=12, store_grad=True))
    elif spec.method == "sgd":
        opt = optax.sgd(schedule)
    else:
        opt = optax.adam(schedule)
    v0 = jnp.clip(v0, inner_lo, inner_hi) if barrier else v0
    state = opt.init(v0)

    def body(k, carry):
        v, st, best, best_j = carry
        mu = mu0 * decay ** k if barrier else 0.0
        obj = (lambda t: barrier_value(t, mu)) if barrier else (lambda t: value(pb, t))
        g = barrier_grad(v, mu) if barrier else gradient(pb, v)
        if spec.method == "lbfgs":
            upd, st = opt.update(g, st, v, value=obj(v), grad=g, value_fn=obj)
        else:
            upd, st = opt.update(g, st, v)
        v = optax.apply_updates(v, upd)
        v = jnp.clip(v, inner_lo, inner_hi) if barrier else jnp.clip(v, pb.lo, pb.hi)
        v = jnp.where(jnp.isfinite(v), v, best)
        j = value(pb, v)
        better = j < best_j
        return v, st, jnp.where(better, v, best), jnp.where(better, j, best_j)

    j0 = value(pb, v0)
    _, _, best, best_j = jax.lax.fori_loop(0, n, body, (v0, state, v0, jnp.where(jnp.isnan(j0), jnp.inf, j0)))
    if barrier:  # the barrier keeps the iterates inside: a control it left near a limit is tried at the limit
        near = 1e-3 * width
        snapped = jnp.where(best - pb.lo < near, pb.lo, jnp.where(pb.hi - best < near, pb.hi, best))
        best = jnp.where(value(pb, snapped) < best_j, snapped, best)
    return best


def starts(pb: Problem, warm: Array, count: int) -> Array:
    """The first ``count`` of the start plans (:data:`START_NAMES`): the warm plan, then the constant
    plans u_min/2, 0, u_max/2, u_min, u_max (all clipped to the box), (count, P)."""
    zero = jnp.zeros_like(warm)
    table = [warm, 0.5 * pb.lo + zero, zero, 0.5 * pb.hi + zero, pb.lo + zero, pb.hi + zero]
    return jnp.clip(jnp.stack(table[:count]), pb.lo, pb.hi)


def minimise(pb: Problem, warm: Array, spec: PlanSpec, lead: int = 0, prefix: tuple[int, ...] | None = None) -> Array:
    """The best plan over the restarts (lowest J, the lowest start index on ties).

    While J is symmetric (every past control 0: J(-v) = J(v) with a centred box, :func:`symmetric`),
    the zero plan wins every tie within round-off, and otherwise the plan and its mirror tie: the
    one whose lead control (variable ``lead``) is not positive is taken, the rule of the one-step
    agents, and a lead of -0 becomes +0. ``prefix``: the problem is causal
    (:func:`carx_jax.agent.problem.causal_prefix`), and Newton skips its exact zeros.
    """
    begin = starts(pb, warm, spec.restarts)
    race, survivors = spec.race
    if spec.optimizer == "newton":
        gm = gram(pb)  # once for all the starts
        run = lambda s, n: newton(pb, s, n, spec.line_search, gm, prefix)  # noqa: E731
        if race > 0:
            # every start runs `race` iterations; the `survivors` with the lowest J (the lowest start on
            # a tie) run the rest, in that order
            early = jax.vmap(lambda s: run(s, race))(begin)
            scores = jax.vmap(lambda t: gram_value(pb, gm, t, prefix))(early)
            picks = []
            for _ in range(survivors):
                k = first_minimum(scores)
                picks.append(k)
                scores = scores.at[k].set(jnp.inf)
            ends = jax.vmap(lambda s: run(s, spec.steps - race))(early[jnp.stack(picks)])
        else:
            ends = jax.vmap(lambda s: run(s, spec.steps))(begin)
    else:
        ends = jax.vmap(lambda s: optax_run(pb, s, spec))(begin)
    scores = jax.vmap(lambda t: value(pb, t))(ends)
    v = lowest(scores, ends)[1]
    centred = jnp.all(pb.lo == -pb.hi)
    # While J is exactly symmetric the zero plan is a stationary point, and a start that converges to
    # it (slowly, where the minimum is degenerate) ends a few 1e-9 away with J equal to J(0) within
    # round-off; the sign of that leftover would decide the first exploratory move. Keep the exact
    # zeros: the zero plan wins every such tie (1e-12 relative), as the one-step agents' rule.
    zero = jnp.zeros_like(v)
    j_v, j_0 = value(pb, v), value(pb, zero)
    v = jnp.where(symmetric(pb) & (j_0 <= j_v + 1e-12 * (1.0 + jnp.abs(j_v))), zero, v)
    flip = centred & (v[lead] > 0) & (value(pb, -v) <= value(pb, v))
    v = jnp.where(flip, -v, v)
    return jnp.where(v == 0.0, jnp.zeros_like(v), v)


__all__ = ["PlanSpec", "OPTIMIZERS", "METHODS", "CONSTRAINTS", "START_NAMES", "LINE_SEARCH", "projected_gradient",
           "first_minimum", "lowest", "pivot_floor", "newton", "optax_run", "starts", "minimise"]
