"""Planning H steps ahead: the horizon-H expected free energy, its closed-form gradient and
Hessian, the iterative optimisers (projected Newton, optax) and the nested optimisation of
coupled agents.

The objective (paper Secs. 3.3-3.4, pinned in issue 10). At step k, after the belief update,
every agent i plans v_i = (v_i1, ..., v_iH) in [u_min, u_max]^H and applies v_i1. The
beliefs stay fixed over the plan. The regressor phi_it of step t is today's x(u) with the
memories rolled forward: the output slots hold the readings up to y_k and then the
*predicted means* m_js = mu_j' phi_js of the steps s < t (the agent's own and, for a
coupled agent, the other agents', under their plans); the own control slots hold v_it,
v_i,t-1, ..., v_i1, then the real past controls. With r_it = 1 + phi_it' Lambda_i^-1 phi_it,

    J_i(V) = sum_t [ (m_it - m*_i)^2 / (2 v*_i) + beta_i/(alpha_i - 1) r_it / (2 v*_i)
                     - ln(r_it) / 2 + eta v_it^2 / 2 ],

each term switchable, ``efe_form=legacy`` doubling the first three. H = 1 is the one-step
objective of :mod:`carx_jax.agent.efe`.

The rolled-forward regressors are affine in the joint plan V (agents, H): phi = X0 + G vec(V)
(:func:`affine_regressors`, the linear part taken exactly by forward-mode differentiation of
the rollout). With z = L^-1 phi (Lambda = L L'), m = mu' phi and q = |z|^2, every agent's J is
a sum of squares of affine maps and of ln(1 + |affine|^2): :class:`Problem` holds those small
matrices, and :func:`value`, :func:`grad_hess` are their closed forms. Newton's iterations use
the same closed forms on the problem's Gram form (:class:`Gram`: F'F, F'f, f'f formed once), and
every J of more than one step takes one logarithm per 8 steps (:func:`log_product`); while J is
exactly symmetric the zero plan wins ties (:func:`symmetric`, :func:`minimise`).

Sums over the small static axes are written out (as in :mod:`carx_jax.linalg`), so an
episode's numbers never depend on how many episodes run beside it.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax.types import Array

OPTIMIZERS = ("newton", "optax")
METHODS = ("adam", "sgd", "lbfgs")
CONSTRAINTS = ("project", "barrier")
SOLVERS = ("jacobi", "gauss_seidel", "team")
START_NAMES = ("previous plan shifted", "u_min/2", "0", "u_max/2", "u_min", "u_max")
LINE_SEARCH = 10  # step sizes 1, 1/2, ..., 2^-9 (and 0) tried at once in each Newton iteration


class PlanSpec(NamedTuple):
    """Static settings of the planner (shapes and branches)."""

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


# --------------------------------------------------------------------------- written-out sums


def _sum(x: Array, axis: int) -> Array:
    """Sum over one small static axis, left to right (no reduction kernel)."""
    acc = jax.lax.index_in_dim(x, 0, axis, keepdims=False)  # slices, not a transpose: XLA fuses them
    for k in range(1, x.shape[axis]):
        acc = acc + jax.lax.index_in_dim(x, k, axis, keepdims=False)
    return acc


def _prod(x: Array, axis: int) -> Array:
    """Product over one small static axis, left to right."""
    acc = jax.lax.index_in_dim(x, 0, axis, keepdims=False)
    for k in range(1, x.shape[axis]):
        acc = acc * jax.lax.index_in_dim(x, k, axis, keepdims=False)
    return acc


def _apply(M: Array, v: Array) -> Array:
    """M @ v over the last axis of M (any leading axes), written out."""
    acc = M[..., 0] * v[..., 0]
    for k in range(1, M.shape[-1]):
        acc = acc + M[..., k] * v[..., k]
    return acc


# --------------------------------------------------------------------------- the objective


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

    The planner's line search scores 11 trial plans per Newton iteration, and each scalar
    logarithm costs about ten multiply-adds on the CPU: one per 8 steps instead of one per
    step is most of the planner's time at H = 5 (docs/planning.md, Speed). Each factor is
    capped at 2^127 (1.7e38) so a product of 8 cannot overflow: a cap that binds means a
    regressor 1e19 times the prior's scale, where the variance term outweighs the log by
    dozens of orders of magnitude.
    """
    n = q.shape[-1]
    factors = jnp.minimum(1.0 + q, LOG_CAP)
    logs = [jnp.log(_prod(factors[..., k:k + LOG_CHUNK], -1)) for k in range(0, n, LOG_CHUNK)]
    total = logs[0]
    for extra in logs[1:]:
        total = total + extra
    return total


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
    grad, y, w, r = _gradient_terms(pb, v)
    u = 4.0 * pb.c[:, None] / (r * r)
    yy = y[..., :, None] * y[..., None, :]
    hess = fixed + _sum(_sum(w[..., None, None] * ftf + u[..., None, None] * yy, 1), 0)
    return grad, hess


