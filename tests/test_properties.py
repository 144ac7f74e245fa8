"""Property-based tests (hypothesis) of the Normal-Gamma filter, the EFE control choice and the plant.

Three groups, each over randomly drawn inputs (derandomized: the same examples on every run):

* filter (carx_jax/agent/belief.py): for random priors and data the recursive posterior keeps
  an SPD precision (its Cholesky factor lower triangular with a positive diagonal, Lambda_k >=
  Lambda_0), alpha grows by exactly 1/2 per observation, beta stays positive and never shrinks,
  and every prefix of the data gives the batch (closed-form) posterior computed here in NumPy;
* EFE (carx_jax/agent/efe.py): for random beliefs and settings, both grid searches (full,
  stationary) and both forms (paper, legacy) pick the same grid point, bitwise the documented
  grid's u_i = c + h t_i clipped to [u_min, u_max], inside the limits, the lowest-index
  minimiser of the engine's exhaustive grid and a minimiser (up to round-off) of the oracle's
  independent NumPy formula; in the exactly symmetric state the tie goes to the negative side;
* plant (carx_jax/plants/msd.py), zero input, damping >= 0: the true mechanical energy never
  increases under ``exact``; ``verlet`` conserves its shadow energy exactly when undamped and
  it decreases by exactly h v_1'C v_1 per substep otherwise; ``legacy`` (explicit Euler for
  zero input) obeys its own energy balance, which makes the energy grow when damping is small,
  so "energy never increases" is not a property of ``legacy`` (tested as such).

Tolerances are rounding-error bounds: a constant times eps times the scale that the
conditioning of the computation gives (stated at each use); the constants are 6-10x the worst
case seen over 15 000 (filter), 8 000 (EFE) and 3 000 (plant) random examples, far more than CI runs.
Two bugs these properties found are fixed; test_regression_* at the end keep them fixed.

Set CARX_PROPERTY_EXAMPLES=<factor> to run more (or fewer) examples, e.g. 20 for a deep local run.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
from conftest import belief_from
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from oracle import batch_posterior
from oracle import efe_grid as oracle_efe_grid

from carx_jax.agent import belief as ng
from carx_jax.agent import efe
from carx_jax.plants import msd

EPS = float(np.finfo(np.float64).eps)
FACTOR = float(os.environ.get("CARX_PROPERTY_EXAMPLES", "1"))


def props(max_examples: int):
    """Deterministic hypothesis settings: fixed examples (derandomize), no deadline (JAX compiles)."""
    return settings(
        max_examples=max(1, int(max_examples * FACTOR)),
        derandomize=True,
        database=None,
        deadline=None,
        print_blob=False,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


def floats(lo: float, hi: float):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def log_uniform(lo_exp: float, hi_exp: float):
    return floats(lo_exp, hi_exp).map(lambda e: 10.0**e)


def vectors(shape, lo, hi):
    return hnp.arrays(np.float64, shape, elements=floats(lo, hi))


def spd(draw, d: int, entry: float, ridge_exp: tuple[float, float]) -> np.ndarray:
    """A A' + ridge I, exactly symmetric; its condition number reaches ~1e5 at the small ridges."""
    a = draw(vectors((d, d), -entry, entry))
    lam = a @ a.T + draw(log_uniform(*ridge_exp)) * np.eye(d)
    return 0.5 * (lam + lam.T)


# ---------------------------------------------------------------------------
# The filter
# ---------------------------------------------------------------------------

N_MAX = 50  # sequences are padded to this length: one compiled scan per dimension


@st.composite
def filter_cases(draw):
    d = draw(st.integers(1, 6))
    n = draw(st.integers(1, N_MAX))
    mu0 = draw(vectors(d, -10, 10))
    lam0 = spd(draw, d, 3.0, (-3, 1))
    alpha0 = draw(floats(1e-3, 1e3))
    beta0 = draw(log_uniform(-6, 3))
    x = draw(vectors((n, d), -10, 10))
    if draw(st.booleans()):
        # data from a linear model with little noise: the batch beta then cancels heavily
        theta = draw(vectors(d, -3, 3))
        y = x @ theta + draw(log_uniform(-8, 0)) * draw(vectors(n, -1, 1))
    else:
        y = draw(vectors(n, -10, 10))
    return mu0, lam0, alpha0, beta0, x, y


