"""The ``lqg`` condition against an independent NumPy LQG on the engine's own noise, step for step.

The oracle here is written from the equations, not from carx_jax.controllers: the two
Riccati equations solved by iterating their difference equations to convergence (not
SciPy's solver), the set point by ``np.linalg.solve`` of the block system, and the
closed loop (plant, filter, regulator) as a plain loop over the injected noise.
The plant's own map comes from ``MSDConfig.linear_model()``.
"""

import dataclasses
import warnings

import jax
import numpy as np
import pytest

import carx_jax
from carx_jax import ConfigError, episode, load_config, montecarlo

STEP_TOL = 1e-9  # the engine's controls and predictions against the NumPy oracle, per step
CONVERGED = 1e-6  # final error on the noise-free plant
RICCATI_TOL = 1e-15  # the iteration's stop: relative change of the solution
EPISODES, STEPS = 6, 40
BASE = [f"episodes={EPISODES}", f"steps={STEPS}", f"mc.keep_trajectories={EPISODES}", "mc.chunk_size=8",
        "mc.progress=off", "output.figures=false"]


# --------------------------------------------------------------------------- the oracle


def riccati_lqr(phi, gamma, q_mat, r_mat):
    """P_{j+1} = Q + phi'P phi - phi'P gamma (R + gamma'P gamma)^-1 gamma'P phi from P_0 = Q, to convergence."""
    p = q_mat.copy()
    for _ in range(200_000):
        g = r_mat + gamma.T @ p @ gamma
        nxt = q_mat + phi.T @ p @ phi - phi.T @ p @ gamma @ np.linalg.solve(g, gamma.T @ p @ phi)
        if np.abs(nxt - p).max() <= RICCATI_TOL * np.abs(nxt).max():
            p = nxt
            break
        p = nxt
    else:
        raise AssertionError("the LQR Riccati iteration did not converge")
    return np.linalg.solve(r_mat + gamma.T @ p @ gamma, gamma.T @ p @ phi)


def riccati_filter(phi, c, w_mat, r_mat):
    """S_{j+1} = phi (S - S c'(c S c' + R)^-1 c S) phi' + W from S_0 = W (the prior covariance)."""
    s = w_mat.copy()
    for _ in range(200_000):
        innov = c @ s @ c.T + r_mat
        nxt = phi @ (s - s @ c.T @ np.linalg.solve(innov, c @ s)) @ phi.T + w_mat
        if np.abs(nxt - s).max() <= RICCATI_TOL * np.abs(nxt).max():
            s = nxt
            break
        s = nxt
    else:
        raise AssertionError("the filter Riccati iteration did not converge")
    gain = s @ c.T @ np.linalg.inv(c @ s @ c.T + r_mat)
    return gain, s


def numpy_lqg(cfg, noise, w=None, settings=None):
    """The closed loop of cfg's plant under LQG, episode by episode: u, pred_mean, pred_var, z."""
    st = settings or cfg.lqg
    plant = cfg.plant
    model = plant.linear_model()
    phi, gamma, c, x0 = model.phi, model.gamma, model.c, model.x0
    n, m = gamma.shape
    p_out = c.shape[0]
    obs = plant.obs_noise_var
    lo, hi = plant.u_min, plant.u_max
    a = np.block([[np.eye(n) - phi, -gamma], [c, np.zeros((p_out, m))]])
    sol = np.linalg.solve(a, np.r_[np.zeros(n), cfg.agent.goal_mean])
    x_ss, u_ss = sol[:n], sol[n:]
    k = riccati_lqr(phi, gamma, st.q * c.T @ c, st.r * np.eye(m))
    gain, s = riccati_filter(phi, c, st.process_var * np.eye(n), obs * np.eye(p_out))
    out = {f: np.zeros((noise.shape[0], cfg.steps, p_out)) for f in ("u", "pred_mean", "pred_var", "z")}
    for e in range(noise.shape[0]):
        x, x_pred = x0.copy(), x0.copy()
        y = c @ x + np.sqrt(obs) * noise[e, 0]
        for t in range(cfg.steps):
            out["pred_mean"][e, t] = c @ x_pred
            out["pred_var"][e, t] = np.diag(c @ s @ c.T) + obs
            x_hat = x_pred + gain @ (y - c @ x_pred)
            u = np.clip(u_ss - k @ (x_hat - x_ss), lo, hi)
            x_pred = phi @ x_hat + gamma @ u
            force = u if w is None else u + np.sqrt(plant.process_noise_var) * w[e, t]
            x = phi @ x + gamma @ force
            y = c @ x + np.sqrt(obs) * noise[e, t + 1]
            out["u"][e, t], out["z"][e, t] = u, c @ x
    return out


