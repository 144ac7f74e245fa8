"""Known-model kernels: the set point, LQR and Kalman solutions satisfy their defining equations, and the
traceable filter steps equal plain NumPy (with and without jit)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from carx_jax.controllers import known_model
from carx_jax.plants import LinearModel
from carx_jax.plants.msd import MSDConfig

EQ_TOL = 1e-10  # residual of a defining equation, relative to the size of its terms
STEP_TOL = 1e-12  # a traceable kernel against the same formula in NumPy

PLANTS = {
    "paper": MSDConfig(),
    "chain3": MSDConfig(mass=(1.0, 2.0, 0.5), damping=(0.1, 0.2, 0.05), stiffness=(1.0, 0.5, 2.0),
                        init_position=(0.0,) * 3, init_velocity=(0.0,) * 3),
    "exact": MSDConfig(integrator="exact"),
    "legacy": MSDConfig(integrator="legacy"),
}


def _rel(residual, *terms):
    return np.abs(residual).max() / max(1.0, *(np.abs(t).max() for t in terms))


@pytest.mark.parametrize("plant", PLANTS.values(), ids=PLANTS.keys())
def test_the_set_point_is_a_steady_state_at_the_goal(plant):
    model = plant.linear_model()
    goal = np.linspace(0.5, 1.0, plant.n_masses)
    sp = known_model.set_point(model, goal, -10.0, 10.0)
    assert sp.reachable and sp.why == ""
    assert _rel(sp.x_ss - (model.phi @ sp.x_ss + model.gamma @ sp.u_ss), sp.x_ss) < EQ_TOL
    np.testing.assert_allclose(model.c @ sp.x_ss, goal, rtol=0, atol=EQ_TOL)


def test_the_paper_goal_is_held_by_the_static_force_of_the_springs():
    """Verlet keeps the continuous plant's equilibria: v = 0 and K z = u, so (1, 2) needs u = (0, 1)."""
    sp = known_model.set_point(MSDConfig().linear_model(), (1.0, 2.0), -1.0, 1.0)
    assert sp.reachable
    np.testing.assert_allclose(sp.x_ss, [1.0, 2.0, 0.0, 0.0], atol=1e-10)
    np.testing.assert_allclose(sp.u_ss, [0.0, 1.0], atol=1e-10)


def test_a_goal_beyond_the_limits_is_unreachable_and_says_which_input():
    sp = known_model.set_point(MSDConfig().linear_model(), (100.0, 200.0), -1.0, 1.0)
    assert not sp.reachable
    assert "u_ss[1] = 100 outside [-1, 1]" in sp.why and "u_ss[0]" not in sp.why
    np.testing.assert_allclose(sp.u_ss, [0.0, 100.0], atol=1e-8)  # still the exact steady state, unclipped


def test_a_goal_no_steady_state_meets_is_unreachable():
    """A force on mass 2 alone: the static displacement is z = K^-1 (0, f) = (f, 2 f), a line of goals."""
    model = MSDConfig().linear_model()
    one_input = model._replace(gamma=model.gamma[:, 1:])
    off_line = known_model.set_point(one_input, (1.0, 1.0), -10.0, 10.0)
    assert not off_line.reachable and "residual" in off_line.why
    assert off_line.x_ss.shape == (4,) and off_line.u_ss.shape == (1,)
    on_line = known_model.set_point(one_input, (0.5, 1.0), -10.0, 10.0)
    assert on_line.reachable, on_line.why
    np.testing.assert_allclose(on_line.u_ss, [0.5], atol=1e-10)