@functools.lru_cache(maxsize=None)
def filter_scan(d: int):
    """jit(prior, padded data -> every intermediate posterior and its precision), per dimension."""

    def run(mu0, lam0, alpha0, beta0, x, y):
        def body(b, xy):
            b = ng.update(b, *xy)
            return b, (b, ng.precision(b))

        return jax.lax.scan(body, belief_from(mu0, lam0, alpha0, beta0), (x, y))[1]

    return jax.jit(run)


def filter_errors(case):
    """Per prefix k: (name, error, scale) of every quantity compared with a rounding bound."""
    mu0, lam0, alpha0, beta0, x, y = case
    n, d = x.shape
    pad = N_MAX - n
    hist, prec = filter_scan(d)(
        mu0, lam0, alpha0, beta0, np.pad(x, ((0, pad), (0, 0))), np.pad(y, (0, pad))
    )
    chol, mean = np.asarray(hist.chol), np.asarray(hist.mean)
    alpha, beta, prec = np.asarray(hist.alpha), np.asarray(hist.beta), np.asarray(prec)
    lam0_min = np.linalg.eigvalsh(lam0)[0]
    out = []
    a_prev, b_prev = alpha0, beta0
    mu_max = np.linalg.norm(mu0)
    for k in range(1, n + 1):
        L, P = chol[k - 1], prec[k - 1]
        # the representation: a lower Cholesky factor with a positive diagonal, so Lambda = L L' is SPD
        assert np.all(np.isfinite(L))
        assert np.all(np.triu(L, 1) == 0.0), k
        assert np.all(np.diag(L) > 0.0), k
        # the module's Lambda = L L': exactly symmetric (XLA's product alone was 1 ulp off, inside jit)
        assert np.array_equal(P, P.T), k
        assert np.all(np.linalg.eigvalsh(P) > 0.0), k
        # alpha: + 1/2 per observation, exactly (the same float addition); beta > 0 and never shrinks
        assert alpha[k - 1] == np.float64(a_prev) + 0.5, k
        assert beta[k - 1] >= b_prev > 0.0, k
        a_prev, b_prev = alpha[k - 1], beta[k - 1]

        xk, yk = x[:k], y[:k]
        mu_b, lam_b, alpha_b, beta_b = batch_posterior(xk, yk, mu0, lam0, alpha0, beta0)
        assert abs(alpha[k - 1] - alpha_b) <= k * EPS * alpha_b  # k roundings of alpha + 1/2
        norm_lam = np.linalg.norm(lam_b, 2)
        # Lambda: k rank-one updates, each exact up to a few roundings relative to |Lambda_k|
        lam_scale = k * EPS * norm_lam
        out.append(("Lambda", np.abs(P - lam_b).max(), lam_scale))
        # Lambda_k >= Lambda_0 (Loewner order): lambda_min(Lambda_k - Lambda_0) >= 0 up to the same rounding
        out.append(("Lambda-Lambda0", max(0.0, -np.linalg.eigvalsh(P - lam0)[0]), lam_scale))
        assert np.linalg.eigvalsh(P)[0] >= lam0_min - 100 * lam_scale
        # mu solves Lambda_k mu = b_k: a perturbation of the system of relative size eps moves the
        # batch solution by |Lambda_k^-1| (|Lambda_k| |mu| + |b|) eps, i.e. by ~kappa(Lambda_k) eps |mu|.
        # The filter updates mu_j = mu_j-1 + correction: each step rounds at eps |mu_j-1|, which can be
        # far larger than |mu_k| (a confident prior mean corrected by the data: cancellation), and
        # the Lambda-norm of an error does not grow in later updates, so that error reaches mu_k
        # amplified by at most sqrt(kappa(Lambda_k)).
        mu_max = max(mu_max, np.linalg.norm(mu_b))
        b_abs = np.abs(lam0) @ np.abs(mu0) + np.abs(xk).T @ np.abs(yk)
        inv_norm = np.linalg.norm(np.linalg.inv(lam_b), 2)
        mu_scale = k * EPS * (
            inv_norm * (norm_lam * np.linalg.norm(mu_b) + np.linalg.norm(b_abs))
            + np.sqrt(inv_norm * norm_lam) * mu_max
        )
        out.append(("mu", np.linalg.norm(mean[k - 1] - mu_b), mu_scale))
        # beta: the batch formula subtracts mu'Lambda mu from y'y + mu0'Lambda0 mu0; its rounding is
        # eps times the size of those terms (and |mu|(|Lambda||mu| + |b|) from the error in mu)
        beta_scale = k * EPS * (
            beta0 + yk @ yk + mu0 @ lam0 @ mu0
            + np.linalg.norm(mu_b) * (norm_lam * np.linalg.norm(mu_b) + np.linalg.norm(b_abs))
        )
        out.append(("beta", abs(beta[k - 1] - beta_b), beta_scale))
    return out