def engine_noise(cfg):
    ids = np.arange(cfg.episodes)
    noise = np.asarray(episode.episode_noise(cfg.seed, ids, cfg.steps, cfg.n_agents))
    n_w = cfg.signals.disturbances
    w = np.asarray(episode.episode_disturbances(cfg.seed, ids, cfg.steps, n_w)) if n_w else None
    return noise, w


# --------------------------------------------------------------------------- (a) step for step

CASES = {
    "defaults": [],
    "process_noise": ["plant.process_noise_var=1e-3"],
    "other_weights": ["lqg.q=3.0", "lqg.r=0.05", "lqg.process_var=1e-4", "agent.goal_mean=[0.5,0.8]"],
    "exact_chain3": ["plant.integrator=exact", "plant.mass=[1.0,2.0,0.5]", "plant.damping=[0.1,0.2,0.05]",
                     "plant.stiffness=[1.0,0.5,2.0]", "plant.init_position=[0.1,0.0,-0.1]",
                     "plant.init_velocity=[0.0,0.0,0.0]", "agent.goal_mean=[0.3,0.6,0.9]",
                     "agent.goal_var=[1.0,1.0,1.0]"],
}


@pytest.mark.parametrize("overrides", CASES.values(), ids=CASES.keys())
def test_lqg_is_the_numpy_lqg_on_the_engines_noise(overrides):
    cfg = load_config([*BASE, "conditions=[lqg]", *overrides])
    noise, w = engine_noise(cfg)
    got = episode.rollout_condition(cfg, "lqg", noise, w)
    want = numpy_lqg(cfg, noise, w)
    for f in ("u", "pred_mean", "pred_var", "z"):
        np.testing.assert_allclose(got[f], want[f], rtol=STEP_TOL, atol=STEP_TOL, err_msg=f)
    var = want["pred_var"]
    surprise = 0.5 * np.log(2 * np.pi * var) + 0.5 * (got["y"] - want["pred_mean"]) ** 2 / var
    np.testing.assert_allclose(got["surprise"], surprise, rtol=STEP_TOL, atol=STEP_TOL)
    u = got["u"]
    assert np.any(np.abs(u) < 1.0)
    if "lqg.r=0.05" not in overrides:  # the aggressive default weights saturate at first: the clip is exercised
        assert np.any(np.abs(u) == 1.0)
    if w is not None:  # the disturbance reached the plant: the episodes differ by more than their readings
        assert np.std(got["z"][:, -1], axis=0).min() > 1e-3


def test_montecarlo_records_the_same_numbers_and_the_surprise_summary():
    cfg = load_config([*BASE, "conditions=[coupled,lqg]"])
    res = montecarlo.run(cfg)
    noise, _ = engine_noise(cfg)
    got = episode.rollout_condition(cfg, "lqg", noise)
    for f in ("u", "y", "z", "pred_mean", "pred_var", "surprise"):
        np.testing.assert_array_equal(res["lqg"].kept[f], got[f], err_msg=f)
    np.testing.assert_allclose(res["lqg"].summaries["mean_surprise"], got["surprise"].mean(axis=1), rtol=1e-12)
    np.testing.assert_array_equal(res["lqg"].kept.y[:, 0], res["coupled"].kept.y[:, 0])  # the same first reading


def test_a_declared_info_is_what_the_step_returns():
    from carx_jax import controllers

    cfg = load_config(["conditions=[lqg]"])
    ctrl = controllers.build("lqg", cfg.settings("lqg"), cfg.context("lqg"))
    y0 = jax.ShapeDtypeStruct((2,), np.float64)
    state = jax.eval_shape(ctrl.init, ctrl.params, y0)
    _, u, info = jax.eval_shape(ctrl.step, ctrl.params, state, y0, None)
    assert info._asdict() == ctrl.info and u.shape == (2,)
    assert ctrl.summary_fields == ("surprise",)
    assert all(isinstance(leaf, np.ndarray) and leaf.dtype == np.float64 for leaf in jax.tree.leaves(ctrl.params))
    f32 = controllers.build("lqg", cfg.settings("lqg"), dataclasses.replace(cfg.context("lqg"), dtype="float32"))
    assert all(leaf.dtype == np.float32 for leaf in jax.tree.leaves(f32.params))


