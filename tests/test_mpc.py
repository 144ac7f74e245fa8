"""The ``mpc`` condition against an independent NumPy/SciPy MPC, step for step, on the engine's noise.

The oracle condenses the plan itself (stacking the predictions by a loop over the horizon),
solves each step's QP with SciPy's bounded least squares (``lsq_linear(method="bvls")``) on
the Cholesky form, and runs the filter and plant as a plain loop. Its filter and terminal
cost are lqg's (``known_model``; tested in tests/test_known_model.py and tests/test_lqg.py).
"""

import numpy as np
import pytest
from scipy.optimize import lsq_linear

import carx_jax  # noqa: F401
from carx_jax import ConfigError, episode, load_config
from carx_jax.controllers import known_model

QP_TOL = 1e-6  # the QP solver's tolerance: controls against the oracle's, per step
EPISODES, STEPS = 3, 30
BASE = [f"steps={STEPS}", "mc.progress=off", "output.figures=false"]


def oracle_plan(model, settings, p_mat, horizon):
    phi, gamma, c = (np.asarray(a, float) for a in (model.phi, model.gamma, model.c))
    n, m = gamma.shape
    q_mat, r_mat = settings.q * c.T @ c, settings.r * np.eye(m)
    # cost(v) = sum_k e_k'Q e_k + v_k'R v_k + e_N'P e_N with e_k = A_k e0 + sum_j B_kj v_j
    a = [np.linalg.matrix_power(phi, k) for k in range(horizon + 1)]
    b = np.zeros((horizon + 1, n, horizon * m))
    for k in range(1, horizon + 1):
        b[k] = phi @ b[k - 1]
        b[k][:, (k - 1) * m:k * m] += gamma
    hess = np.kron(np.eye(horizon), 2 * r_mat)
    lin = np.zeros((horizon * m, n))
    for k in range(1, horizon + 1):
        w = p_mat if k == horizon else q_mat
        hess += 2 * b[k].T @ w @ b[k]
        lin += 2 * b[k].T @ w @ a[k]
    return hess, lin


def oracle_problem(cfg, name="mpc"):
    """The oracle's set point, filter gain, condensed QP (H, F) and the box of the plan."""
    settings = cfg.settings(name)
    model, sig = cfg.plant.linear_model(), cfg.signals
    sp = known_model.set_point(model, cfg.agent.goal_mean, sig.u_min, sig.u_max)
    _, p_mat = known_model.lqr(model, settings.q, settings.r)
    gain, _ = known_model.kalman(model, settings.process_var)
    hess, lin = oracle_plan(model, settings, p_mat, settings.horizon)
    lo = np.tile(np.asarray(sig.u_min) - sp.u_ss, settings.horizon)
    hi = np.tile(np.asarray(sig.u_max) - sp.u_ss, settings.horizon)
    return model, sp, gain, hess, lin, lo, hi


def numpy_mpc(cfg, noise, name="mpc", qps=None):
    """The controls of a plain-loop MPC on ``noise``; each step's (g, plan) appended to ``qps`` if given."""
    model, sp, gain, hess, lin, lo, hi = oracle_problem(cfg, name)
    sig = cfg.signals
    chol = np.linalg.cholesky(hess)
    phi, gamma, c = model.phi, model.gamma, model.c
    m = gamma.shape[1]
    us = np.zeros((noise.shape[0], cfg.steps, m))
    for e in range(noise.shape[0]):
        x, x_pred = np.asarray(model.x0, float), np.asarray(model.x0, float)
        for t in range(cfg.steps):
            y = c @ x + np.sqrt(model.obs_noise_var) * noise[e, t]
            x_hat = x_pred + gain @ (y - c @ x_pred)
            g = lin @ (x_hat - sp.x_ss)
            r = lsq_linear(chol.T, -np.linalg.solve(chol, g), bounds=(lo, hi), method="bvls", tol=1e-15,
                           max_iter=10_000)
            if qps is not None:
                qps.append((g, r.x))
            u = np.clip(sp.u_ss + r.x[:m], sig.u_min, sig.u_max)
            us[e, t] = u
            x_pred = phi @ x_hat + gamma @ u
            x = phi @ x + gamma @ u
    return us