FILTER_C = {"Lambda": 32.0, "Lambda-Lambda0": 32.0, "mu": 32.0, "beta": 32.0}  # worst seen: 4.3, 2.7, 1.9, 5.0


@props(200)
@given(filter_cases())
def test_filter_posterior_properties(case):
    for name, err, scale in filter_errors(case):
        assert err <= FILTER_C[name] * scale, (name, err, scale)


# ---------------------------------------------------------------------------
# The EFE control choice
# ---------------------------------------------------------------------------

EFE_D, EFE_J = 6, 4  # the coupled two-agent regressor: own y (2), other y (2), u (2); u_k in slot 4
EFE_LIMITS = [  # (u_min, u_max) are static settings of the agent: a few pairs, one compilation each
    (-1.0, 1.0),
    (-0.05, 0.05),
    (-2.5, 7.5),
    (-0.9484828356860961, 9.051517164313903),  # c - h rounds below u_min unless clipped (found by hypothesis)
    (0.2, 0.7),
]
EFE_STATIC = [  # (n_grid, terms): one compiled function each (and per form and limits)
    (999, efe.TERMS),
    (10, efe.TERMS),  # even: no midpoint
    (2, efe.TERMS),
    (101, ("variance", "info_gain", "control_prior")),
]


@st.composite
def efe_cases(draw):
    d, j = EFE_D, EFE_J
    mu = draw(vectors(d, -3, 3))
    lam = spd(draw, d, 2.0, (-3, 1))
    x0 = draw(vectors(d, -3, 3))
    x0[j] = 0.0
    tie_state = draw(st.booleans())
    if tie_state:  # every past control 0: the control block decoupled, its mean and regressor 0
        lam[j:, :j] = lam[:j, j:] = 0.0
        mu[j:] = 0.0
        x0[j:] = 0.0
    limits = draw(st.sampled_from(EFE_LIMITS))
    return dict(
        mu=mu, lam=lam, x0=x0, tie_state=tie_state, limits=limits,
        alpha=draw(floats(1.01, 100.0)), beta=draw(log_uniform(-4, 1)),
        goal_mean=draw(floats(-3, 3)), goal_var=draw(log_uniform(-2, 1)),
        eta=draw(st.one_of(st.just(0.0), log_uniform(-5, 0))),
        static=draw(st.sampled_from(EFE_STATIC)),
    )


@functools.lru_cache(maxsize=None)
def efe_choose(n_grid: int, form: str, terms: tuple[str, ...], limits: tuple[float, float]):
    """jit(belief, x0, params -> the full and the stationary choice, the engine's J on the grid)."""

    def run(b, x0, p):
        kw = dict(n_grid=n_grid, form=form, terms=terms)
        return (
            efe.act(b, x0, EFE_J, limits, p, search="full", **kw),
            efe.act(b, x0, EFE_J, limits, p, search="stationary", **kw),
            efe.efe_grid(b, x0, EFE_J, limits, p, **kw),
        )

    return jax.jit(run)


def documented_grid(u_min: float, u_max: float, n: int) -> np.ndarray:
    """u_i = c + h t_i clipped to [u_min, u_max] (efe.grid_table's contract) in NumPy."""
    return np.clip(0.5 * (u_max + u_min) + 0.5 * (u_max - u_min) * efe.grid_unit(n), u_min, u_max)


