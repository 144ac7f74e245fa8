"""The speed peer (carx_jax.peer, Numba) runs the engine's algorithm: on the engine's noise it picks the
engine's grid point at every step of every episode, and its readings and surprises agree to 1e-12."""

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("numba")

# Numba compiles both kernels first (about 45 s on 2 cores): the full suite only
pytestmark = pytest.mark.slow

import carx_jax  # noqa: E402
from carx_jax import episode, peer  # noqa: E402

EPISODES = 8
TOL = 1e-12


def _both(cfg, name, ids):
    noise = np.asarray(episode.episode_noise(cfg.seed, ids, cfg.steps, cfg.n_agents))
    return noise, peer.rollout_condition(cfg, name, noise), episode.rollout_condition(cfg, name, noise)


@pytest.fixture(scope="module")
def paper():
    cfg = carx_jax.load_config([])
    return cfg, {name: _both(cfg, name, np.arange(EPISODES)) for name in cfg.condition_names}


@pytest.mark.parametrize("name", ["coupled", "uncoupled"])
def test_peer_chooses_the_engines_controls_and_reads_the_same(paper, name):
    cfg, runs = paper
    _, got, want = runs[name]
    assert got["u"].shape == (EPISODES, cfg.steps, cfg.n_agents) == want["u"].shape
    np.testing.assert_array_equal(got["u"], want["u"])  # the same grid point at every step, ties included
    for field in ("y", "z", "surprise", "efe"):
        np.testing.assert_allclose(got[field], want[field], rtol=0, atol=TOL, err_msg=field)
    u = want["u"]
    # the check means something: the agents leave the inactive phase, move both ways, off the grid's ends too
    assert np.mean(u != 0) > 0.5 and np.any(u < 0) and np.any(u > 0)
    assert np.any((np.abs(u) < 1) & (u != 0))
    # the first move is the tie rule's (the negative control, while J is exactly symmetric)
    first = np.argmax(u != 0, axis=1)
    assert np.all(u[np.arange(EPISODES)[:, None], first, np.arange(cfg.n_agents)] < 0)


FAST_TOL = 1e-9  # the fast kernel rounds otherwise (inverse precision, closed-form roots): last bits only


@pytest.mark.parametrize("name", ["coupled", "uncoupled"])
def test_fast_peer_chooses_the_engines_controls(paper, name):
    cfg, runs = paper
    noise, _, want = runs[name]
    got = peer.rollout_condition(cfg, name, noise, variant="fast")
    np.testing.assert_array_equal(got["u"], want["u"])  # exactly the engine's grid points, the tie rule's too
    for field in ("y", "z", "surprise", "efe"):
        np.testing.assert_allclose(got[field], want[field], rtol=0, atol=FAST_TOL, err_msg=field)


def test_fast_peer_run_and_other_settings():
    cfg = carx_jax.load_config(["steps=40", "agent.efe_form=legacy", "plant.u_max=2.0", "agent.goal_mean=[0.5,-1.0]",
                                "agent.n_grid=301"])
    noise = np.asarray(episode.episode_noise(cfg.seed, np.arange(100, 104), cfg.steps, cfg.n_agents))
    fast = peer.run(cfg, noise, variant="fast")
    for name in cfg.condition_names:
        want = episode.rollout_condition(cfg, name, noise)
        np.testing.assert_array_equal(fast[name]["u"], want["u"])
        np.testing.assert_allclose(fast[name]["surprise"], want["surprise"], rtol=0, atol=FAST_TOL)
    with pytest.raises(ValueError):
        peer.run(cfg, noise, variant="quick")


def test_coupled_and_uncoupled_differ(paper):
    _, runs = paper
    assert np.any(runs["coupled"][1]["u"] != runs["uncoupled"][1]["u"])


def test_an_episode_does_not_depend_on_the_batch(paper):
    cfg, runs = paper
    noise, whole, _ = runs["coupled"]
    alone = peer.rollout_condition(cfg, "coupled", noise[3:4])
    for field in peer.FIELDS:
        np.testing.assert_array_equal(alone[field][0], whole[field][3])


def test_peer_follows_other_settings():
    # a non-centred grid (never exactly symmetric), the published EFE form, other goals and a shorter run
    cfg = carx_jax.load_config(["steps=40", "agent.efe_form=legacy", "plant.u_max=2.0", "agent.goal_mean=[0.5,-1.0]",
                                "agent.n_grid=301"])
    for name in cfg.condition_names:
        _, got, want = _both(cfg, name, np.arange(100, 104))
        np.testing.assert_array_equal(got["u"], want["u"])
        np.testing.assert_allclose(got["surprise"], want["surprise"], rtol=0, atol=TOL)
        assert np.any(want["u"] > 1)  # the wider range is used


def test_peer_refuses_what_it_does_not_implement():
    cfg = carx_jax.load_config(["agent.grid_search=full"])
    with pytest.raises(NotImplementedError):
        peer.problem(cfg, "coupled")


def test_the_package_imports_without_numba():
    code = ("import sys; sys.modules['numba'] = None\n"  # as if numba were not installed
            "import carx_jax.peer as p\n"
            "for v in p.VARIANTS:\n"
            "    try:\n        p.kernels(v)\n    except ImportError as e:\n        print('ImportError:', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.count("pip install -e .[bench]") == 2
