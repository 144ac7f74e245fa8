"""JAX invariants: jit = no-jit, no recompiles, batch-size invariance, bitwise reproducibility."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import carx_jax
from carx_jax import controllers, plants
from carx_jax import episode as ro

CFG = carx_jax.ExperimentConfig(episodes=6, steps=25)


def _fields(traj):
    return {f: np.asarray(getattr(traj, f)) for f in traj._fields}


def parts(cfg):
    """The plant and the paper agent (cfg.agent) of a config, as the engine builds them."""
    return plants.build(cfg.plant, jnp.float64), controllers.build("arx_efe", cfg.agent, cfg.context())


@pytest.mark.slow
def test_jit_equals_no_jit():
    plant, ctrl = parts(CFG)
    goal = ro.goal_of(CFG, jnp.float64)
    noise = ro.episode_noise(3, [0, 1], CFG.steps, 2)
    fns = ro.episode_functions(plant, ctrl)

    def one(n):
        pp, cp = plant.params, ctrl.params
        carry = fns.start(pp, cp, n[0])
        return ro.scan_steps(fns, pp, fns.prepare(pp), cp, goal, carry, n[1:], None, None)[2]

    with jax.disable_jit():
        eager = [one(noise[e]) for e in range(2)]
    jitted = ro.batch_program(plant, ctrl)(plant.params, ctrl.params, goal, noise, None, None)
    for e in range(2):
        for f, a in zip(jax.tree.leaves(jitted), jax.tree.leaves(eager[e])):
            np.testing.assert_allclose(np.asarray(f)[e], np.asarray(a), rtol=1e-11, atol=1e-12)
        np.testing.assert_array_equal(np.asarray(jitted.u)[e], np.asarray(eager[e].u))  # same choices


def test_second_call_does_not_recompile():
    cfg = dataclasses.replace(CFG, steps=17)  # a layout no other test compiles
    fn = ro.batch_program(*parts(cfg))
    carx_jax.simulate(cfg)
    size = fn._cache_size()
    assert size == 1
    carx_jax.simulate(dataclasses.replace(cfg, seed=5))
    # traced numbers (eta, goals, noise level, masses) change nothing that is compiled
    other = dataclasses.replace(
        cfg,
        agent=dataclasses.replace(cfg.agent, eta=0.5, goal_mean=(0.3, 0.1)),
        plant=dataclasses.replace(cfg.plant, obs_noise_var=1e-3, mass=(2.0, 1.0)),
    )
    assert ro.batch_program(*parts(other)) is fn
    carx_jax.simulate(other)
    assert fn._cache_size() == size


@pytest.mark.slow
def test_episode_result_does_not_depend_on_batch_size():
    noise = ro.episode_noise(0, np.arange(20), CFG.steps, 2)
    ref = _fields(carx_jax.rollout(CFG, noise))
    for lo, hi in [(7, 8), (6, 9), (0, 12), (5, 20)]:
        part = _fields(carx_jax.rollout(CFG, noise[lo:hi]))
        for f, v in part.items():
            np.testing.assert_array_equal(v, ref[f][lo:hi], err_msg=f"{f}, episodes {lo}:{hi}")


def test_noise_of_an_episode_does_not_depend_on_which_others_are_drawn():
    a = np.asarray(ro.episode_noise(4, np.arange(10), 30, 2))
    b = np.asarray(ro.episode_noise(4, [7, 2], 30, 2))
    np.testing.assert_array_equal(a[[7, 2]], b)
    assert not np.array_equal(a[0], a[1])
    assert not np.array_equal(a, np.asarray(ro.episode_noise(5, np.arange(10), 30, 2)))


def test_same_seed_identical_bytes_and_common_noise_across_conditions():
    a = carx_jax.simulate(CFG)
    b = carx_jax.simulate(CFG)
    for f in a._fields:
        assert np.asarray(getattr(a, f)).tobytes() == np.asarray(getattr(b, f)).tobytes()
    # coupled and uncoupled see the same noise: identical first reading, and identical
    # readings while both sit still (controls exactly 0 in both)
    unc = carx_jax.simulate(CFG.with_condition("uncoupled"))
    np.testing.assert_array_equal(np.asarray(a.y)[:, 0], np.asarray(unc.y)[:, 0])


@pytest.mark.slow
def test_float32_option_runs_in_single_precision_and_stays_close():
    cfg32 = dataclasses.replace(CFG, dtype="float32", steps=10)
    t32 = carx_jax.simulate(cfg32)
    assert all(getattr(t32, f).dtype == jnp.float32 for f in t32._fields)
    t64 = carx_jax.simulate(dataclasses.replace(cfg32, dtype="float64"))
    # early steps, before chaotic divergence of the control sequences
    np.testing.assert_allclose(np.asarray(t32.y)[:, :3], np.asarray(t64.y)[:, :3], atol=1e-5)


def test_rollout_rejects_wrong_noise_shape():
    import pytest

    with pytest.raises(ValueError, match=r"noise has shape \(2, 5, 2\).*\(E, 26, 2\)"):
        carx_jax.rollout(CFG, np.zeros((2, 5, 2)))


def test_simulate_is_chunked_and_chunk_size_does_not_change_it():
    a = carx_jax.simulate(CFG)
    b = carx_jax.simulate(dataclasses.replace(CFG, mc=dataclasses.replace(CFG.mc, chunk_size=4)))
    for f in a._fields:
        assert np.asarray(getattr(a, f)).shape == (CFG.episodes, CFG.steps, 2)
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