def oracle_tolerance(c, grid, j_oracle, form, terms):
    """A bound on |J_engine - J_oracle| over the grid, from the conditioning of each term.

    m(u) = mu'x(u) is a d-term sum: its rounding is d eps sum_k |mu_k x_k|; q(u) = x'Lambda^-1 x
    has relative error ~ eps kappa(Lambda) (the oracle inverts Lambda, the engine substitutes with
    its Cholesky factor), i.e. eps kappa(Lambda) |Lambda^-1| |x|^2; each term adds eps times its
    size; and the engine may evaluate J at c + h t rounded with or without a fused multiply-add,
    a shift of the point by ~eps (|c| + |h|), which moves J by |J'| times that.
    """
    s = 1.0 if form == "paper" else 2.0
    a = s / (2 * c["goal_var"]) if "goal" in terms else 0.0
    b = s * c["beta"] / (c["alpha"] - 1) / (2 * c["goal_var"]) if "variance" in terms else 0.0
    ci = s / 2 if "info_gain" in terms else 0.0
    e = c["eta"] / 2 if "control_prior" in terms else 0.0
    x = np.repeat(c["x0"][None, :], len(grid), axis=0)
    x[:, EFE_J] = grid
    inv = np.linalg.inv(c["lam"])
    m = x @ c["mu"]
    dm = EFE_D * EPS * (np.abs(x) @ np.abs(c["mu"]))
    q = np.einsum("id,de,ie->i", x, inv, x)
    dq = EPS * np.linalg.cond(c["lam"]) * np.linalg.norm(inv, 2) * np.sum(x * x, axis=1)
    lo, hi = c["limits"]
    slope = np.abs(np.gradient(j_oracle, grid)) if len(grid) > 2 else np.abs(np.diff(j_oracle) / np.diff(grid))
    err = (
        a * (2 * np.abs(m - c["goal_mean"]) * dm + EPS * (m - c["goal_mean"]) ** 2)
        + (b + ci) * dq
        + EPS * (b * (q + 1) + ci * np.abs(np.log1p(q)) + e * grid**2)
        + slope * EPS * (abs(lo + hi) + abs(hi - lo))
    )
    return err.max()


EFE_C = 16.0


def efe_check(form, c):
    """Assert the exact properties of one choice; return (oracle gap of the choice, its rounding
    bound, how many grid points lie within that bound of the oracle's minimum)."""
    n_grid, terms = c["static"]
    b = belief_from(jnp.asarray(c["mu"]), jnp.asarray(c["lam"]), jnp.asarray(c["alpha"]), jnp.asarray(c["beta"]))
    p = efe.EFEParams(
        goal_mean=jnp.asarray(c["goal_mean"]), goal_var=jnp.asarray(c["goal_var"]), eta=jnp.asarray(c["eta"])
    )
    (u_full, i_full), (u_stat, i_stat), values = efe_choose(n_grid, form, terms, c["limits"])(b, jnp.asarray(c["x0"]), p)
    u_full, u_stat, values = float(u_full), float(u_stat), np.asarray(values)
    idx = int(i_full.index)
    lo, hi = c["limits"]
    grid = documented_grid(lo, hi, n_grid)

    # the two searches agree to the bit, on a point of the grid, to the bit
    assert int(i_stat.index) == idx and u_stat == u_full
    assert u_full == grid[idx]
    assert lo <= u_full <= hi
    # the lowest-index minimiser of the engine's own exhaustive evaluation (the efe_grid values)
    assert idx == int(np.flatnonzero(values == values.min())[0])
    if c["tie_state"] and lo == -hi:
        # J exactly symmetric in u: the lowest index of a mirror pair, the non-positive control
        assert idx <= n_grid - 1 - idx and u_full <= 0.0
    # the oracle's independent formula (explicit x(u), explicit inverse) on the same points
    x = np.repeat(c["x0"][None, :], n_grid, axis=0)
    x[:, EFE_J] = grid
    j_oracle = oracle_efe_grid(
        x, grid, c["mu"], np.linalg.inv(c["lam"]), c["alpha"], c["beta"], c["goal_mean"], c["goal_var"],
        c["eta"], form, terms,
    )
    bound = oracle_tolerance(c, grid, j_oracle, form, terms)
    return j_oracle[idx] - j_oracle.min(), bound, int(np.sum(j_oracle <= j_oracle.min() + EFE_C * bound))


