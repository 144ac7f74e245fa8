"""Planning ahead (issue 10): the horizon-H expected free energy, its closed-form derivatives,
the projected Newton and optax optimisers, the nested solvers of coupled agents.

The objective is checked against tests/plan_oracle.py (NumPy, written from the issue's text,
each agent's regressor built from only the slots it uses, the memories rolled forward step
by step); the closed-form gradient and Hessian against finite differences of it; the plans
against SciPy's bound-constrained L-BFGS-B from many starts; H = 1 against the exact one-step
minimiser of carx_jax.agent.efe.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import belief_from
from plan_oracle import horizon_efe, prediction
from scipy import optimize

import carx_jax
from carx_jax import checks, controllers, linalg, plants
from carx_jax.agent import belief as ng
from carx_jax.agent import efe, optimise, plan, problem
from carx_jax.controllers import arx_efe

SLOW = pytest.mark.slow


# --------------------------------------------------------------------------- closed forms


def random_problem(rng, k=2, h=3, d=4, p=5):
    return problem.Problem(
        d=jnp.asarray(rng.standard_normal((k, h))), g=jnp.asarray(rng.standard_normal((k, h, p))),
        f=jnp.asarray(rng.standard_normal((k, h, d))), F=jnp.asarray(rng.standard_normal((k, h, d, p))),
        a=jnp.asarray(rng.uniform(0.1, 2, k)), b=jnp.asarray(rng.uniform(0.01, 1, k)),
        c=jnp.asarray(rng.uniform(0.2, 1, k)), e=jnp.asarray(rng.uniform(0, 0.1, p)),
        lo=-jnp.ones(p), hi=jnp.ones(p),
    )


def problem_value_numpy(pb, v):
    """The Problem's objective with NumPy, term by term."""
    total = float(np.sum(np.asarray(pb.e) * v * v))
    for k in range(pb.d.shape[0]):
        for t in range(pb.d.shape[1]):
            res = float(pb.d[k, t] + np.asarray(pb.g[k, t]) @ v)
            z = np.asarray(pb.f[k, t]) + np.asarray(pb.F[k, t]) @ v
            q = float(z @ z)
            total += float(pb.a[k]) * res**2 + float(pb.b[k]) * (1 + q) - float(pb.c[k]) * np.log1p(q)
    return total


