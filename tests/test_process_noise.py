"""Process noise: Gaussian forces on each mass held over an agent step, the same in every condition."""

import dataclasses

import numpy as np
import pytest

import carx_jax
from carx_jax import episode, montecarlo
from carx_jax.engine import process
from carx_jax.plants import msd

Z_BOUND = 4.5  # standard errors allowed between a Monte Carlo estimate and its closed form
VAR = 1e-2


def cfg_with(var, episodes=16, steps=12, conditions=("coupled", "zero", "constant")):
    base = carx_jax.ExperimentConfig(episodes=episodes, steps=steps, conditions=conditions)
    return dataclasses.replace(base, plant=dataclasses.replace(base.plant, process_noise_var=var),
                               mc=dataclasses.replace(base.mc, chunk_size=16, keep_trajectories=episodes,
                                                      progress="off"))


@pytest.fixture(scope="module")
def noisy():
    cfg = cfg_with(VAR)
    return cfg, montecarlo.run(cfg)


def test_every_condition_sees_the_same_disturbance(noisy):
    """The plant is linear: constant - zero is the response to u alone, the same in every episode."""
    _, res = noisy
    diff = res["constant"].kept.z - res["zero"].kept.z
    np.testing.assert_allclose(diff, np.broadcast_to(diff[:1], diff.shape), rtol=1e-9, atol=1e-12)
    assert np.std(res["zero"].kept.z[:, -1], axis=0).min() > 0  # the disturbance moved the masses


@pytest.mark.slow
def test_the_observation_noise_is_the_same_with_and_without_process_noise(noisy):
    cfg, res = noisy
    quiet = montecarlo.run(cfg_with(0.0))
    np.testing.assert_array_equal(res["coupled"].kept.y[:, 0], quiet["coupled"].kept.y[:, 0])  # y_1: noise alone
    np.testing.assert_array_equal(quiet["zero"].kept.z, 0.0)  # without it the resting plant stays put
    assert not np.array_equal(res["zero"].kept.y, quiet["zero"].kept.y)


def test_rollout_takes_the_disturbances_and_gives_the_engines_numbers(noisy):
    cfg, res = noisy
    ids = np.arange(cfg.episodes)
    noise = episode.episode_noise(cfg.seed, ids, cfg.steps, 2)
    w = episode.episode_disturbances(cfg.seed, ids, cfg.steps, 2)
    got = episode.rollout_condition(cfg, "coupled", noise, w)
    for f in ("y", "u", "z", "surprise"):
        np.testing.assert_array_equal(got[f], res["coupled"].kept[f], err_msg=f)
    with pytest.raises(ValueError, match="pass disturbances"):
        episode.rollout_condition(cfg, "coupled", noise)


def test_one_step_response_has_the_closed_form_variance():
    """From rest under u = 0: z_1 = Gamma (sd w), so Var(z_1[i]) = var * sum_j Gamma_ij^2."""
    n = 4000
    cfg = cfg_with(VAR, episodes=n, steps=1, conditions=("zero",))
    z = montecarlo.run(dataclasses.replace(cfg, mc=dataclasses.replace(cfg.mc, keep_trajectories=n,
                                                                       chunk_size=1000)))["zero"].kept.z[:, 0]
    step = msd.discretize(msd.make_params(cfg.plant, np.float64), integrator="verlet", substeps=cfg.plant.substeps)
    gamma = np.asarray(step.gamma)[:2]
    want = VAR * (gamma**2).sum(axis=1)
    se = want * np.sqrt(2.0 / (n - 1))  # SE of a Gaussian sample variance
    assert np.all(np.abs(z.var(axis=0, ddof=1) - want) < Z_BOUND * se), (z.var(axis=0, ddof=1), want)
    assert np.all(np.abs(z.mean(axis=0)) < Z_BOUND * np.sqrt(want / n))


def test_a_negative_variance_is_refused():
    with pytest.raises(carx_jax.ConfigError, match=r"^plant.process_noise_var = -1.0: must be >= 0$"):
        cfg_with(-1.0)


def test_a_scheduler_job_recounts_the_host_devices_the_launcher_set():
    cores = process.usable_cores()
    env = {}
    process.split_host_devices(env)
    assert env["XLA_FLAGS"] == f"--xla_force_host_platform_device_count={cores}"
    inherited = {"XLA_FLAGS": "--xla_force_host_platform_device_count=64", process._OURS: "64"}
    process.split_host_devices(inherited)  # a job on another node: ours, so recounted
    assert inherited["XLA_FLAGS"] == f"--xla_force_host_platform_device_count={cores}"
    mine = {"XLA_FLAGS": "--xla_force_host_platform_device_count=3"}
    process.split_host_devices(mine)  # the user's own count stays
    assert mine == {"XLA_FLAGS": "--xla_force_host_platform_device_count=3"}