@pytest.mark.slow
@pytest.mark.parametrize("form", ["paper", "legacy"])
@props(200)
@given(c=efe_cases())
def test_efe_choice_is_the_grid_argmin(form, c):
    # a minimiser of the oracle's J up to the rounding of both evaluations; where only one grid
    # point is that close to the minimum (most examples), this pins the index itself
    gap, bound, _ = efe_check(form, c)
    assert gap <= EFE_C * bound, (gap, bound)


# ---------------------------------------------------------------------------
# The plant's energy
# ---------------------------------------------------------------------------

PLANT_STEPS = 20  # agent steps per trajectory
SUBSTEPS = (1, 7, 120)


@st.composite
def plant_cases(draw, damped=True):
    """Masses 0.2..5, stiffness 0.1..5, damping 0..2 (some or all exactly 0), dt 1e-3..0.1, substeps
    1, 7 or 120 (the config's 0.01 x 120 and its sweeps' 0.0025..0.1 are inside), a nonzero state.

    Gershgorin: omega_max^2 <= max 2 (k_i + k_i+1) / m_i <= 100, so dt omega_max <= 1 < 2, the
    range in which Verlet is stable and its shadow energy positive definite.
    """
    n = draw(st.integers(1, 3))
    mass = draw(vectors(n, 0.2, 5.0))
    stiffness = draw(vectors(n, 0.1, 5.0))
    if damped:
        damping = draw(vectors(n, 0.0, 2.0)) * draw(hnp.arrays(np.float64, n, elements=st.sampled_from([0.0, 1.0, 1.0])))
    else:
        damping = np.zeros(n)
    # the substep also resolves the damping: h lambda_max(M^-1 C) <= 1 (Gershgorin again), so the
    # shadow energy's w = (1 - h/2 M^-1 C) v is well conditioned
    c_rate = np.max(2 * (damping + np.append(damping[1:], 0.0)) / mass)
    dt = min(draw(log_uniform(-3, -1)), 1.0 / max(c_rate, 1e-300))
    substeps = draw(st.sampled_from(SUBSTEPS))
    state = draw(vectors(2 * n, -2.0, 2.0))
    state[draw(st.integers(0, 2 * n - 1))] = draw(st.sampled_from([-1.0, 1.0])) * draw(floats(0.1, 2.0))  # not 0
    return mass, damping, stiffness, dt, substeps, state


def msd_params(mass, damping, stiffness, dt):
    f = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
    n = len(mass)
    return msd.MSDParams(
        mass=f(mass), damping=f(damping), stiffness=f(stiffness), dt=f(dt), u_min=f(-1.0), u_max=f(1.0),
        obs_noise_std=f(0.0), init_state=jnp.zeros(2 * n),
    )


@functools.lru_cache(maxsize=None)
def plant_trajectory(n: int, integrator: str, substeps: int):
    """jit(params, s0 -> states of PLANT_STEPS agent steps with zero input, and Phi), the engine's path."""

    def run(p, s0):
        step = msd.discretize(p, integrator=integrator, substeps=substeps)
        zero = jnp.zeros((n,), s0.dtype)
        states = jax.lax.scan(lambda s, _: (msd.step(step, s, zero),) * 2, s0, None, length=PLANT_STEPS)[1]
        return jnp.concatenate([s0[None], states]), step.phi

    return jax.jit(run)


@functools.lru_cache(maxsize=None)
def plant_substep(n: int, integrator: str):
    return jax.jit(lambda p, s: msd.substep(p, s, jnp.zeros((n,), s.dtype), integrator))


def matrices(mass, damping, stiffness):
    """M, C, K as in the equation of motion M z'' = -C z' - K z + u (NumPy, from msd's chain rule)."""
    return (
        np.diag(mass),
        np.asarray(msd.chain_matrix(jnp.asarray(damping))),
        np.asarray(msd.chain_matrix(jnp.asarray(stiffness))),
    )