# --------------------------------------------------------------------------- (b) the noise-free plant

NOISE_FREE = ["plant.obs_noise_var=0", "plant.process_noise_var=0"]


@pytest.mark.parametrize("goal", ["[1.0,2.0]", "[0.5,0.3]", "[-0.4,-0.2]"])
def test_on_the_noise_free_plant_lqg_settles_on_a_reachable_goal(goal):
    """No noise and x0 known: the estimate is the state, and the LQR loop converges to x_ss (the
    closed loop's spectral radius is ~0.6 here, so 90 steps leave ~1e-18 of the start)."""
    cfg = load_config([*BASE, "steps=90", "conditions=[lqg]", f"agent.goal_mean={goal}", *NOISE_FREE])
    got = episode.rollout_condition(cfg, "lqg", np.zeros((EPISODES, cfg.steps + 1, 2)))
    err = np.abs(got["z"][:, -1] - np.asarray(cfg.agent.goal_mean))
    assert err.max() < CONVERGED, err.max()
    np.testing.assert_array_equal(got["y"], np.concatenate([np.zeros((EPISODES, 1, 2)), got["z"][:, :-1]], axis=1))
    assert np.abs(got["z"][:, 0] - np.asarray(cfg.agent.goal_mean)).max() > 1e-2  # it had somewhere to go


# --------------------------------------------------------------------------- (d) an unreachable goal


def test_an_unreachable_goal_warns_and_still_runs_clipped():
    cfg_over = [*BASE, "conditions=[lqg]", "agent.goal_mean=[100,200]"]
    with pytest.warns(carx_jax.controllers.lqg.UnreachableGoal,
                      match=r"goal \[100.0, 200.0\] is not reachable: .*u_ss\[1\] = 100 outside \[-1, 1\]"):
        cfg = load_config(cfg_over)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", carx_jax.controllers.lqg.UnreachableGoal)
        res = montecarlo.run(cfg)
    u = res["lqg"].kept.u
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.0)
    np.testing.assert_array_equal(u[:, 3:, 1], 1.0)  # pushes as hard as it may toward the goal
    assert np.all(np.isfinite(res["lqg"].summaries["final_error"]))
    assert issubclass(carx_jax.controllers.lqg.UnreachableGoal, UserWarning)


def test_a_reachable_goal_gives_no_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error", carx_jax.controllers.lqg.UnreachableGoal)
        load_config(["conditions=[lqg]"])


# --------------------------------------------------------------------------- settings


def test_the_lqg_section_reaches_the_condition_and_a_preset_overrides_it():
    cfg = load_config(["conditions=[lqg,{name:soft,controller:lqg,settings:{r:0.5}}]", "lqg.q=2"])
    assert cfg.settings("lqg") == carx_jax.config.LQGConfig(q=2.0)
    assert cfg.settings("soft") == carx_jax.config.LQGConfig(q=2.0, r=0.5)
    assert cfg.with_condition("soft").lqg == carx_jax.config.LQGConfig(q=2.0, r=0.5)
    assert carx_jax.config.to_dict(cfg)["lqg"] == {"q": 2.0, "r": 1e-3, "process_var": 1e-6}


@pytest.mark.parametrize("field, value, allowed", [("q", -1.0, "must be >= 0"), ("r", 0.0, "must be > 0"),
                                                   ("process_var", -1.0, "must be >= 0"),
                                                   ("q", float("inf"), "must be a finite number")])
def test_bad_settings_fail_naming_the_field(field, value, allowed):
    with pytest.raises(ConfigError, match=rf"^lqg\.{field} = {value!r}: {allowed}$"):
        carx_jax.config.LQGConfig(**{field: value})


def test_no_noise_at_all_is_refused_since_every_surprise_would_be_infinite():
    with pytest.raises(ConfigError, match=r"^lqg.process_var \(condition lqg\) = 0.0: must be > 0 when"):
        load_config(["conditions=[lqg]", "lqg.process_var=0", "plant.obs_noise_var=0"])
