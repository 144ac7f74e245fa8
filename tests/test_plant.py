"""Plant: closed forms for `exact`, second-order convergence of `verlet`, `legacy`'s doubled
static displacement, the composed affine step against the substep loop and the oracle."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from oracle import oracle_plant_step

import carx_jax
from carx_jax.plants import msd

TOL = 1e-12


def params(mass=(1.0, 1.0), damping=(0.1, 0.1), stiffness=(1.0, 1.0), dt=0.01, **kw):
    n = len(mass)
    cfg = carx_jax.PlantConfig(
        mass=mass, damping=damping, stiffness=stiffness, dt=dt,
        init_position=(0.0,) * n, init_velocity=(0.0,) * n, **kw,
    )
    return cfg, msd.make_params(cfg, jnp.float64)


def fixed_point(step: msd.MSDStep, u):
    """State s* with s* = Phi s* + Gamma u."""
    phi, gamma = np.asarray(step.phi), np.asarray(step.gamma)
    return np.linalg.solve(np.eye(phi.shape[0]) - phi, gamma @ u)


def K(stiffness):
    return np.asarray(msd.chain_matrix(jnp.asarray(stiffness)))


@pytest.mark.parametrize("integrator", ["exact", "verlet"])
def test_static_displacement_under_constant_control(integrator):
    _, p = params()
    u = np.array([0.0, 0.5])
    s = fixed_point(msd.discretize(p, integrator=integrator, substeps=120), u)
    np.testing.assert_allclose(s[:2], np.linalg.solve(K((1.0, 1.0)), u), rtol=TOL, atol=TOL)
    np.testing.assert_allclose(s[:2], [0.5, 1.0], atol=TOL)
    np.testing.assert_allclose(s[2:], 0.0, atol=TOL)
    # and the plant really goes there when the control is held (damped: it settles)
    step = msd.discretize(p, integrator=integrator, substeps=120)
    hold = jax.jit(lambda s0: jax.lax.fori_loop(0, 3000, lambda _, st: msd.step(step, st, jnp.asarray(u)), s0))
    np.testing.assert_allclose(np.asarray(hold(jnp.zeros(4))), s, atol=1e-9)


def test_legacy_static_displacement_is_doubled():
    """The published code's update: control counted twice in the velocity."""
    _, p = params()
    u = np.array([0.0, 0.5])
    s = fixed_point(msd.discretize(p, integrator="legacy", substeps=120), u)
    dt, c = 0.01, np.asarray(msd.chain_matrix(jnp.asarray([0.1, 0.1])))
    v_star = -dt * u / 2.0  # the extra dt^2/2 u/m position term forces a steady "velocity"
    np.testing.assert_allclose(s[2:], v_star, atol=TOL)
    np.testing.assert_allclose(s[:2], np.linalg.solve(K((1.0, 1.0)), 2 * u - c @ v_star), rtol=TOL)
    np.testing.assert_allclose(s[:2], [1.0, 2.0], atol=2 * dt * 0.5 * 0.1)  # 2 K^-1 u up to O(dt)


@pytest.mark.parametrize("t_end", [1.2, 7.3])
def test_exact_undamped_free_oscillation(t_end):
    """M = I, C = 0: z(t) = V cos(W t) V' z0 + V sin(W t)/W V' v0 with K = V W^2 V'."""
    stiff = (1.0, 2.0)
    _, p = params(damping=(0.0, 0.0), stiffness=stiff, dt=t_end)
    z0, v0 = np.array([0.3, -0.2]), np.array([0.1, 0.4])
    w2, V = np.linalg.eigh(K(stiff))
    w = np.sqrt(w2)
    z_t = V @ (np.cos(w * t_end) * (V.T @ z0) + np.sin(w * t_end) / w * (V.T @ v0))
    v_t = V @ (-w * np.sin(w * t_end) * (V.T @ z0) + np.cos(w * t_end) * (V.T @ v0))
    step = msd.discretize(p, integrator="exact", substeps=1)
    s = np.asarray(msd.step(step, jnp.asarray(np.concatenate([z0, v0])), jnp.zeros(2)))
    np.testing.assert_allclose(s, np.concatenate([z_t, v_t]), atol=1e-12)