def energy_form(integrator, mass, damping, stiffness, dt):
    """The symmetric matrix H of the energy s'Hs that each integrator is tested with.

    exact:  the true mechanical energy 1/2 v'Mv + 1/2 z'Kz.
    verlet: the shadow energy 1/2 w'Mw + 1/2 z'(K - h^2/4 K M^-1 K) z with w = v - h/2 M^-1 C v.
            Derivation: in mass-weighted coordinates the substep is a kick v_half = v - h/2 (Kz + Cv),
            a drift z_1 = z + h v_half and a kick v_1 = v_half - h/2 (K z_1 + C v_1); undamped,
            1/2|v|^2 + 1/2 z'Kz - h^2/8 |Kz|^2 = 1/2|v_half|^2 + 1/2 z'K z_1 is symmetric in the
            two ends, hence conserved (the modified energy of the linear system); with damping the
            same identity holds for w_0 = (1 - h/2 C) v and (1 + h/2 C) v_1, so the shadow energy
            at w = (1 - h/2 C) v drops by exactly 1/2(|(1+h/2 C) v_1|^2 - |(1-h/2 C) v_1|^2)
            = h v_1'C v_1 >= 0 per substep (h = dt, the substep). Positive definite for h omega_max < 2.
    legacy: the true energy (legacy is explicit Euler for zero input; see its own test).
    """
    m, c, k = matrices(mass, damping, stiffness)
    n = len(mass)
    h = np.zeros((2 * n, 2 * n))
    if integrator == "verlet":
        w = np.eye(n) - 0.5 * dt * np.linalg.solve(m, c)
        h[:n, :n] = 0.5 * (k - dt * dt / 4 * k @ np.linalg.solve(m, k))
        h[n:, n:] = 0.5 * w.T @ m @ w
    else:
        h[:n, :n] = 0.5 * k
        h[n:, n:] = 0.5 * m
    return 0.5 * (h + h.T)


def energy(h, s):
    return np.einsum("...i,ij,...j->...", s, h, s)


def energy_increase_bound(h, phi, substeps_cost):
    """Rounding bound on E(s_k+1) - E(s_k), relative to E(s_k), for one computed agent step.

    In energy coordinates (H^1/2 s) the step is H^1/2 Phi H^-1/2, a contraction; rounding of
    relative size delta in Phi (delta ~ eps per substep composed, or per unit of |A| T for the
    matrix exponential) is amplified by the condition number of H^1/2.
    """
    ev = np.linalg.eigvalsh(h)
    return EPS * np.sqrt(ev[-1] / ev[0]) * max(1.0, np.linalg.norm(phi, 2)) * substeps_cost


PLANT_C = 32.0  # worst seen: 3.7


def plant_energy_check(integrator, case):
    """(largest relative energy increase per agent step, its rounding bound) along a trajectory."""
    mass, damping, stiffness, dt, substeps, s0 = case
    n = len(mass)
    if integrator == "exact":
        # discretize computes exact's Phi as one ZOH over dt * substeps: the same numbers with
        # (dt * substeps, 1), which keeps the compiled functions to one per number of masses
        states, phi = plant_trajectory(n, integrator, 1)(msd_params(mass, damping, stiffness, dt * substeps), s0)
    else:
        states, phi = plant_trajectory(n, integrator, substeps)(msd_params(mass, damping, stiffness, dt), s0)
    h = energy_form(integrator, mass, damping, stiffness, dt)
    e = energy(h, np.asarray(states))
    if integrator == "exact":  # expm(A T): scaling and squaring, rounding grows with |A| T
        m, c, k = matrices(mass, damping, stiffness)
        a = np.block([[np.zeros((n, n)), np.eye(n)], [-np.linalg.solve(m, k), -np.linalg.solve(m, c)]])
        cost = 1.0 + np.linalg.norm(a, 2) * dt * substeps
    else:  # Phi = G^N by repeated squaring: relative rounding ~ N eps
        cost = float(substeps)
    bound = energy_increase_bound(h, np.asarray(phi), cost)
    rel = np.diff(e) / np.maximum(e[:-1], np.finfo(np.float64).tiny)
    return rel, bound, e


