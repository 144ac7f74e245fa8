"""rollout matches the independent NumPy oracle step for step (all Trajectory fields)."""

import dataclasses

import numpy as np
import pytest
from conftest import oracle_kwargs
from oracle import oracle_episode

import carx_jax
from carx_jax import Trajectory

ATOL = 1e-9  # absolute, on every field, per step
RTOL = 1e-9
STEPS = 60  # long enough to pass the inactive phase, the first exploratory move and the approach


def _cfg(coupled, integrator, efe_form, **agent):
    base = carx_jax.ExperimentConfig(episodes=3, steps=STEPS)
    return dataclasses.replace(
        base,
        plant=dataclasses.replace(base.plant, integrator=integrator),
        agent=dataclasses.replace(base.agent, coupled=coupled, efe_form=efe_form, **agent),
    )


def _assert_matches(cfg, noise):
    traj = carx_jax.rollout(cfg, noise)
    for e in range(noise.shape[0]):
        ref = oracle_episode(np.asarray(noise[e]), **oracle_kwargs(cfg))
        for name in Trajectory._fields:
            got = np.asarray(getattr(traj, name))[e]
            np.testing.assert_allclose(
                got, ref[name], rtol=RTOL, atol=ATOL, err_msg=f"episode {e}, field {name}"
            )


@pytest.mark.parametrize("integrator", ["verlet", "exact", "legacy"])
@pytest.mark.parametrize("coupled", [True, False])
@pytest.mark.parametrize("efe_form", ["paper", "legacy"])
def test_rollout_matches_oracle(integrator, coupled, efe_form):
    cfg = _cfg(coupled, integrator, efe_form)
    seed = {"verlet": 1, "exact": 2, "legacy": 3}[integrator] + (10 if coupled else 0)
    noise = np.random.default_rng(seed).standard_normal((3, STEPS + 1, 2))
    _assert_matches(cfg, noise)


@pytest.mark.parametrize(
    "agent",
    [
        dict(memory_y=3, memory_u=1, memory_other_y=1),
        dict(memory_y=1, memory_u=3, memory_other_y=2, eta=0.5),
        dict(efe_terms=carx_jax.EFETerms(info_gain=False)),
        dict(efe_terms=carx_jax.EFETerms(goal=False, control_prior=False)),
    ],
    ids=["mem-3-1-1", "mem-1-3-2-eta", "no-info-gain", "no-goal-no-prior"],
)
def test_rollout_matches_oracle_variants(agent):
    cfg = _cfg(True, "verlet", "paper", **agent)
    noise = np.random.default_rng(7).standard_normal((2, STEPS + 1, 2))
    _assert_matches(cfg, noise)


def test_three_mass_chain_matches_oracle():
    base = carx_jax.ExperimentConfig(episodes=2, steps=40)
    cfg = dataclasses.replace(
        base,
        plant=dataclasses.replace(
            base.plant, mass=(1.0, 2.0, 0.5), damping=(0.1, 0.2, 0.1), stiffness=(1.0, 1.5, 0.8),
            init_position=(0.0,) * 3, init_velocity=(0.0,) * 3,
        ),
        agent=dataclasses.replace(base.agent, goal_mean=(0.5, 1.0, 1.5), goal_var=(1.0, 0.5, 1.0)),
    )
    noise = np.random.default_rng(11).standard_normal((2, 41, 3))
    _assert_matches(cfg, noise)