@pytest.mark.parametrize("plant", PLANTS.values(), ids=PLANTS.keys())
@pytest.mark.parametrize("q, r", [(1.0, 1e-3), (2.0, 1.0), (0.0, 1e-3)])
def test_lqr_solves_the_control_riccati_equation(plant, q, r):
    model = plant.linear_model()
    phi, gamma, c = model.phi, model.gamma, model.c
    k, p = known_model.lqr(model, q, r)
    assert k.shape == (plant.n_masses, 2 * plant.n_masses) and p.shape == (2 * plant.n_masses,) * 2
    q_mat, r_mat = q * c.T @ c, r * np.eye(gamma.shape[1])
    np.testing.assert_allclose(q_mat, np.diag(np.r_[np.full(plant.n_masses, q), np.zeros(plant.n_masses)]))
    g = r_mat + gamma.T @ p @ gamma
    residual = q_mat + phi.T @ p @ phi - phi.T @ p @ gamma @ np.linalg.solve(g, gamma.T @ p @ phi) - p
    assert _rel(residual, p, q_mat) < EQ_TOL
    assert _rel(g @ k - gamma.T @ p @ phi, gamma.T @ p @ phi) < EQ_TOL
    np.testing.assert_array_equal(p, p.T)
    assert np.linalg.eigvalsh(p).min() > -1e-12  # positive semi-definite
    assert np.abs(np.linalg.eigvals(phi - gamma @ k)).max() < 1.0  # the closed loop is stable


@pytest.mark.parametrize("plant", PLANTS.values(), ids=PLANTS.keys())
@pytest.mark.parametrize("process_var, obs_var", [(1e-6, 1e-5), (1e-2, 1e-5), (1e-6, 0.0)])
def test_kalman_solves_the_filter_riccati_equation(plant, process_var, obs_var):
    model = plant.linear_model()._replace(obs_noise_var=obs_var)
    phi, c = model.phi, model.c
    n, p_out = phi.shape[0], c.shape[0]
    gain, s = known_model.kalman(model, process_var)
    assert gain.shape == (n, p_out) and s.shape == (n, n)
    r_mat = obs_var * np.eye(p_out)
    innov = c @ s @ c.T + r_mat
    np.testing.assert_allclose(gain @ innov, s @ c.T, rtol=0, atol=EQ_TOL * np.abs(s).max())
    posterior = s - gain @ c @ s
    residual = phi @ posterior @ phi.T + process_var * np.eye(n) - s
    assert np.abs(residual).max() < EQ_TOL * np.abs(s).max()  # S is ~process_var: relative, not to 1
    np.testing.assert_array_equal(s, s.T)
    assert np.linalg.eigvalsh(s).min() > -1e-15
    assert np.abs(np.linalg.eigvals(phi - phi @ gain @ c)).max() < 1.0  # the prediction error decays


def test_kalman_without_process_noise_trusts_the_model():
    gain, s = known_model.kalman(MSDConfig().linear_model(), 0.0)
    np.testing.assert_array_equal(s, 0.0)
    np.testing.assert_array_equal(gain, 0.0)
    gain, s = known_model.kalman(MSDConfig(obs_noise_var=0.0).linear_model(), 0.0)  # R = 0 as well
    np.testing.assert_array_equal(gain, 0.0)


def test_kalman_without_observation_noise_reads_the_positions_exactly():
    """With R = 0 the corrected estimate's positions are the reading itself: c L = I."""
    model = MSDConfig(obs_noise_var=0.0).linear_model()
    gain, _ = known_model.kalman(model, 1e-6)
    np.testing.assert_allclose(model.c @ gain, np.eye(2), atol=1e-9)