def test_the_paper_plants_qps_finish_within_the_default_steps_and_match_the_oracle():
    """Every QP of 40 closed-loop episodes (3 600 problems; 4 to 11 steps each were measured, the
    default runs 16): the solver's flag says it finished, and its plan is the oracle's."""
    import jax

    from carx_jax import qp
    from carx_jax.controllers.mpc import MPCConfig

    cfg = load_config(["conditions=[mpc]", "mc.progress=off", "output.figures=false"])
    settings = cfg.settings("mpc")
    assert settings.qp_iters == MPCConfig().qp_iters == 16
    _, _, _, hess, _, lo, hi = oracle_problem(cfg)
    qps = []
    numpy_mpc(cfg, np.asarray(episode.episode_noise(cfg.seed, np.arange(40), cfg.steps, cfg.n_agents)), qps=qps)
    gs, plans = (np.asarray(a) for a in zip(*qps))
    prepared = qp.prepare(hess)
    got = jax.jit(jax.vmap(lambda g: qp.solve(prepared, g, lo, hi, iters=settings.qp_iters)))(gs)
    assert gs.shape == (40 * cfg.steps, 20) and np.all(np.asarray(got.converged))
    np.testing.assert_allclose(np.asarray(got.v), plans, rtol=0, atol=QP_TOL)
    at_bound = np.isclose(plans, lo, atol=1e-12) | np.isclose(plans, hi, atol=1e-12)
    assert at_bound.sum(axis=1).max() >= 4  # the limits bind: the steps did work


def engine(cfg, name):
    noise = np.asarray(episode.episode_noise(cfg.seed, np.arange(EPISODES), cfg.steps, cfg.n_agents))
    return noise, episode.rollout_condition(cfg, name, noise)


@pytest.mark.parametrize("overrides", [[], ["mpc.horizon=3"]])
def test_mpc_is_the_numpy_mpc_on_the_engines_noise_and_its_limits_bind(overrides):
    cfg = load_config([*BASE, "conditions=[mpc]", *overrides])
    noise, got = engine(cfg, "mpc")
    want = numpy_mpc(cfg, noise)
    np.testing.assert_allclose(got["u"], want, rtol=0, atol=QP_TOL)
    lo, hi = np.asarray(cfg.signals.u_min), np.asarray(cfg.signals.u_max)
    at_limit = np.isclose(got["u"], lo, atol=1e-9) | np.isclose(got["u"], hi, atol=1e-9)
    assert at_limit[..., 0].sum() >= 1 and at_limit.sum() >= 10  # the limits were active on some steps
    assert np.all(np.isfinite(got["surprise"])) and got["pred_var"].shape == (EPISODES, STEPS, 2)


@pytest.mark.parametrize("horizon", [1, pytest.param(30, marks=pytest.mark.slow)])
def test_with_the_limits_inactive_mpc_is_lqg_at_any_horizon(horizon):
    """Wide limits: the LQR terminal cost makes the plan's first control the LQR control."""
    wide = ["plant.u_min=-1000", "plant.u_max=1000"]
    cfg = load_config([*BASE, "conditions=[lqg,mpc]", f"mpc.horizon={horizon}", *wide])
    _, lqg = engine(cfg, "lqg")
    _, mpc = engine(cfg, "mpc")
    assert np.abs(lqg["u"]).max() < 1000  # never clipped
    np.testing.assert_allclose(mpc["u"], lqg["u"], rtol=0, atol=QP_TOL)
    np.testing.assert_allclose(mpc["pred_mean"], lqg["pred_mean"], rtol=0, atol=QP_TOL)


def test_an_unreachable_goal_warns_with_lqgs_warning_and_still_runs():
    from carx_jax.controllers.lqg import UnreachableGoal

    cfg = load_config([*BASE, "conditions=[mpc]", "agent.goal_mean=[1.0,5.0]"])
    with pytest.warns(UnreachableGoal, match="not reachable"):
        _, got = engine(cfg, "mpc")
    assert np.all(np.isfinite(got["u"])) and np.all(got["u"] <= np.asarray(cfg.signals.u_max) + 1e-12)


def test_the_section_reaches_the_condition_and_bad_values_fail_in_one_line():
    cfg = load_config(["conditions=[mpc]", "mpc.horizon=20", "mpc.q=2"])
    assert cfg.settings("mpc").horizon == 20 and cfg.settings("mpc").q == 2.0
    for bad, field in [("mpc.horizon=0", "mpc.horizon"), ("mpc.r=0", "mpc.r"), ("mpc.q=-1", "mpc.q"),
                       ("mpc.process_var=-1", "mpc.process_var")]:
        with pytest.raises(ConfigError) as info:
            load_config(["conditions=[mpc]", bad])
        assert info.value.field == field and "\n" not in str(info.value)
