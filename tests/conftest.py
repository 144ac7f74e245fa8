"""Shared test setup: float64 before any array exists, and config -> oracle glue."""

import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))  # so tests can import the oracle module


def oracle_kwargs(cfg):
    """Keyword arguments of tests/oracle.py's oracle_episode for an ExperimentConfig."""
    p, a = cfg.plant, cfg.agent
    return dict(
        mass=p.mass,
        damping=p.damping,
        stiffness=p.stiffness,
        dt=p.dt,
        substeps=p.substeps,
        u_min=p.u_min,
        u_max=p.u_max,
        obs_noise_var=p.obs_noise_var,
        integrator=p.integrator,
        coupled=a.coupled,
        efe_form=a.efe_form,
        memory_y=a.memory_y,
        memory_u=a.memory_u,
        memory_other_y=a.memory_other_y,
        alpha0=a.alpha0,
        beta0=a.beta0,
        lambda0=a.lambda0,
        eta=a.eta,
        goal_mean=a.goal_mean,
        goal_var=a.goal_var,
        n_grid=a.n_grid,
        terms=a.efe_terms.names(),
    )


@pytest.fixture
def rng():
    return np.random.default_rng(20241)