def test_exact_single_mass_damped_closed_form():
    """m zdd = -c zd - k z: underdamped solution z(t) = e^{-zeta w t}(cos(wd t) + zeta w/wd sin(wd t))."""
    m, c, k, t = 2.0, 0.3, 1.5, 3.7
    _, p = params(mass=(m,), damping=(c,), stiffness=(k,), dt=t)
    w = np.sqrt(k / m)
    zeta = c / (2 * np.sqrt(k * m))
    wd = w * np.sqrt(1 - zeta**2)
    z = np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta * w / wd * np.sin(wd * t))
    s = msd.step(msd.discretize(p, integrator="exact", substeps=1), jnp.asarray([1.0, 0.0]), jnp.zeros(1))
    np.testing.assert_allclose(float(s[0]), z, atol=1e-13)


def test_verlet_converges_at_second_order():
    state0 = jnp.asarray([0.2, -0.1, 0.3, 0.0])
    u = jnp.asarray([0.4, -0.7])
    t_step = 1.2
    _, p_exact = params(dt=t_step)
    ref = np.asarray(msd.step(msd.discretize(p_exact, integrator="exact", substeps=1), state0, u))
    errs = []
    for n in (30, 60, 120, 240, 480):
        _, p = params(dt=t_step / n)
        s = np.asarray(msd.step(msd.discretize(p, integrator="verlet", substeps=n), state0, u))
        errs.append(np.abs(s - ref).max())
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 1.9) & (orders < 2.1)), orders


@pytest.mark.parametrize("integrator", ["verlet", "exact", "legacy"])
def test_composed_step_equals_substep_loop_and_oracle(integrator, rng):
    cfg, p = params(mass=(1.0, 2.0, 0.7), damping=(0.1, 0.3, 0.05), stiffness=(1.0, 0.5, 2.0))
    step = msd.discretize(p, integrator=integrator, substeps=120)
    loop = jax.jit(lambda s, u: msd.step_loop(p, s, u, integrator=integrator, substeps=120))
    for _ in range(5):
        s = rng.standard_normal(6)
        u = rng.uniform(-1.5, 1.5, 3)  # beyond the limits: clamped
        a = np.asarray(msd.step(step, jnp.asarray(s), jnp.asarray(u)))
        b = np.asarray(loop(jnp.asarray(s), jnp.asarray(u)))
        c = oracle_plant_step(
            s, u, mass=cfg.mass, damping=cfg.damping, stiffness=cfg.stiffness, dt=cfg.dt,
            substeps=120, u_min=cfg.u_min, u_max=cfg.u_max, integrator=integrator,
        )
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(a, c, rtol=1e-11, atol=1e-12)


def test_controls_are_clamped():
    _, p = params()
    step = msd.discretize(p, integrator="verlet", substeps=120)
    s = jnp.zeros(4)
    np.testing.assert_array_equal(
        np.asarray(msd.step(step, s, jnp.asarray([5.0, -3.0]))),
        np.asarray(msd.step(step, s, jnp.asarray([1.0, -1.0]))),
    )


def test_observation_noise_has_configured_variance():
    cfg = dataclasses.replace(carx_jax.PlantConfig(), obs_noise_var=4e-2)
    p = msd.make_params(cfg, jnp.float64)
    noise = jax.random.normal(jax.random.key(0), (200_000, 2))
    y = np.asarray(jax.vmap(lambda e: msd.observe(p, p.init_state, e))(noise))
    n = y.shape[0]
    se = 4e-2 * np.sqrt(2 / n)  # SE of a sample variance of a Gaussian
    assert np.all(np.abs(y.var(axis=0) - 4e-2) < 4.5 * se)
