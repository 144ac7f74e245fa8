"""agent.grid_search: `stationary` picks exactly the control `full` picks (ties included)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from conftest import belief_from
import pytest

import carx_jax
from carx_jax.agent import efe, roots


def random_states(rng, n, d, j, zero_u_block):
    """Random beliefs and control-time regressors; optionally the exact-tie state."""
    A = rng.standard_normal((n, d, d)) * rng.uniform(0.1, 3.0, (n, 1, 1))
    lam = A @ np.swapaxes(A, 1, 2) + rng.uniform(1e-3, 1.0, (n, 1, 1)) * np.eye(d)
    mu = rng.standard_normal((n, d)) * rng.uniform(0.01, 2.0, (n, 1))
    x0 = rng.standard_normal((n, d)) * rng.uniform(0.1, 3.0, (n, 1))
    x0[:, j] = 0.0
    if zero_u_block:
        lam[:, j:, :j] = lam[:, :j, j:] = 0.0
        mu[:, j:] = 0.0
        x0[:, j:] = 0.0
    alpha = rng.uniform(1.5, 60.0, n)
    beta = 10.0 ** rng.uniform(-4, 1, n)
    beliefs = jax.vmap(belief_from)(jnp.asarray(mu), jnp.asarray(lam), jnp.asarray(alpha), jnp.asarray(beta))
    params = efe.EFEParams(
        goal_mean=jnp.asarray(rng.uniform(-2, 3, n)),
        goal_var=jnp.asarray(10.0 ** rng.uniform(-2, 1, n)),
        eta=jnp.asarray(10.0 ** rng.uniform(-5, 0, n)),
    )
    return beliefs, jnp.asarray(x0), params


@pytest.mark.parametrize("zero_u_block", [False, True], ids=["general", "exact-tie-state"])
@pytest.mark.parametrize("form", ["paper", "legacy"])
@pytest.mark.parametrize(
    "terms,limits,n_grid",
    [
        (efe.TERMS, (-1.0, 1.0), 999),
        (efe.TERMS, (-0.3, 2.0), 1000),
        (("goal", "variance", "info_gain"), (-1.0, 1.0), 101),
        (("variance", "info_gain", "control_prior"), (-2.0, 0.5), 57),
        (("goal",), (-1.0, 1.0), 999),
    ],
    ids=["paper", "asymmetric-even", "no-prior", "no-goal", "goal-only"],
)
def test_stationary_equals_full_on_random_beliefs(rng, zero_u_block, form, terms, limits, n_grid):
    n, d, j = 4000, 6, 4
    beliefs, x0, params = random_states(rng, n, d, j, zero_u_block)
    lim = (jnp.asarray(limits[0]), jnp.asarray(limits[1]))

    def both(b, x, p):
        kw = dict(n_grid=n_grid, form=form, terms=terms)
        return efe.act(b, x, j, lim, p, search="full", **kw), efe.act(b, x, j, lim, p, search="stationary", **kw)

    (u_full, i_full), (u_stat, i_stat) = jax.jit(jax.vmap(both))(beliefs, x0, params)
    np.testing.assert_array_equal(np.asarray(i_full.index), np.asarray(i_stat.index))
    np.testing.assert_array_equal(np.asarray(u_full), np.asarray(u_stat))
    # the same formula at the same point; XLA may contract it differently on 999 vs 17 points
    np.testing.assert_allclose(np.asarray(i_full.efe), np.asarray(i_stat.efe), rtol=1e-12, atol=1e-12)
    if zero_u_block and "info_gain" in terms and "variance" in terms:
        # the symmetric state really produces ties, and the lowest index wins in both
        assert np.any(np.asarray(u_full) < 0)


def test_random_states_include_local_maxima_of_j_inside_the_range(rng):
    """With the variance term on, the stationary search skips the cubic's falling piece
    (a root there is a local maximum of J). The random states above must include such
    maxima inside the range, or the equivalence test would not exercise the skip."""
    n, d, j = 4000, 6, 4
    beliefs, x0, params = random_states(rng, n, d, j, False)

    def falling_roots(b, x, p):
        c = efe.stationary_cubic(efe.moments(b, x, j), b, p, form="paper", terms=efe.TERMS)
        r = jnp.roots(c, strip_zeros=False)
        slope = (3.0 * c[0] * r.real + 2.0 * c[1]) * r.real + c[2]
        return jnp.sum((jnp.abs(r.imag) < 1e-9) & (jnp.abs(r.real) < 1.0) & (slope < 0)), c[0]

    count, lead = jax.jit(jax.vmap(falling_roots))(beliefs, x0, params)
    assert np.all(np.asarray(lead) > 0)  # the premise of the skip
    assert np.sum(np.asarray(count) > 0) >= 50  # 224 of 4000 seen


@pytest.mark.slow
@pytest.mark.parametrize("efe_form,integrator", [("paper", "verlet"), ("legacy", "legacy")])
def test_stationary_equals_full_on_episodes(efe_form, integrator):
    base = carx_jax.ExperimentConfig(episodes=1000, steps=90)
    for cond in ("coupled", "uncoupled"):
        cfgs = [
            dataclasses.replace(
                base.with_condition(cond),
                plant=dataclasses.replace(base.plant, integrator=integrator),
                agent=dataclasses.replace(
                    base.with_condition(cond).agent, efe_form=efe_form, grid_search=search
                ),
            )
            for search in ("full", "stationary")
        ]
        full, stat = (carx_jax.simulate(c) for c in cfgs)
        for f in full._fields:
            np.testing.assert_array_equal(np.asarray(getattr(full, f)), np.asarray(getattr(stat, f)), err_msg=f)


def test_the_looped_bisection_brackets_each_root_within_half_a_cell(rng):
    """candidate_indices bisects in a fori_loop: the same brackets as the unrolled steps of
    _bisected, and after candidate_bisections(n) steps each is under half a grid cell wide,
    the premise of the +-1 cell margin."""
    n, lo, hi = 999, -1.0, 1.0
    coef = rng.standard_normal((2000, 4)) * 10.0 ** rng.uniform(-3, 3, (2000, 1))
    coef[:, 0] = np.abs(coef[:, 0])  # rising leading coefficient, as with the variance term on
    iters = roots.candidate_bisections(n)

    def both(c):
        c = tuple(c[k] for k in range(4))
        pieces = roots._monotone_pieces(c, lo, hi)[::2]
        looped = roots._bisected_in_loop(c, pieces, iters)
        unrolled = [roots._bisected(c, a, b, iters) for a, b in pieces]
        return looped, unrolled

    looped, unrolled = jax.jit(jax.vmap(both))(jnp.asarray(coef))
    cell = (hi - lo) / (n - 1)
    brackets = 0
    for (a, b, bracket), (a2, b2, bracket2, _) in zip(looped, unrolled):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(a2))
        np.testing.assert_array_equal(np.asarray(b), np.asarray(b2))
        np.testing.assert_array_equal(np.asarray(bracket), np.asarray(bracket2))
        assert np.all(np.asarray(b) - np.asarray(a) < 0.5 * cell)
        brackets += int(np.sum(bracket))
    assert brackets >= 1000  # the random cubics do have roots in the range


@pytest.mark.parametrize("rising_only", [True, False])
def test_candidate_indices_take_trailing_batch_axes_with_the_vmapped_answer(rng, rising_only):
    """Called on (4, *batch) coefficients directly, candidate_indices gives, lane by lane, the indices
    it gives under vmap (the layout carx-jax-bench --layout times), ends first, in range."""
    n, lo, hi = 999, -1.0, 1.0
    coef = rng.standard_normal((300, 4)) * 10.0 ** rng.uniform(-3, 3, (300, 1))
    coef[:40, 0] = 0.0  # a quadratic or lower: no or one critical point
    coef[40:80, :3] = 0.0  # a constant: no root at all
    if rising_only:
        coef[:, 0] = np.abs(coef[:, 0])
    cand = lambda c: roots.candidate_indices(c, lo, hi, n, rising_only)  # noqa: E731
    vmapped = np.asarray(jax.jit(jax.vmap(cand))(jnp.asarray(coef)))  # (300, k)
    trailing = np.asarray(jax.jit(cand)(jnp.asarray(coef.T.reshape(4, 20, 15))))  # (k, 20, 15)
    k = 8 if rising_only else 11
    assert vmapped.shape == (300, k) and trailing.shape == (k, 20, 15)
    np.testing.assert_array_equal(trailing.reshape(k, 300).T, vmapped)
    assert np.all(vmapped[:, 0] == 0) and np.all(vmapped[:, 1] == n - 1)
    assert vmapped.min() >= 0 and vmapped.max() <= n - 1 and len(np.unique(vmapped[:, 2:])) > 100