@pytest.mark.parametrize("jit", [False, True], ids=["eager", "jit"])
def test_the_traceable_steps_are_the_numpy_formulas(jit, rng):
    model = MSDConfig().linear_model()
    gain, s = known_model.kalman(model, 1e-4)
    x, y, u = rng.normal(size=4), rng.normal(size=2), rng.normal(size=2)
    wrap = jax.jit if jit else (lambda f: f)
    np.testing.assert_allclose(wrap(known_model.correct)(x, y, gain, model.c), x + gain @ (y - model.c @ x),
                               rtol=STEP_TOL, atol=STEP_TOL)
    np.testing.assert_allclose(wrap(known_model.predict)(x, u, model.phi, model.gamma),
                               model.phi @ x + model.gamma @ u, rtol=STEP_TOL, atol=STEP_TOL)
    mean, var = wrap(known_model.prediction)(x, model.c, s, 1e-5)
    np.testing.assert_allclose(mean, model.c @ x, rtol=STEP_TOL, atol=STEP_TOL)
    np.testing.assert_allclose(var, np.diag(model.c @ s @ model.c.T) + 1e-5, rtol=STEP_TOL, atol=0)
    got = wrap(known_model.surprise)(y, mean, var)
    want = 0.5 * np.log(2 * np.pi * np.asarray(var)) + 0.5 * (y - np.asarray(mean)) ** 2 / np.asarray(var)
    np.testing.assert_allclose(got, want, rtol=STEP_TOL)


def test_the_traceable_steps_keep_float32():
    model = MSDConfig().linear_model()
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    x = known_model.predict(f32(model.x0), f32([0.0, 1.0]), f32(model.phi), f32(model.gamma))
    assert x.dtype == jnp.float32
    mean, var = known_model.prediction(x, f32(model.c), f32(np.eye(4)), jnp.float32(1e-5))
    assert mean.dtype == var.dtype == jnp.float32


def test_a_linear_model_of_any_size_is_accepted():
    """Nothing assumes the MSD chain: a random stable 3-state, 1-input, 1-output model."""
    rng = np.random.default_rng(3)
    phi = 0.5 * rng.normal(size=(3, 3)) / np.sqrt(3)
    model = LinearModel(phi=phi, gamma=rng.normal(size=(3, 1)), c=rng.normal(size=(1, 3)), x0=np.zeros(3),
                        w_gamma=np.zeros((3, 0)), obs_noise_var=1e-3)
    sp = known_model.set_point(model, (0.3,), -10, 10)
    assert sp.reachable, sp.why
    np.testing.assert_allclose(model.c @ sp.x_ss, [0.3], atol=EQ_TOL)
    k, _ = known_model.lqr(model, 1.0, 1e-2)
    gain, _ = known_model.kalman(model, 1e-3)
    assert k.shape == (1, 3) and gain.shape == (3, 1)


def test_dataclass_replace_of_the_plant_changes_the_solution():
    """The kernels read the model they are given (no cache keyed on something else)."""
    a = known_model.lqr(MSDConfig().linear_model(), 1.0, 1e-3)[0]
    b = known_model.lqr(dataclasses.replace(MSDConfig(), mass=(2.0, 1.0)).linear_model(), 1.0, 1e-3)[0]
    assert np.abs(a - b).max() > 1e-3


def test_the_steady_predictive_constants_give_the_gaussian_surprise():
    """predictive_constants once on the host + surprise_of per step = prediction + surprise, and -log N by hand."""
    rng = np.random.default_rng(11)
    c = rng.normal(size=(2, 4))
    a = rng.normal(size=(4, 4))
    s = a @ a.T
    var, log_norm, half_precision = known_model.predictive_constants(c, s, 1e-3)
    by_hand = np.array([c[i] @ s @ c[i] for i in range(2)]) + 1e-3
    np.testing.assert_allclose(var, by_hand, rtol=1e-13)
    x, y = rng.normal(size=4), rng.normal(size=2)
    mean, var_traced = known_model.prediction(jnp.asarray(x), jnp.asarray(c), jnp.asarray(s), jnp.asarray(1e-3))
    np.testing.assert_allclose(np.asarray(var_traced), var, rtol=1e-13)
    got = np.asarray(known_model.surprise_of(jnp.asarray(y), mean, jnp.asarray(log_norm), jnp.asarray(half_precision)))
    want = 0.5 * np.log(2 * np.pi * by_hand) + 0.5 * (y - c @ x) ** 2 / by_hand
    np.testing.assert_allclose(got, want, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(known_model.surprise(jnp.asarray(y), mean, jnp.asarray(var))), want,
                               rtol=1e-12)