def test_value_gradient_and_hessian_match_numpy_and_finite_differences(rng):
    for _ in range(5):
        pb = random_problem(rng)
        v = rng.uniform(-1, 1, 5)
        assert abs(float(problem.value(pb, jnp.asarray(v))) - problem_value_numpy(pb, v)) <= 1e-12 * (
            1 + abs(problem_value_numpy(pb, v)))
        grad, hess = (np.asarray(a) for a in problem.grad_hess(pb, jnp.asarray(v)))
        h = 1e-5
        fd_g = np.array([(problem_value_numpy(pb, v + h * e) - problem_value_numpy(pb, v - h * e)) / (2 * h)
                         for e in np.eye(5)])
        np.testing.assert_allclose(grad, fd_g, rtol=1e-7, atol=1e-7)
        fd_h = np.array([(np.asarray(problem.grad_hess(pb, jnp.asarray(v + h * e))[0])
                          - np.asarray(problem.grad_hess(pb, jnp.asarray(v - h * e))[0])) / (2 * h) for e in np.eye(5)])
        np.testing.assert_allclose(hess, fd_h, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(hess, hess.T)
        np.testing.assert_allclose(np.asarray(problem.gradient(pb, jnp.asarray(v))), grad, rtol=1e-14, atol=1e-14)


def test_the_gram_form_gives_the_same_objective_gradient_and_hessian(rng):
    """Newton's iterations use J, its gradient and Hessian from F'F, F'f and f'f (problem.Gram): the
    same as the direct forms, and as the NumPy objective, to round-off."""
    for h in (1, 3, 9):  # 9 steps: the logarithm of a product over two groups of factors
        pb = random_problem(rng, h=h)
        gm = problem.gram(pb)
        for _ in range(3):
            v = rng.uniform(-1, 1, 5)
            ref = problem_value_numpy(pb, v)
            assert abs(float(problem.gram_value(pb, gm, jnp.asarray(v))) - ref) <= 1e-12 * (1 + abs(ref))
            grad, hess = problem.grad_hess(pb, jnp.asarray(v))
            g2, h2 = problem.gram_grad_hess(pb, gm, jnp.asarray(v))
            np.testing.assert_allclose(np.asarray(g2), np.asarray(grad), rtol=1e-11, atol=1e-11)
            np.testing.assert_allclose(np.asarray(h2), np.asarray(hess), rtol=1e-11, atol=1e-11)


def causal_problem(rng, h=5, d=6):
    """One agent's own problem whose step t depends on the plan's first t + 1 controls only."""
    pb = random_problem(rng, k=1, h=h, d=d, p=h)
    later = np.arange(h)[None, :] > np.arange(h)[:, None]  # (t, p): control p comes after step t
    return pb._replace(g=jnp.where(later[None], 0.0, pb.g), F=jnp.where(later[None, :, None, :], 0.0, pb.F))


@pytest.mark.parametrize("h", [1, 5, pytest.param(2, marks=SLOW), pytest.param(9, marks=SLOW)])
def test_causal_problems_skip_only_exact_zeros(rng, h):
    """problem.causal_prefix: Newton's terms of step t use the first t + 1 controls; on a causal
    problem J, its gradient and Hessian, and Newton's plans are the dense forms' to round-off."""
    with pytest.raises(ValueError, match="P = 6, H = 3"):
        problem.causal_prefix(random_problem(rng, k=1, h=3, p=6))
    solve = jax.jit(jax.vmap(lambda pb, v, pre: optimise.newton(pb, v, 10, prefix=pre), in_axes=(0, 0, None)),
                    static_argnums=2)
    prefix = problem.causal_prefix(causal_problem(rng, h=h))
    assert prefix == tuple(range(1, h + 1))
    pbs = [causal_problem(rng, h=h) for _ in range(40)]
    for pb in pbs[:3]:
        gm = problem.gram(pb)
        v = jnp.asarray(rng.uniform(-1, 1, h))
        ref = float(problem.gram_value(pb, gm, v))
        assert abs(float(problem.gram_value(pb, gm, v, prefix)) - ref) <= 1e-12 * (1 + abs(ref))
        grad, hess = problem.gram_grad_hess(pb, gm, v)
        g2, h2 = problem.gram_grad_hess(pb, gm, v, prefix)
        np.testing.assert_allclose(np.asarray(g2), np.asarray(grad), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(h2), np.asarray(hess), rtol=1e-12, atol=1e-12)
    batch = jax.tree.map(lambda *x: jnp.stack(x), *pbs)
    v0 = jnp.asarray(rng.uniform(-1, 1, (len(pbs), h)))
    dense, skipped = np.asarray(solve(batch, v0, None)), np.asarray(solve(batch, v0, prefix))
    j_dense = np.array([problem_value_numpy(pb, x) for pb, x in zip(pbs, dense)])
    j_skipped = np.array([problem_value_numpy(pb, x) for pb, x in zip(pbs, skipped)])
    # J is flat near its minimum: the plans agree to about 1e-8 (2.4e-8 over 1 200 problems, H = 2, 5, 9)
    assert np.all(np.abs(j_skipped - j_dense) <= 1e-12 * (1 + np.abs(j_dense))), np.max(np.abs(j_skipped - j_dense))
    assert np.all(np.abs(skipped - dense) <= 2e-7)


def test_the_padded_line_search_keeps_the_plans_to_the_bit(rng, monkeypatch):
    """optimise.TRIAL_LANES: the trial step sizes are padded with repeats of s = 0 (16 trial plans for
    11) for the CPU's vector width; a repeat never wins a tie, so Newton's plans are the unpadded ones."""
    h = 5
    pbs = [causal_problem(rng, h=h) for _ in range(60)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *pbs)
    v0 = jnp.asarray(rng.uniform(-1, 1, (len(pbs), h)))

    def plans():
        solve = jax.jit(jax.vmap(lambda pb, v: optimise.newton(pb, v, 10, prefix=tuple(range(1, h + 1)))))
        return np.asarray(solve(batch, v0))

    padded = plans()
    monkeypatch.setattr(optimise, "TRIAL_LANES", 1)  # no padding
    np.testing.assert_array_equal(padded, plans())


def test_log_product_is_the_sum_of_the_logs_and_cannot_overflow(rng):
    """sum_t ln(1 + q_t) with one logarithm per 8 factors: equal to the sum of log1p to round-off
    over 20 orders of magnitude of q, and finite where an uncapped product of 8 would overflow."""
    for h in (2, 5, 8, 9, 17):
        q = 10.0 ** rng.uniform(-12, 8, (200, h))
        ref = np.log1p(q).sum(axis=1)
        got = np.asarray(problem.log_product(jnp.asarray(q)))
        np.testing.assert_allclose(got, ref, rtol=4e-16 * h, atol=4e-16 * h)
    with np.errstate(over="ignore"):
        assert np.isinf(np.prod(np.full(8, 1e300)))
    huge = np.asarray(problem.log_product(jnp.full((1, 8), 1e300)))
    assert np.all(np.isfinite(huge)) and float(huge[0]) == pytest.approx(8 * 127 * np.log(2.0), rel=1e-15)
    # the cap binds only beyond 2^127: just below it, the product of 8 is exact to rounding
    below = np.asarray(problem.log_product(jnp.full((1, 8), 1e38)))
    assert float(below[0]) == pytest.approx(8 * np.log1p(1e38), rel=1e-15)


def test_the_elementwise_logarithm_is_within_one_ulp_of_numpys(rng):
    """problem.log (the planner's vectorisable float64 logarithm): within 1 ulp of NumPy's over 600
    orders of magnitude, near 1 and at powers of 2, exact at 1, NaN kept."""
    x = np.concatenate([10.0 ** rng.uniform(-300, 300, 200_000), 1.0 + 10.0 ** rng.uniform(-16, -1, 20_000),
                        1.0 - 10.0 ** rng.uniform(-16, -1, 20_000), rng.uniform(0.5, 2.0, 20_000),
                        [np.sqrt(0.5), np.sqrt(2.0), np.nextafter(np.sqrt(2.0), 0), 2.0 ** 1016, 2.0 ** 127],
                        2.0 ** np.arange(-1000, 1001, 7)])
    got = np.asarray(jax.jit(problem.log)(jnp.asarray(x)))
    ref = np.log(x)
    ulps = np.abs(got - ref) / np.spacing(np.abs(ref))
    assert np.all(np.isfinite(got)) and float(np.max(ulps)) <= 1.0, float(np.max(ulps))
    assert float(problem.log(jnp.asarray(1.0))) == 0.0
    assert np.isnan(float(problem.log(jnp.asarray(np.nan))))


def test_the_line_search_choice_is_the_first_minimum():
    """optimise.lowest: the lowest value's index and item, the first one on ties, NaN never chosen."""
    vals = jnp.asarray([3.0, 1.0, jnp.nan, 1.0, 2.0])
    items = jnp.arange(5.0)[:, None] * jnp.ones((1, 2))
    index, item = optimise.lowest(vals, items)
    assert int(index) == 1 and np.array_equal(np.asarray(item), [1.0, 1.0])
    assert int(optimise.first_minimum(jnp.asarray([jnp.nan, jnp.nan]))) == 0
    assert int(optimise.first_minimum(jnp.asarray([jnp.nan, 5.0, 4.0, 4.0]))) == 2


def _solve_entries(m, b, floor=None):
    """linalg.cholesky and cho_solve, entry by entry, on a NumPy matrix and right-hand side."""
    L = linalg.cholesky(linalg.lower(jnp.asarray(m)), None if floor is None else jnp.asarray(floor))
    return L, np.asarray(jnp.stack(linalg.cho_solve(L, [jnp.asarray(x) for x in b])))


def test_modified_cholesky_solves_and_makes_a_descent_direction(rng):
    a = rng.standard_normal((6, 6))
    spd = a @ a.T + 0.5 * np.eye(6)
    b = rng.standard_normal(6)
    L, x = _solve_entries(spd, b)
    np.testing.assert_allclose(x, np.linalg.solve(spd, b), rtol=1e-10)
    dense = np.array([[float(L[i][j]) if j <= i else 0.0 for j in range(6)] for i in range(6)])
    np.testing.assert_allclose(dense, np.linalg.cholesky(spd), rtol=1e-12, atol=1e-14)
    _, same = _solve_entries(spd, b, floor=1e-12)  # a floor below every pivot changes nothing
    assert np.array_equal(same, x)
    indefinite = (a + a.T) / 2
    assert np.linalg.eigvalsh(indefinite).min() < 0
    assert np.isnan(_solve_entries(indefinite, b)[1]).any()
    d = _solve_entries(indefinite, b, floor=1e-8)[1]
    assert np.all(np.isfinite(d)) and float(d @ b) > 0  # -d descends along -grad = -b


def test_the_entrywise_cholesky_gives_each_problem_its_own_bits_under_vmap(rng):
    """Entry by entry under vmap (one contiguous batch vector per entry): each problem's solution is the
    one it gets alone, to the bit, and NumPy's to round-off, modified pivots included."""
    a = rng.standard_normal((64, 5, 5))
    m = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(5)
    m[::4] = (a[::4] + a[::4].transpose(0, 2, 1)) / 2  # every fourth indefinite
    b = rng.standard_normal((64, 5))
    floor = 1e-3
    batched = jax.jit(jax.vmap(lambda mm, bb: jnp.stack(linalg.cho_solve(
        linalg.cholesky(linalg.lower(mm), jnp.asarray(floor)), [bb[i] for i in range(5)]))))
    out = np.asarray(batched(jnp.asarray(m), jnp.asarray(b)))
    for k in (0, 1, 4, 63):
        alone = np.asarray(batched(jnp.asarray(m[k:k + 1]), jnp.asarray(b[k:k + 1])))[0]
        assert np.array_equal(alone, out[k])
    spd = np.arange(64) % 4 != 0
    np.testing.assert_allclose(out[spd], np.linalg.solve(m[spd], b[spd][..., None])[..., 0], rtol=1e-9, atol=1e-12)
    assert np.all(np.isfinite(out)) and np.all(np.einsum("ki,ki->k", out, b) > 0)


def test_the_pivot_floor_is_the_largest_diagonal_entry_exactly(rng):
    """optimise.pivot_floor (a chain of maxima) gives jnp.max's floor to the bit, under vmap too, NaN kept."""
    hess = rng.standard_normal((500, 5, 5)) * 10.0 ** rng.integers(-8, 9, (500, 1, 1))
    hess[3, 2, 2] = np.nan
    hess[4] = -0.0
    reference = 1e-12 * (1.0 + np.max(np.abs(np.diagonal(hess, axis1=1, axis2=2)), axis=1))
    chain = jax.jit(jax.vmap(lambda h: optimise.pivot_floor([h[i, i] for i in range(5)])))
    floor = np.asarray(chain(jnp.asarray(hess)))
    assert np.isnan(floor[3]) and floor[4] == 1e-12
    assert np.array_equal(floor, reference, equal_nan=True)


def _minimised(pbs, warm, spec):
    return jax.jit(jax.vmap(lambda p, w: optimise.minimise(p, w, spec)))(pbs, warm)


@pytest.fixture(scope="module")
def speed_case():
    """200 random problems (H = 5, D = 7), their warm plans, the 6 starts, the best start's J, and the
    default planner's plans and J."""
    rng = np.random.default_rng(7)
    n, p = 200, 5
    pbs = jax.tree.map(lambda *x: jnp.stack(x), *[random_problem(rng, k=1, h=5, d=7, p=p) for _ in range(n)])
    warm = jnp.asarray(rng.uniform(-1, 1, (n, p)))
    starts = jax.vmap(lambda pb, w: optimise.starts(pb, w, 6))(pbs, warm)  # (n, 6, P)
    best_start = np.min(np.asarray(jax.vmap(jax.vmap(problem.value, in_axes=(None, 0)))(pbs, starts)), axis=1)
    base = optimise.PlanSpec(horizon=5)
    v_full = np.asarray(_minimised(pbs, warm, base))
    full = np.asarray(jax.jit(jax.vmap(problem.value))(pbs, v_full))
    return pbs, warm, starts, best_start, base, v_full, full


def test_a_race_that_keeps_every_start_gives_the_full_planners_plans(speed_case):
    """``agent.opt.race`` [3, 6] with 6 starts splits each start's iterations in two (3 + 7): the same
    plans as the default, to round-off (the two programs are compiled apart, and XLA need not fuse,
    hence round, the Gram form's products alike in both)."""
    pbs, warm, _, _, base, v_full, full = speed_case
    v_every = np.asarray(_minimised(pbs, warm, base._replace(race=(3, 6))))
    every = np.asarray(jax.jit(jax.vmap(problem.value))(pbs, v_every))
    assert np.abs(v_full - v_every).max() <= 1e-7
    assert np.all(np.abs(every - full) <= 1e-12 * np.maximum(1, np.abs(full)))


@pytest.mark.parametrize("ls,race", [(10, (3, 2)), pytest.param(3, (0, 0), marks=SLOW),
                                     pytest.param(1, (0, 0), marks=SLOW), pytest.param(10, (1, 1), marks=SLOW),
                                     pytest.param(3, (3, 2), marks=SLOW)])
def test_newtons_speed_settings_keep_the_plans_feasible_and_descending(speed_case, ls, race):
    """``agent.opt.line_search`` and ``agent.opt.race`` (issue 10's speed, opt-in): on random problems the
    plans stay in the box and finite, never end above the best start (Newton's scored line search keeps
    s = 0), a race never ends above the starts it keeps, and most problems reach the default's J."""
    pbs, warm, starts, best_start, base, _, full = speed_case
    spec = base._replace(line_search=ls, race=race)
    v = np.asarray(_minimised(pbs, warm, spec))
    j = np.asarray(jax.jit(jax.vmap(problem.value))(pbs, v))
    assert np.all(np.isfinite(v)) and np.all(np.abs(v) <= 1.0)
    assert np.all(j <= best_start + 1e-12 * np.maximum(1, np.abs(best_start)))
    if race != (0, 0):  # the survivors' early plans: J no larger at the end than at the best of them
        run = lambda pb, s: optimise.newton(pb, s, race[0], ls)  # noqa: E731
        early = jax.vmap(jax.vmap(run, in_axes=(None, 0)))(pbs, starts)
        j_early = np.asarray(jax.vmap(jax.vmap(problem.value, in_axes=(None, 0)))(pbs, early))
        assert np.all(j <= j_early.min(axis=1) + 1e-12 * np.maximum(1, np.abs(j_early.min(axis=1))))
    # cheaper settings may stop short, never beyond the full planner's best by construction; most
    # problems reach the same J
    close = np.abs(j - full) <= 1e-9 * np.maximum(1, np.abs(full))
    assert close.mean() >= 0.9, close.mean()


@pytest.mark.parametrize("overrides,field,words", [
    (["agent.optimizer=newton", "agent.horizon=3", "agent.opt.line_search=0"], "agent.opt.line_search",
     ">= 1 and <= 30"),
    (["agent.optimizer=newton", "agent.horizon=3", "agent.opt.race=[10,2]"], "agent.opt.race",
     "< agent.opt.steps (10)"),
    (["agent.optimizer=newton", "agent.horizon=3", "agent.opt.steps=4", "agent.opt.race=[4,2]"], "agent.opt.race",
     "< agent.opt.steps (4)"),
    (["agent.optimizer=newton", "agent.horizon=3", "agent.opt.race=[3,7]"], "agent.opt.race",
     "<= agent.opt.restarts (6)"),
    (["agent.optimizer=newton", "agent.horizon=3", "agent.opt.restarts=2", "agent.opt.race=[3,3]"], "agent.opt.race",
     "<= agent.opt.restarts (2)"),
    (["agent.optimizer=newton", "agent.horizon=3", "agent.opt.race=[3,0]"], "agent.opt.race", ">= 1"),
    (["agent.optimizer=newton", "agent.horizon=3", "agent.opt.race=[3]"], "agent.opt.race", "[0, 0] (off)"),
    (["agent.optimizer=optax", "agent.horizon=3", "agent.opt.race=[3,2]"], "agent.opt.race",
     "newton only (it is optax)"),
    (["agent.opt.line_search=4"], "agent.opt.line_search", "newton only (it is stationary)"),
    (["agent.optimizer=newton", "agent.horizon=3", "agent.nested.restarts=0"], "agent.nested.restarts",
     ">= 1 and <= 6"),
    (["agent.optimizer=newton", "agent.horizon=3", "agent.nested.restarts=7"], "agent.nested.restarts",
     ">= 1 and <= 6"),
    (["agent.optimizer=newton", "agent.horizon=3", "agent.nested.steps=0"], "agent.nested.steps", ">= 1"),
    (["agent.optimizer=newton", "agent.horizon=3", "agent.nested.solver=team", "agent.nested.restarts=1"],
     "agent.nested.restarts", "team has no nested iterations"),
])
def test_newtons_speed_settings_say_what_is_allowed(overrides, field, words):
    with pytest.raises(checks.ConfigError) as err:
        carx_jax.load_config(overrides)
    assert str(err.value).startswith(field) and words in str(err.value), str(err.value)


# --------------------------------------------------------------------------- H = 1 against the exact minimiser

D1, J1 = 6, 4


def one_step_case(rng):
    mu = rng.uniform(-3, 3, D1)
    a = rng.standard_normal((D1, D1))
    lam = a @ a.T * 10 ** rng.uniform(-3, 1) + 0.1 * np.eye(D1)
    x0 = rng.uniform(-3, 3, D1)
    x0[J1] = 0.0
    eta = 0.0 if rng.random() < 0.3 else 10 ** rng.uniform(-5, 0)
    return (mu, lam, x0, rng.uniform(1.01, 50), 10 ** rng.uniform(-4, 1), rng.uniform(-3, 3),
            10 ** rng.uniform(-2, 1), eta)


@functools.lru_cache(maxsize=None)
def one_step_pair(spec):
    def run(mu, lam, x0, a, b, gm, gv, eta):
        bel = belief_from(mu, lam, a, b)
        p = efe.EFEParams(goal_mean=gm, goal_var=gv, eta=eta)
        _, info = efe.act(bel, x0, J1, (-1.0, 1.0), p, n_grid=999, search="exact")
        roll = lambda V: (x0 + V[0, 0] * jnp.eye(D1)[J1])[None, None, :]  # noqa: E731
        x, G = plan.affine_regressors(roll, 1, 1, jnp.float64)
        ob = plan.objective(jax.tree.map(lambda leaf: leaf[None], bel), x, G, gm[None], gv[None], eta[None],
                            form="paper", terms=efe.TERMS, forward=ng.forward)
        V, pi = plan.solve(ob, jnp.zeros((1, 1)), spec, np.array([True]), (-1.0, 1.0), coupled=False)
        # J'' at the plan from the one-step engine's moments (m = m0 + s u, q = q0 + 2 w u + p u^2):
        # J = A (m - m*)^2 + B (q + 1) - C ln(q + 1) + E u^2, differentiated by hand
        mom, u = efe.moments(bel, x0, J1), V[0, 0]
        big_a, big_b, big_c, big_e = 1 / (2 * gv), b / (a - 1) / (2 * gv), 0.5, 0.5 * eta
        r, dq = mom.q0 + 2 * mom.w * u + mom.p * u * u + 1, 2 * mom.w + 2 * mom.p * u
        curv = 2 * big_a * mom.s**2 + 2 * big_b * mom.p + 2 * big_e - big_c * (2 * mom.p / r - dq**2 / r**2)
        return info.efe, V[0, 0], pi.efe[0], pi.u_var[0], curv

    return jax.jit(jax.vmap(run))


@pytest.mark.parametrize("optimizer,method,constraint,n_states", [
    ("newton", "adam", "project", 3000),
    pytest.param("optax", "adam", "project", 500, marks=SLOW),
    # open: with the barrier, adam misses the exact minimum by 1.5e-5 (relative) on 1 of these 500 states.
    # Diagnosed 2026-12-17 (state 347): not another basin. The plan stops at u = 0.92129, 1.0e-3 short of
    # the exact minimiser 0.92230 in the same basin, where J'' is about 30, and the minimum is interior
    # (the snap to a limit does not apply). It is adam's step budget, not the barrier's schedule: with
    # 1600 steps it reaches 7.5e-11; starting the barrier at 1e-4 instead of 1e-2 still leaves 1.4e-5;
    # learning_rate 0.2 instead of 0.05 leaves 1.8e-5. Other schedules (2026-12-18, all 500 states) did
    # worse: the rate held for the first half, then decayed: 5.3e-5; a cosine decay to 1e-4: 1.4e-4; the
    # barrier driven to its final weight over the first half: 3.5e-5.
    pytest.param("optax", "adam", "barrier", 500, marks=[SLOW, pytest.mark.xfail(
        strict=True, reason="adam with the log barrier: 1.5e-5 relative excess on 1 of 500 states, a "
                            "convergence shortfall in the right basin (open)")]),
])
def test_one_step_plans_reach_the_exact_minimum(rng, optimizer, method, constraint, n_states):
    """H = 1: the iterative optimisers reach the exact one-step minimiser's J within 1e-8 relative."""
    steps = 10 if optimizer == "newton" else 400
    spec = optimise.PlanSpec(horizon=1, optimizer=optimizer, steps=steps, method=method, constraint=constraint)
    cases = [one_step_case(rng) for _ in range(n_states)]
    args = [jnp.asarray(np.stack([c[k] for c in cases])) for k in range(8)]
    j_exact, u, j_plan, u_var, curv = (np.asarray(a) for a in one_step_pair(spec)(*args))
    assert np.all((u >= -1.0) & (u <= 1.0)) and np.all(np.isfinite(u))
    excess = (j_plan - j_exact) / np.maximum(1.0, np.abs(j_exact))
    assert excess.max() <= 1e-8, (excess.max(), int(np.argmax(excess)))
    # the Laplace variance is 1 / J''
    # (negative where J is concave at the plan: a plan at a limit, pushed there by the information gain)
    ok = np.abs(curv) > 1e-6
    np.testing.assert_allclose(u_var[ok], 1.0 / curv[ok], rtol=1e-8)
    assert np.any(curv[ok] < 0) and np.any(curv[ok] > 0)
    assert ok.sum() > n_states // 2


# --------------------------------------------------------------------------- the controller against the oracle


def _chain_config(n, horizon, steps=30, actuated=(), **agent):
    base = carx_jax.ExperimentConfig(episodes=1, steps=steps)
    plant = dataclasses.replace(
        base.plant, mass=(1.0, 2.0, 0.5)[:n], damping=(0.1, 0.2, 0.1)[:n], stiffness=(1.0, 1.5, 0.8)[:n],
        init_position=(0.0,) * n, init_velocity=(0.0,) * n, actuated=actuated)
    settings = dict(goal_mean=(0.5, 1.0, 1.5)[:n], goal_var=(1.0,) * n, optimizer="newton", horizon=horizon)
    settings.update(agent)
    return dataclasses.replace(base, plant=plant, agent=dataclasses.replace(base.agent, **settings))


def _states(cfg, name, seed):
    """(state before, state after, info) of the last of ``cfg.steps`` closed-loop steps."""
    plant = plants.build(cfg.plant, jnp.float64)
    ctrl = controllers.build(cfg.condition(name).controller, cfg.settings(name), cfg.context(name))
    consts = plant.prepare(plant.params)
    noise = np.random.default_rng(seed).standard_normal((cfg.steps + 1, cfg.plant.n_masses))
    x = plant.init(plant.params)
    y = plant.observe(plant.params, x, noise[0])
    state = ctrl.init(ctrl.params, y)
    step = jax.jit(lambda s, y: ctrl.step(ctrl.params, s, y))
    move = jax.jit(lambda x, u: plant.step(consts, x, u, None))
    for k in range(cfg.steps):
        before = state
        state, u, info = step(state, y)
        x = move(x, u)
        y = plant.observe(plant.params, x, noise[k + 1])
    return before, state, info, np.asarray(ctrl.params.features)


def _oracle_inputs(cfg, name, before, after, features):
    settings = cfg.settings(name)
    n = cfg.plant.n_masses
    mean, chol = np.asarray(after.beliefs.mean), np.asarray(after.beliefs.chol)
    mus = [mean[i, features[i]] for i in range(n)]
    lams = [(chol[i] @ chol[i].T)[np.ix_(features[i], features[i])] for i in range(n)]
    actuated = cfg.plant.actuated
    active = [True] * n if not actuated else list(actuated)
    layout = dict(
        y_lags=np.asarray(after.mem.yhist).T, u_lags=np.asarray(before.mem.uhist).T, coupled=settings.topology != "none",
        coupling=settings.topology, memory_y=settings.memory_y, memory_u=settings.memory_u,
        memory_other_y=settings.memory_other_y, memory_other_u=settings.memory_other_u, active=active)
    beliefs = dict(mus=mus, lams=lams, alphas=np.asarray(after.beliefs.alpha), betas=np.asarray(after.beliefs.beta))
    goals = dict(goal_mean=settings.goal_mean, goal_var=settings.goal_var, eta=settings.eta,
                 form=settings.efe_form, terms=settings.efe_terms.names())
    return layout, beliefs, goals, active


def _condition(agent):
    return "uncoupled" if agent.get("coupled") is False else "coupled"


CASES = {
    "coupled-2": (2, 3, (), dict()),
    "uncoupled-2": (2, 3, (), dict(coupled=False)),
    "neighbours-3-other-u": (3, 2, (), dict(coupling="neighbours", memory_other_u=1)),
    "passive-2-team": (2, 3, (False, True), dict(nested=arx_efe.NestedConfig(solver="team"))),
    "gauss-seidel-3-legacy": (3, 2, (), dict(efe_form="legacy", nested=arx_efe.NestedConfig(solver="gauss_seidel"))),
}


QUICK = ("coupled-2", "passive-2-team")


@pytest.mark.parametrize("case", [c if c in QUICK else pytest.param(c, marks=SLOW) for c in CASES])
def test_controller_objective_matches_the_oracle(case):
    """The engine's J at its plan, its prediction, its plan's limits, against the rolled-forward oracle."""
    n, horizon, actuated, agent = CASES[case]
    cfg = _chain_config(n, horizon, actuated=actuated, **agent)
    name = _condition(agent)
    before, after, info, features = _states(cfg, name, seed=11)
    V = np.asarray(after.plan)
    assert V.shape == (n, horizon) and np.all(np.abs(V) <= 1.0) and np.all(np.isfinite(V))
    layout, beliefs, goals, active = _oracle_inputs(cfg, name, before, after, features)
    assert np.any(V != 0.0)
    for i in range(n):
        if not active[i]:
            assert np.all(V[i] == 0.0)
        j = horizon_efe(i, V, **beliefs, **goals, **layout)
        np.testing.assert_allclose(float(info.efe[i]), j, rtol=1e-9, atol=1e-9, err_msg=f"agent {i}")
        m, var = prediction(i, V, **beliefs, **layout)
        np.testing.assert_allclose(float(info.pred_mean[i]), m, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(float(info.pred_var[i]), var, rtol=1e-9, atol=1e-9)
        if active[i]:  # the Laplace variance: the inverse of the oracle's Hessian over the own plan, [0, 0]
            hess = _fd_hessian(lambda w: horizon_efe(i, np.vstack([V[:i], w[None], V[i + 1:]]), **beliefs, **goals,
                                                     **layout), V[i])
            np.testing.assert_allclose(float(info.u_var[i]), np.linalg.inv(hess)[0, 0], rtol=1e-5)
        else:
            assert float(info.u_var[i]) == 0.0
    assert np.all(np.isfinite(np.asarray(info.grad_norm)))


def _fd_hessian(fun, x, step=1e-4):
    """The Hessian of fun at x by central differences (errors about step^2 and eps |fun| / step^2)."""
    n = x.shape[0]
    hess = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            ei, ej = step * np.eye(n)[i], step * np.eye(n)[j]
            hess[i, j] = (fun(x + ei + ej) - fun(x + ei - ej) - fun(x - ei + ej) + fun(x - ei - ej)) / (4 * step ** 2)
    return 0.5 * (hess + hess.T)


CAUSAL_CASES = {**CASES, "shared-controls-2": (2, 3, (), dict(memory_other_u=2))}


@pytest.mark.parametrize("case", [c if c == "coupled-2" else pytest.param(c, marks=SLOW) for c in CAUSAL_CASES])
def test_the_agents_own_problems_are_causal(case, monkeypatch):
    """The controller tells the nested solver its objectives are causal (problem.causal_prefix): at
    real closed-loop states, every agent's step t is exactly free of its controls after step t,
    whatever the other agents' plans, the memories of the others' outputs and controls included."""
    n, horizon, actuated, agent = CAUSAL_CASES[case]
    cfg = _chain_config(n, horizon, steps=12, actuated=actuated, **agent)
    seen, solve = [], plan.solve

    def recording(ob, *args, **kw):
        jax.debug.callback(lambda o: seen.append(jax.tree.map(np.asarray, o)), ob)
        assert kw.get("causal") is True
        return solve(ob, *args, **kw)

    monkeypatch.setattr(plan, "solve", recording)
    _states(cfg, _condition(agent), seed=5)
    assert len(seen) == 12
    later = np.arange(horizon)[None, :] > np.arange(horizon)[:, None]
    rng = np.random.default_rng(5)
    moved = 0  # g (the mean's control coefficients) is exactly 0 until the first control is not
    for ob in seen:
        V = jnp.asarray(rng.uniform(-1, 1, (n, horizon)))
        for i in range(n):
            pb = plan._own_problem(jax.tree.map(jnp.asarray, ob), i, V, -1.0, 1.0)
            g, F = np.asarray(pb.g[0]), np.asarray(pb.F[0]).transpose(0, 2, 1)
            moved += bool(np.any(g != 0.0))
            assert np.all(g[later] == 0.0) and np.all(F[later] == 0.0)
            if not actuated or actuated[i]:  # and v_t enters step t (a passive agent has no control slot)
                assert np.all(np.any(F[np.arange(horizon), np.arange(horizon)] != 0.0, axis=-1))
    assert moved >= 6 * (sum(actuated) if actuated else n)


def _scipy_best(fun, n_vars, rng, starts=40):
    best = np.inf
    for s in range(starts):
        x0 = rng.uniform(-1, 1, n_vars) if s else np.zeros(n_vars)
        r = optimize.minimize(fun, x0, method="L-BFGS-B", bounds=[(-1, 1)] * n_vars,
                              options=dict(ftol=1e-15, gtol=1e-12, maxiter=2000))
        best = min(best, float(r.fun))
    return best


@pytest.mark.parametrize("case,seed", [pytest.param("uncoupled-2", 21, marks=SLOW),
                                       pytest.param("uncoupled-2", 22, marks=SLOW), ("passive-2-team", 23)])
def test_plans_reach_the_best_of_a_scipy_multistart(case, seed):
    """H > 1: each uncoupled agent's plan (or the team's plan) is as good as L-BFGS-B from 40 starts."""
    n, horizon, actuated, agent = CASES[case]
    cfg = _chain_config(n, horizon, actuated=actuated, steps=20 + seed % 7, **agent)
    name = _condition(agent)
    before, after, info, features = _states(cfg, name, seed=seed)
    V = np.asarray(after.plan)
    layout, beliefs, goals, active = _oracle_inputs(cfg, name, before, after, features)
    rng = np.random.default_rng(seed)
    if agent.get("nested") is not None and agent["nested"].solver == "team":
        acting = [i for i in range(n) if active[i]]

        def total(w):
            W = np.zeros((n, horizon))
            W[acting] = w.reshape(len(acting), horizon)
            return sum(horizon_efe(i, W, **beliefs, **goals, **layout) for i in range(n))

        ours = total(V[acting].reshape(-1))
        best = _scipy_best(total, len(acting) * horizon, rng)
        assert ours <= best + 1e-6 * max(1.0, abs(best)), (ours, best)
    else:
        for i in range(n):
            def own(w, i=i):
                W = V.copy()
                W[i] = w
                return horizon_efe(i, W, **beliefs, **goals, **layout)

            ours = own(V[i])
            best = _scipy_best(own, horizon, rng)
            assert ours <= best + 1e-6 * max(1.0, abs(best)), (i, ours, best)


# --------------------------------------------------------------------------- the nested solvers


def test_gauss_seidel_reaches_a_one_way_fixed_point_in_one_iteration(rng):
    """Agent 1 watches agent 0, agent 0 ignores agent 1 (its coefficients on agent 1's slots are 0,
    and agent 1's controls do not move its predictions): Gauss-Seidel is at the fixed point after
    one sweep, Jacobi after two."""
    n, h, d = 2, 3, 4
    p = n * h
    ob = plan.Objective(
        d=jnp.asarray(rng.standard_normal((n, h))), g=jnp.asarray(rng.standard_normal((n, h, p))),
        f=jnp.asarray(rng.standard_normal((n, h, d))), F=jnp.asarray(rng.standard_normal((n, h, d, p))),
        a=jnp.asarray([0.5, 0.7]), b=jnp.asarray([0.1, 0.2]), c=jnp.asarray([0.5, 0.5]), eta=jnp.asarray([1e-3, 1e-3]))
    ob = ob._replace(g=ob.g.at[0, :, h:].set(0.0), F=ob.F.at[0, :, :, h:].set(0.0))  # J_0 ignores v_1
    warm = jnp.asarray(rng.uniform(-1, 1, (n, h)))
    active = np.array([True, True])
    solve = lambda solver, iters: plan.solve(  # noqa: E731
        ob, warm, optimise.PlanSpec(horizon=h, solver=solver, iters=iters), active, (-1.0, 1.0), coupled=True)
    gs1, _ = solve("gauss_seidel", 1)
    gs2, info2 = solve("gauss_seidel", 2)
    np.testing.assert_allclose(np.asarray(gs2), np.asarray(gs1), atol=1e-7)
    assert float(np.max(np.asarray(info2.nested_residual))) <= 1e-7
    jac1, info_j1 = solve("jacobi", 1)
    jac2, _ = solve("jacobi", 2)
    np.testing.assert_allclose(np.asarray(jac1[0]), np.asarray(gs1[0]), atol=1e-7)  # agent 0: one response
    np.testing.assert_allclose(np.asarray(jac2), np.asarray(gs1), atol=1e-7)
    # and the team's summed J is no larger than the fixed point's
    team, _ = solve("team", 1)

    def summed(V):
        return sum(float(problem.value(plan._own_problem(ob, i, V, -1.0, 1.0), V[i])) for i in range(n))

    assert summed(team) <= summed(gs1) + 1e-9 * max(1.0, abs(summed(gs1)))


def _coupled_objective(rng, n=2, h=3, d=4):
    p = n * h
    return plan.Objective(
        d=jnp.asarray(rng.standard_normal((n, h))), g=jnp.asarray(rng.standard_normal((n, h, p))),
        f=jnp.asarray(rng.standard_normal((n, h, d))), F=jnp.asarray(rng.standard_normal((n, h, d, p))),
        a=jnp.asarray(rng.uniform(0.3, 1.0, n)), b=jnp.asarray(rng.uniform(0.05, 0.3, n)), c=0.5 * jnp.ones(n),
        eta=1e-3 * jnp.ones(n))


def test_the_later_nested_iterations_run_their_own_settings_from_the_first_ones_plans(rng):
    """``agent.nested.restarts``/``steps`` (issue 10's speed, opt-in): the first nested iteration runs
    ``agent.opt``'s starts and steps, the later ones theirs, starting from the plans the first reached.
    Three iterations so set are one iteration of the full planner followed by two of the later
    settings, and with one start each later best response starts at its previous plan, where Newton
    never rises: no agent's J (the others' plans held) is above its J at the plan it started from."""
    n, h = 2, 3
    active, box = np.array([True, True]), (-1.0, 1.0)
    full = optimise.PlanSpec(horizon=h, iters=3)
    fast = full._replace(later=(1, 4))
    later = fast.after_first()
    assert later == full._replace(restarts=1, steps=4) and full.after_first() is None
    batch = 6  # random coupled problems, solved together (one compilation per setting)
    ob = jax.tree.map(lambda *x: jnp.stack(x), *[_coupled_objective(rng, n, h) for _ in range(batch)])
    warm = jnp.asarray(rng.uniform(-1, 1, (batch, n, h)))
    runs = {}

    def run(ob, warm, spec, coupled=True):
        if (spec, coupled) not in runs:
            runs[spec, coupled] = jax.jit(jax.vmap(lambda o, w: plan.solve(o, w, spec, active, box, coupled=coupled)))
        return runs[spec, coupled](ob, warm)

    got, info = run(ob, warm, fast)
    first, _ = run(ob, warm, full._replace(iters=1))
    second, _ = run(ob, first, later._replace(iters=1))
    then, info2 = run(ob, first, later._replace(iters=2))
    np.testing.assert_allclose(np.asarray(got), np.asarray(then), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(info.nested_residual), np.asarray(info2.nested_residual), atol=1e-12)
    assert np.max(np.abs(np.asarray(got) - np.asarray(first))) > 1e-6  # the later iterations do move the plans
    for k in range(batch):
        one = jax.tree.map(lambda x: x[k], ob)
        for i in range(n):  # the Jacobi best response from the first iteration's plans
            pb = plan._own_problem(one, i, first[k], *box)
            assert float(problem.value(pb, second[k, i])) <= float(problem.value(pb, first[k, i])) + 1e-12
    assert np.all(np.abs(np.asarray(got)) <= 1.0) and np.all(np.isfinite(np.asarray(got)))
    # separate agents get one best response, with agent.opt's settings: the later ones change nothing
    alone = [run(ob, warm, spec, coupled=False)[0] for spec in (full, fast)]
    assert np.array_equal(np.asarray(alone[0]), np.asarray(alone[1]))


def test_uncoupled_agents_need_no_nested_iteration(rng):
    n, h, d = 2, 2, 3
    p = n * h
    g = jnp.asarray(rng.standard_normal((n, h, p))).at[0, :, h:].set(0.0).at[1, :, :h].set(0.0)
    F = jnp.asarray(rng.standard_normal((n, h, d, p))).at[0, :, :, h:].set(0.0).at[1, :, :, :h].set(0.0)
    ob = plan.Objective(d=jnp.asarray(rng.standard_normal((n, h))), g=g, f=jnp.asarray(rng.standard_normal((n, h, d))),
                        F=F, a=jnp.ones(n), b=0.1 * jnp.ones(n), c=0.5 * jnp.ones(n), eta=1e-3 * jnp.ones(n))
    warm = jnp.zeros((n, h))
    spec = optimise.PlanSpec(horizon=h, iters=5)
    once, info = plan.solve(ob, warm, spec, np.array([True, True]), (-1.0, 1.0), coupled=False)
    many, _ = plan.solve(ob, warm, spec, np.array([True, True]), (-1.0, 1.0), coupled=True)
    np.testing.assert_allclose(np.asarray(once), np.asarray(many), atol=1e-9)
    assert np.all(np.asarray(info.nested_residual) == np.max(np.abs(np.asarray(once) - 0.0), axis=1))


# --------------------------------------------------------------------------- ties, limits, bad input


def test_symmetric_state_plans_the_negative_side_with_exact_zeros():
    """While every past control is 0, J(-V) = J(V): the first move is negative, as the one-step agents'."""
    cfg = _chain_config(2, 3, steps=8)
    traj = carx_jax.simulate(dataclasses.replace(cfg, episodes=4))
    u = np.asarray(traj.u)
    for e in range(u.shape[0]):
        for i in range(u.shape[2]):
            nz = np.flatnonzero(u[e, :, i] != 0.0)
            assert nz.size and np.all(u[e, : nz[0], i] == 0.0)
            assert u[e, nz[0], i] < 0


def test_the_planner_keeps_the_exact_zeros_of_the_symmetric_phase():
    """The paper's experiment, H = 5: until an agent's first move every control is exactly 0, and that
    move is a real one (negative, not a leftover of a few 1e-9 whose sign would pick the direction of
    exploration by round-off: the planner once returned such leftovers in 2 of 8 episodes)."""
    cfg = carx_jax.load_config(["agent.optimizer=newton", "agent.horizon=5", "episodes=8",
                                "output.figures=false", "mc.keep_trajectories=8"])
    for name, r in carx_jax.montecarlo.run(cfg).items():
        u = np.asarray(r.kept["u"])
        for e in range(u.shape[0]):
            for i in range(u.shape[2]):
                nz = np.flatnonzero(u[e, :, i] != 0.0)
                assert nz.size, (name, e, i)
                assert u[e, nz[0], i] < -1e-3, (name, e, i, u[e, nz[0], i])


def test_the_symmetry_check_reads_the_problem_exactly(rng):
    """problem.symmetric: true for g = 0 and F'f = 0 (disjoint supports) in a centred box, false as soon as
    one cross term, one residual slope or the box breaks it; and on such problems the zero plan is
    returned whenever no plan beats it by more than round-off."""
    for _ in range(20):
        pb = random_problem(rng, k=1, h=3, d=4, p=3)
        f = pb.f.at[..., 2:].set(0.0)  # f on slots 0, 1; F on slots 2, 3: F'f = 0 exactly
        F = pb.F.at[..., :2, :].set(0.0)
        sym = pb._replace(g=jnp.zeros_like(pb.g), f=f, F=F, e=pb.e[:3], lo=-jnp.ones(3), hi=jnp.ones(3))
        assert bool(problem.symmetric(sym))
        assert not bool(problem.symmetric(sym._replace(g=sym.g.at[0, 1, 2].set(1e-300))))
        assert not bool(problem.symmetric(sym._replace(F=sym.F.at[0, 0, 1, 0].set(1e-300))))
        assert not bool(problem.symmetric(sym._replace(lo=sym.lo.at[0].set(-0.5))))
        assert bool(problem.symmetric(sym._replace(g=sym.g.at[0, 1, 2].set(1.0), d=sym.d.at[0, 1].set(0.0))))
        v = np.asarray(optimise.minimise(sym, jnp.zeros(3), optimise.PlanSpec(horizon=3)))
        j_v, j_0 = float(problem.value(sym, jnp.asarray(v))), float(problem.value(sym, jnp.zeros(3)))
        assert np.all(v == 0.0) or j_v < j_0 - 1e-12 * (1 + abs(j_v)), (v, j_v, j_0)
        assert v[0] <= 0.0


@pytest.mark.parametrize("override,field", [
    ("agent.horizon=0", "agent.horizon"),
    ("agent.horizon=3", "agent.optimizer"),  # the default (stationary) plans one step only
    ("agent.optimizer=newtonn", "agent.optimizer"),
    ("agent.nested.solver=jacobian", "agent.nested.solver"),
    ("agent.nested.iters=0", "agent.nested.iters"),
    ("agent.opt.steps=0", "agent.opt.steps"),
    ("agent.opt.learning_rate=0", "agent.opt.learning_rate"),
    ("agent.opt.learning_rate=-0.1", "agent.opt.learning_rate"),
    ("agent.opt.method=rmsprop", "agent.opt.method"),
    ("agent.opt.constraint=penalty", "agent.opt.constraint"),
    ("agent.opt.restarts=7", "agent.opt.restarts"),
    ("agent.opt.barrier=[1e-10,1e-2]", "agent.opt.barrier"),
])
def test_bad_planning_settings_name_the_field(override, field):
    with pytest.raises(checks.ConfigError) as err:
        carx_jax.load_config([override])
    assert field in str(err.value)


def test_a_planning_run_records_the_planner_diagnostics():
    cfg = carx_jax.load_config(["agent.optimizer=newton", "agent.horizon=2", "episodes=6", "steps=15",
                                "output.figures=false", "mc.keep_trajectories=6"])
    res = carx_jax.montecarlo.run(cfg)
    for name, r in res.items():
        traj = r.kept
        for field in ("u_var", "grad_norm", "nested_residual"):
            assert np.asarray(traj[field]).shape == (6, 15, 2), (name, field)
        assert np.all(np.isfinite(np.asarray(traj["grad_norm"])))
        assert np.all(np.asarray(traj["nested_residual"]) >= 0)
        u = np.asarray(traj["u"])
        assert np.all(np.abs(u) <= 1.0) and np.any(u != 0.0)
        assert np.all(np.asarray(r.summaries["finite"]))
    # coupled agents iterate (their residual is recorded), uncoupled ones need one response
    assert np.any(np.asarray(res["coupled"].kept["nested_residual"]) > 0)