@pytest.mark.slow
@pytest.mark.parametrize("integrator", ["exact", "verlet"])
@props(120)
@given(case=plant_cases())
def test_energy_never_increases(integrator, case):
    rel, bound, e = plant_energy_check(integrator, case)
    assert np.all(e >= 0.0)
    assert rel.max() <= PLANT_C * bound, (rel.max(), bound)


@pytest.mark.slow
@pytest.mark.parametrize("integrator", ["exact", "verlet"])
@props(60)
@given(case=plant_cases(damped=False))
def test_energy_is_conserved_without_damping(integrator, case):
    rel, bound, _ = plant_energy_check(integrator, case)
    assert np.abs(rel).max() <= PLANT_C * bound, (np.abs(rel).max(), bound)


def substep_tolerance(h, s0, s1):
    """Rounding of a one-substep energy balance: the state is rounded at eps |s| per entry, which moves
    s'Hs by up to eps sqrt(kappa(H)) s'Hs (energy coordinates), and the quadratic forms are sums."""
    ev = np.linalg.eigvalsh(h)
    kappa = ev[-1] / ev[0]
    return EPS * np.sqrt(kappa) * (abs(energy(h, s0)) + abs(energy(h, s1)))


SUBSTEP_C = 8.0  # worst seen: 1.0


@props(150)
@given(case=plant_cases())
def test_verlet_shadow_energy_drops_by_the_damping_work(case):
    """Per substep, exactly: T(s_1) - T(s_0) = -h v_1'C v_1 (derivation in energy_form), so T never
    increases, and is conserved when C = 0; the composed agent step inherits both."""
    mass, damping, stiffness, dt, _, s0 = case
    n = len(mass)
    s1 = np.asarray(plant_substep(n, "verlet")(msd_params(mass, damping, stiffness, dt), s0))
    h = energy_form("verlet", mass, damping, stiffness, dt)
    _, c, _ = matrices(mass, damping, stiffness)
    v1 = s1[n:]
    lhs = energy(h, s1) - energy(h, s0)
    rhs = -dt * v1 @ c @ v1
    assert rhs <= 0.0
    assert abs(lhs - rhs) <= SUBSTEP_C * substep_tolerance(h, s0, s1), (lhs, rhs)


@props(150)
@given(case=plant_cases())
def test_legacy_energy_balance(case):
    """legacy with zero input is explicit Euler, z_1 = z + h v, v_1 = v + h a(z, v):

        E(s_1) - E(s_0) = -h v'Cv + h^2/2 [(Kz + Cv)'M^-1(Kz + Cv) + v'Kv]    (exactly),

    so damping removes energy at first order and the step adds it at second order: for small
    damping the energy grows (for C = 0 by a factor of at least 1 + h^2 lambda_min(M^-1 K) per
    substep, see the next test), i.e. "energy never increases" is not a property of legacy."""
    mass, damping, stiffness, dt, _, s0 = case
    n = len(mass)
    s1 = np.asarray(plant_substep(n, "legacy")(msd_params(mass, damping, stiffness, dt), s0))
    h = energy_form("legacy", mass, damping, stiffness, dt)
    m, c, k = matrices(mass, damping, stiffness)
    z, v = s0[:n], s0[n:]
    g = k @ z + c @ v
    rhs = -dt * v @ c @ v + 0.5 * dt * dt * (g @ np.linalg.solve(m, g) + v @ k @ v)
    lhs = energy(h, s1) - energy(h, s0)
    assert abs(lhs - rhs) <= SUBSTEP_C * substep_tolerance(h, s0, s1), (lhs, rhs)


@pytest.mark.slow
@props(80)
@given(case=plant_cases(damped=False))
def test_legacy_energy_grows_without_damping(case):
    """Undamped, in mass-weighted coordinates dE = h^2/2 (|K~q|^2 + p'K~p) >= h^2 lambda_min(K~) E per
    substep (K~ = M^-1/2 K M^-1/2), so each agent step multiplies E by at least (1 + h^2 lambda_min)^N."""
    mass, _, stiffness, dt, substeps, _ = case
    rel, bound, e = plant_energy_check("legacy", case)
    k_tilde = np.asarray(msd.chain_matrix(jnp.asarray(stiffness))) / np.sqrt(np.outer(mass, mass))
    growth = (1.0 + dt * dt * np.linalg.eigvalsh(k_tilde)[0]) ** substeps - 1.0
    assert e[0] > 0.0
    assert np.all(rel >= growth - PLANT_C * bound), (rel.min(), growth, bound)
    assert growth > 100 * PLANT_C * bound  # the growth is far above rounding: a strict increase


