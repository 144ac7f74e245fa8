"""The benchmark's plain NumPy loop (carx_jax.numpy_loop) is a real implementation of the paper's
agents: it chooses the engine's controls and scores the same surprises."""

import dataclasses

import numpy as np
import pytest

import carx_jax
from carx_jax import numpy_loop


@pytest.mark.parametrize("condition", ["coupled", "uncoupled"])
@pytest.mark.parametrize("integrator", ["verlet", "legacy"])
def test_numpy_loop_chooses_the_engines_controls(condition, integrator):
    base = carx_jax.ExperimentConfig(episodes=2, steps=30)
    cfg = dataclasses.replace(base, plant=dataclasses.replace(base.plant, integrator=integrator)).with_condition(
        condition)
    noise = np.asarray(carx_jax.episode_noise(4, [0, 1], cfg.steps, 2))
    traj = carx_jax.rollout(cfg, noise)
    for e in range(2):
        loop = numpy_loop.episode(noise[e], cfg)
        np.testing.assert_array_equal(loop["u"], np.asarray(traj.u)[e])  # the same grid points, ties included
        np.testing.assert_allclose(loop["y"], np.asarray(traj.y)[e], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(loop["surprise"], np.asarray(traj.surprise)[e], rtol=1e-8, atol=1e-10)
    assert np.any(np.asarray(traj.u) != 0)  # the episodes get past the inactive phase