def gradient(pb: Problem, v: Array) -> Array:
    """The gradient alone (what the first-order methods use): no Hessian is formed."""
    return _gradient_terms(pb, v)[0]


def _gradient_terms(pb: Problem, v: Array) -> tuple[Array, Array, Array, Array]:
    """(gradient, F'z (K, H, P), 2b - 2c/r (K, H), r (K, H)): the gradient and the pieces of it the
    Hessian reuses."""
    res = pb.d + _apply(pb.g, v)
    z = pb.f + _apply(pb.F, v)
    r = 1.0 + _sum(z * z, -1)
    y = _sum(pb.F * z[..., None], -2)  # F'z: (K, H, P)
    w = 2.0 * pb.b[:, None] - 2.0 * pb.c[:, None] / r
    ga = 2.0 * pb.a[:, None] * res
    grad = _sum(_sum(ga[..., None] * pb.g + w[..., None] * y, 1), 0) + 2.0 * pb.e * v
    return grad, y, w, r


# --------------------------------------------------------------------------- small dense algebra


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


# --------------------------------------------------------------------------- optimisers


class Gram(NamedTuple):
    """The parts of a :class:`Problem` that Newton's iterations need, formed once per problem: with
    z = f + F v, F'z = c + A v and |z|^2 = s + v'(c + F'z), so an iteration never forms z (a
    D-vector per agent and step) and costs P^2 per agent and step instead of 2 D P."""

    A: Array  # (K, H, P, P) F'F
    c: Array  # (K, H, P) F'f
    s: Array  # (K, H) f'f
    fixed: Array  # (P, P) sum 2a g g' + 2 diag(e)


def gram(pb: Problem) -> Gram:
    ftf, fixed = hessian_parts(pb)
    return Gram(A=ftf, c=_sum(pb.F * pb.f[..., :, None], -2), s=_sum(pb.f * pb.f, -1), fixed=fixed)


def _gram_terms(pb: Problem, gm: Gram, v: Array) -> tuple[Array, Array, Array]:
    """(res = d + g v (K, H), y = F'z (K, H, P), q = |z|^2 (K, H)) at v, from the Gram form."""
    res = pb.d + _apply(pb.g, v)
    y = gm.c + _apply(gm.A, v)
    q = gm.s + _apply(gm.c + y, v)
    return res, y, jnp.maximum(q, 0.0)


def gram_value(pb: Problem, gm: Gram, v: Array) -> Array:
    """:func:`value` from the Gram form (the same J up to rounding)."""
    res, _, q = _gram_terms(pb, gm, v)
    return _objective(pb, v, res, q)


def gram_grad_hess(pb: Problem, gm: Gram, v: Array) -> tuple[Array, Array]:
    """:func:`grad_hess` from the Gram form (the same up to rounding)."""
    res, y, q = _gram_terms(pb, gm, v)
    r = 1.0 + q
    w = 2.0 * pb.b[:, None] - 2.0 * pb.c[:, None] / r
    u = 4.0 * pb.c[:, None] / (r * r)
    ga = 2.0 * pb.a[:, None] * res
    grad = _sum(_sum(ga[..., None] * pb.g + w[..., None] * y, 1), 0) + 2.0 * pb.e * v
    yy = y[..., :, None] * y[..., None, :]
    hess = gm.fixed + _sum(_sum(w[..., None, None] * gm.A + u[..., None, None] * yy, 1), 0)
    return grad, hess


def newton(pb: Problem, v0: Array, steps: int, line_search: int = LINE_SEARCH, gm: Gram | None = None) -> Array:
    """``steps`` iterations of projected Newton from v0 (inside [lo, hi]).

    Each iteration: the variables at a bound whose gradient points outward are held (they
    take the gradient as direction, which the projection cancels); the others take the
    modified-Cholesky Newton direction of their block of the Hessian; the plans
    clip(v - s d) for s = 1, 1/2, ..., 2^-(line_search - 1) and s = 0 are scored at once and the
    lowest J kept, so J never rises and the iterates never leave the box. J, its gradient and
    Hessian come from the problem's :class:`Gram` form (``gm``, formed here if not given).
    """
    steps_sizes = jnp.asarray([2.0 ** -k for k in range(line_search)] + [0.0], v0.dtype)
    gm = gram(pb) if gm is None else gm

    def body(_, v):
        grad, hess = gram_grad_hess(pb, gm, v)
        held = ((v <= pb.lo) & (grad > 0)) | ((v >= pb.hi) & (grad < 0))
        free = ~held
        m = jnp.where(free[:, None] & free[None, :], hess, jnp.eye(v.shape[0], dtype=v.dtype))
        floor = 1e-12 * (1.0 + jnp.max(jnp.abs(jnp.diagonal(hess))))
        direction = cho_solve(cholesky(m, floor), jnp.where(free, grad, 0.0))
        direction = jnp.where(free, direction, grad)
        trial = jnp.clip(v[None, :] - steps_sizes[:, None] * direction[None, :], pb.lo, pb.hi)
        scores = jax.vmap(lambda t: gram_value(pb, gm, t))(trial)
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