def test_verlet_true_energy_is_not_monotone_but_its_shadow_energy_is_conserved():
    """Why verlet is tested with its shadow energy: undamped, the true energy oscillates (by ~h^2 w^2/4
    of itself) while the shadow energy stays constant to rounding."""
    mass, damping, stiffness, dt = np.array([1.0]), np.array([0.0]), np.array([4.0]), 0.05  # h w = 0.1
    p = msd_params(mass, damping, stiffness, dt)
    sub = plant_substep(1, "verlet")
    states = [np.array([1.0, 0.0])]
    for _ in range(200):  # ~3 periods
        states.append(np.asarray(sub(p, states[-1])))
    states = np.array(states)
    true_e = energy(energy_form("exact", mass, damping, stiffness, dt), states)
    shadow = energy(energy_form("verlet", mass, damping, stiffness, dt), states)
    d = np.diff(true_e) / true_e[0]
    assert d.max() > 1e-4 and d.min() < -1e-4  # up and down, far above rounding
    assert true_e.max() - true_e.min() > 0.2 * (dt * dt * 4.0 / 4) * true_e[0]
    assert np.abs(shadow - shadow[0]).max() <= 64 * EPS * shadow[0]


def test_energy_check_detects_negative_damping():
    """The energy tests' rounding bound is not vacuous: a slightly negative damping (which the config
    accepts) makes the exact and the verlet energy grow, far beyond the bound."""
    case = (np.array([1.0, 2.0]), np.array([-1e-3, -1e-3]), np.array([1.0, 0.5]), 0.01, 120, np.array([0.3, -0.2, 0.1, 0.4]))
    for integrator in ("exact", "verlet"):
        rel, bound, _ = plant_energy_check(integrator, case)
        assert rel.max() > 1e3 * PLANT_C * bound, (integrator, rel.max(), bound)


# ---------------------------------------------------------------------------
# Bugs found by the properties above, fixed (efe.grid_table): kept as regression tests
# ---------------------------------------------------------------------------


def test_regression_grid_end_inside_limits():
    # found by hypothesis: c - h with c = (u_max+u_min)/2, h = (u_max-u_min)/2 rounded to
    # -0.9484828356860966 < u_min, and act returned that control; the grid is now clipped
    lo, hi = -0.9484828356860961, 9.051517164313903
    assert 0.5 * (hi + lo) - 0.5 * (hi - lo) < lo  # the unclipped formula does round outside
    d = EFE_D
    b = belief_from(jnp.zeros(d), jnp.eye(d), jnp.asarray(2.0), jnp.asarray(1.0))
    p = efe.EFEParams(goal_mean=jnp.asarray(0.0), goal_var=jnp.asarray(1.0), eta=jnp.asarray(0.0))
    # J grows with |u| here, so the lower end (the smaller |u|) is chosen
    act = jax.jit(lambda b, x, p: efe.act(b, x, EFE_J, (lo, hi), p, n_grid=2))
    u, info = act(b, jnp.zeros(d), p)
    assert int(info.index) == 0
    assert float(u) == lo


def test_regression_chosen_control_is_bitwise_on_the_jitted_grid():
    # XLA contracted c + h t to a fused multiply-add in the vector grid but not in the scalar
    # lookup (281 of 999 points differed for (-1, 9)); both are now lookups in one host table
    lo, hi, n = -1.0, 9.0, 999  # c = 4, h = 5: h t is inexact, so FMA or not matters
    f = jax.jit(lambda i: (efe.grid_value(i, lo, hi, n), efe.control_grid(lo, hi, n)))
    for i in range(n):
        u, grid = f(jnp.asarray(i))
        assert float(u) == float(grid[i]) == documented_grid(lo, hi, n)[i], i