def symmetric(pb: Problem) -> Array:
    """Whether J(-v) = J(v) holds exactly, by the problem's structure: a centred box, every residual
    either free of v (g = 0) or zero at v = 0 (d = 0), and every F'f zero (no term of q odd in v)."""
    odd_res = jnp.any(pb.g != 0, axis=-1) & (pb.d != 0)
    cross = _sum(pb.F * pb.f[..., :, None], -2)  # F'f (K, H, P)
    return jnp.all(pb.lo == -pb.hi) & ~jnp.any(odd_res) & ~jnp.any(cross != 0)


def minimise(pb: Problem, warm: Array, spec: PlanSpec, lead: int = 0) -> Array:
    """The best plan over the restarts (lowest J, the lowest start index on ties).

    While J is symmetric (every past control 0: J(-v) = J(v) with a centred box, :func:`symmetric`),
    the zero plan wins every tie within round-off, and otherwise the plan and its mirror tie: the
    one whose lead control (variable ``lead``) is not positive is taken, the rule of the one-step
    agents, and a lead of -0 becomes +0.
    """
    begin = starts(pb, warm, spec.restarts)
    race, survivors = spec.race
    if spec.optimizer == "newton":
        gm = gram(pb)  # once for all the starts
        run = lambda s, n: newton(pb, s, n, spec.line_search, gm)  # noqa: E731
        if race > 0:
            # every start runs `race` iterations; the `survivors` with the lowest J (the lowest start on
            # a tie) run the rest, in that order
            early = jax.vmap(lambda s: run(s, race))(begin)
            scores = jax.vmap(lambda t: gram_value(pb, gm, t))(early)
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


# --------------------------------------------------------------------------- the agents' problems


class Objective(NamedTuple):
    """Every agent's J as affine maps of the joint plan vec(V) (N H,): see :class:`Problem`."""

    d: Array  # (N, H)   m_it - m*_i at V = 0
    g: Array  # (N, H, NH)
    f: Array  # (N, H, D)
    F: Array  # (N, H, D, NH)
    a: Array  # (N,)
    b: Array  # (N,)
    c: Array  # (N,)
    eta: Array  # (N,)  eta / 2 (the control prior's weight), 0 when the term is off


def affine_regressors(rollout: Callable[[Array], Array], n_agents: int, horizon: int, dtype) -> tuple[Array, Array]:
    """(X0, G) with rollout(V) = X0 + G vec(V): X0 (N, H, D), G (N, H, D, N H).

    ``rollout`` is affine in V, so its forward-mode derivative is its linear part, exactly.
    """
    zero = jnp.zeros((n_agents, horizon), dtype)
    x0, lin = jax.linearize(rollout, zero)
    basis = jnp.eye(n_agents * horizon, dtype=dtype).reshape(n_agents * horizon, n_agents, horizon)
    cols = jax.vmap(lin)(basis)  # (NH, N, H, D)
    return x0, jnp.moveaxis(cols, 0, -1)


def objective(beliefs, x0: Array, G: Array, goal_mean: Array, goal_var: Array, eta: Array, *, form: str,
              terms: tuple[str, ...], forward: Callable) -> Objective:
    """The agents' closed-form objective from the rolled-forward regressors (one belief per agent)."""
    scale = 1.0 if form == "paper" else 2.0
    n, h, dim = x0.shape
    zero = jnp.zeros((n,), x0.dtype)
    goal_var, eta = jnp.asarray(goal_var, x0.dtype), jnp.asarray(eta, x0.dtype)
    a = scale / (2.0 * goal_var) + zero if "goal" in terms else zero
    b = scale * beliefs.beta / (beliefs.alpha - 1.0) / (2.0 * goal_var) + zero if "variance" in terms else zero
    c = scale * 0.5 + zero if "info_gain" in terms else zero
    e = 0.5 * eta + zero if "control_prior" in terms else zero

    def one(mean, chol, xi, gi):
        rhs = jnp.concatenate([xi.T, gi.transpose(1, 0, 2).reshape(dim, -1)], axis=1)  # (D, H + H NH)
        sol = forward(chol, rhs)
        f = sol[:, :h].T
        F = sol[:, h:].reshape(dim, h, -1).transpose(1, 0, 2)
        d = _sum(mean[None, :] * xi, -1)
        g = _sum(mean[None, :, None] * gi, 1)
        return d, g, f, F

    d, g, f, F = jax.vmap(one)(beliefs.mean, beliefs.chol, x0, G)
    return Objective(d=d - jnp.asarray(goal_mean, x0.dtype)[:, None], g=g, f=f, F=F, a=a, b=b, c=c, eta=e)


def _own_problem(ob: Objective, i, V: Array, lo: float, hi: float) -> Problem:
    """Agent i's problem over its own plan (H,), the others' plans held at V."""
    n, h = V.shape
    own = (jnp.arange(n) == i)[:, None]
    others = jnp.where(own, 0.0, V).reshape(-1)
    pick = lambda m: m.reshape(m.shape[:-1] + (n, h))[..., i, :]  # noqa: E731
    d, g, f, F = ob.d[i], ob.g[i], ob.f[i], ob.F[i]
    full = jnp.full((h,), 1.0, V.dtype)
    return Problem(
        d=(d + _apply(g, others))[None], g=pick(g)[None], f=(f + _apply(F, others))[None], F=pick(F)[None],
        a=ob.a[i][None], b=ob.b[i][None], c=ob.c[i][None], e=ob.eta[i] * full, lo=lo * full, hi=hi * full,
    )


def team_problem(ob: Objective, active: np.ndarray, lo: float, hi: float) -> Problem:
    """The sum of every agent's J over every actuated agent's plan (a passive agent's plan is held
    at 0 by a box [0, 0])."""
    n, h = ob.d.shape
    act = jnp.repeat(jnp.asarray(active, ob.d.dtype), h)
    eta = jnp.repeat(ob.eta, h) * act
    return Problem(d=ob.d, g=ob.g, f=ob.f, F=ob.F, a=ob.a, b=ob.b, c=ob.c, e=eta, lo=lo * act, hi=hi * act)


class PlanInfo(NamedTuple):
    """What the planner reports per agent: its J at the plan, the Laplace variance of its first
    control, the final projected-gradient norm and the nested iteration's last plan change."""

    efe: Array  # J_i(V)
    u_var: Array  # (Hessian of J_i over the own plan)^-1 [0, 0]: negative where J_i is not convex there; 0: passive
    grad_norm: Array  # |v_i - clip(v_i - grad_i J_i)|
    nested_residual: Array  # max_t |v_it(last iteration) - v_it(the one before)|


def solve(ob: Objective, warm: Array, spec: PlanSpec, active: np.ndarray, limits: tuple[float, float],
          coupled: bool) -> tuple[Array, PlanInfo]:
    """Every agent's plan (N, H) by the nested solver of ``spec``, from the warm plans (N, H)."""
    lo, hi = limits
    n, h = warm.shape
    act = jnp.asarray(active)[:, None]
    V = jnp.where(act, warm, 0.0)
    iters = spec.iters if coupled else 1  # separate agents: one best response is the fixed point
    prev = V
    if spec.solver == "team":
        lead = int(np.flatnonzero(active)[0]) * h
        prev, V = V, minimise(team_problem(ob, active, lo, hi), V.reshape(-1), spec, lead).reshape(n, h)
    else:
        best_response = lambda i, W: minimise(_own_problem(ob, i, W, lo, hi), W[i], spec)  # noqa: E731
        for _ in range(iters):
            prev = V
            if spec.solver == "jacobi":
                V = jax.vmap(best_response, in_axes=(0, None))(jnp.arange(n), V)
            else:  # gauss_seidel: in index order, each on the newest plans
                for i in range(n):
                    V = V.at[i].set(best_response(i, V))
            V = jnp.where(act, V, 0.0)
    residual = jnp.max(jnp.abs(V - prev), axis=1)

    def report(i):
        pb = _own_problem(ob, i, V, lo, hi)
        grad, hess = grad_hess(pb, V[i])
        e1 = jnp.zeros((h,), V.dtype).at[0].set(1.0)
        u_var = ldl_solve(hess, e1)[0]
        return value(pb, V[i]), u_var, jnp.sqrt(_sum(projected_gradient(pb, V[i], grad) ** 2, 0))

    efe, u_var, gnorm = jax.vmap(report)(jnp.arange(n))
    passive = ~jnp.asarray(active)
    u_var = jnp.where(passive, 0.0, u_var)
    gnorm = jnp.where(passive, 0.0, gnorm)
    return V, PlanInfo(efe=efe, u_var=u_var, grad_norm=gnorm, nested_residual=residual)


def shifted(plan: Array) -> Array:
    """The previous step's plan moved one step on (its last control repeated)."""
    return jnp.concatenate([plan[:, 1:], plan[:, -1:]], axis=1)


__all__ = ["PlanSpec", "Problem", "Objective", "PlanInfo", "value", "grad_hess", "newton", "minimise", "solve",
           "affine_regressors", "objective", "shifted", "team_problem"]
