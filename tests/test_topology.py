"""Coupling topologies, shared control memories and passive agents, against the independent oracle.

``agent.coupling`` (full, neighbours, none), ``agent.memory_other_u`` and outputs without a motor
(``plant.actuated``) change which regressor slots an agent uses; the engine keeps one layout and
masks the rest, the oracle (tests/oracle.py) builds each agent's regressor from only the slots it
uses. The two must agree step for step; and the masks must keep what they mask at exactly 0.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import oracle_kwargs
from oracle import oracle_episode, seen_agents

import carx_jax
from carx_jax import Trajectory, controllers, plants
from carx_jax.controllers import arx_efe

RTOL = ATOL = 1e-9  # as tests/test_oracle_match.py
STEPS = 50


def _chain(n, steps=STEPS, actuated=(), **agent):
    base = carx_jax.ExperimentConfig(episodes=2, steps=steps)
    plant = dataclasses.replace(
        base.plant, mass=(1.0, 2.0, 0.5, 1.5)[:n], damping=(0.1, 0.2, 0.1, 0.15)[:n],
        stiffness=(1.0, 1.5, 0.8, 1.2)[:n], init_position=(0.0,) * n, init_velocity=(0.0,) * n, actuated=actuated)
    goals = (0.5, 1.0, 1.5, 2.0)[:n]
    return dataclasses.replace(base, plant=plant, agent=dataclasses.replace(
        base.agent, goal_mean=goals, goal_var=(1.0,) * n, **agent))


def _assert_matches(cfg, seed):
    n = cfg.plant.n_masses
    noise = np.random.default_rng(seed).standard_normal((2, cfg.steps + 1, n))
    traj = carx_jax.rollout(cfg, noise)
    for e in range(noise.shape[0]):
        ref = oracle_episode(np.asarray(noise[e]), **oracle_kwargs(cfg))
        for name in Trajectory._fields:
            np.testing.assert_allclose(np.asarray(getattr(traj, name))[e], ref[name], rtol=RTOL, atol=ATOL,
                                       err_msg=f"episode {e}, field {name}")
    return traj


SLOW = pytest.mark.slow


@pytest.mark.parametrize("n,agent,actuated", [
    (4, dict(coupling="neighbours"), ()),
    pytest.param(3, dict(memory_other_u=2), (), marks=SLOW),
    (4, dict(coupling="neighbours", memory_other_u=1, memory_other_y=1), ()),
    pytest.param(3, dict(), (False, True, True), marks=SLOW),
    (3, dict(memory_other_u=2), (True, False, True)),
    pytest.param(2, dict(coupled=False, memory_other_u=2), (False, True), marks=SLOW),
], ids=["neighbours-4", "other-u-3", "neighbours-other-u-4", "passive-first", "passive-middle-other-u",
        "uncoupled-passive"])
def test_matches_oracle(n, agent, actuated):
    traj = _assert_matches(_chain(n, actuated=actuated, **agent), seed=100 + n + len(agent) + len(actuated))
    u = np.asarray(traj.u)
    for i, a in enumerate(actuated):
        if not a:  # a passive agent never acts
            assert np.all(u[..., i] == 0.0)
    assert np.any(u != 0.0)  # and the others do


def test_neighbours_is_full_for_two_agents_to_the_bit():
    noise = np.random.default_rng(3).standard_normal((4, STEPS + 1, 2))
    full = carx_jax.rollout(_chain(2), noise)
    nb = carx_jax.rollout(_chain(2, coupling="neighbours"), noise)
    for name in Trajectory._fields:
        assert np.array_equal(np.asarray(getattr(full, name)), np.asarray(getattr(nb, name))), name


def test_coupling_none_is_uncoupled_to_the_bit():
    noise = np.random.default_rng(4).standard_normal((3, STEPS + 1, 3))
    a = carx_jax.rollout(_chain(3, coupled=False), noise)
    b = carx_jax.rollout(_chain(3, coupling="none"), noise)
    for name in Trajectory._fields:
        assert np.array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name))), name


@pytest.mark.slow
def test_neighbours_differs_from_full_on_four_masses():
    """A check that the topology reaches the numbers: on four masses agent 0 loses agents 2 and 3."""
    noise = np.random.default_rng(5).standard_normal((2, STEPS + 1, 4))
    full = carx_jax.rollout(_chain(4), noise)
    nb = carx_jax.rollout(_chain(4, coupling="neighbours"), noise)
    assert not np.array_equal(np.asarray(full.pred_mean), np.asarray(nb.pred_mean))


@pytest.mark.parametrize("coupling", ["full", "neighbours", "none"])
def test_feature_mask_follows_the_topology(coupling):
    n, my, mo, mu, mou = 4, 2, 1, 2, 1
    settings = arx_efe.AgentConfig(coupling=coupling, memory_y=my, memory_other_y=mo, memory_u=mu,
                                   memory_other_u=mou, goal_mean=(0.0,) * n, goal_var=(1.0,) * n)
    active = np.array([True, False, True, True])
    mask = arx_efe.feature_mask(settings, n, active)
    for i in range(n):
        others = [j for j in range(n) if j != i]
        seen = seen_agents(i, n, True, coupling)
        expect = [True] * my + sum(([j in seen] * mo for j in others), []) + [bool(active[i])] * mu
        expect += sum(([j in seen and bool(active[j])] * mou for j in others), [])
        assert mask[i].tolist() == expect, i


def _final_beliefs(cfg, name, noise):
    """The controller's beliefs after running ``noise`` (steps + 1, outputs) through one episode."""
    plant = plants.build(cfg.plant, jnp.float64)
    ctrl = controllers.build(cfg.condition(name).controller, cfg.settings(name), cfg.context(name))
    consts = plant.prepare(plant.params)
    x = plant.init(plant.params)
    y = plant.observe(plant.params, x, noise[0])
    state = ctrl.init(ctrl.params, y)
    step = jax.jit(lambda s, x, y: ctrl.step(ctrl.params, s, y))
    move = jax.jit(lambda x, u: plant.step(consts, x, u, None))
    for k in range(cfg.steps):
        state, u, _ = step(state, x, y)
        x = move(x, u)
        y = plant.observe(plant.params, x, noise[k + 1])
    return state.beliefs, ctrl.params.features


def test_masked_slots_keep_the_prior_exactly():
    """Every slot an agent does not use (another agent it does not see, a passive agent's controls)
    keeps mean 0 and precision lambda0 exactly, with no cross terms."""
    cfg = dataclasses.replace(_chain(4, steps=30, actuated=(True, False, True, True), coupling="neighbours",
                                     memory_other_u=1), conditions=("coupled",))
    noise = np.random.default_rng(6).standard_normal((cfg.steps + 1, 4))
    beliefs, features = _final_beliefs(cfg, "coupled", noise)
    mask = np.asarray(features)
    mean, chol = np.asarray(beliefs.mean), np.asarray(beliefs.chol)
    for i in range(4):
        off = ~mask[i]
        assert off.any()
        assert np.all(mean[i, off] == 0.0), i
        # the precision L L' is lambda0 I on the masked block and exactly 0 across
        prec = chol[i] @ chol[i].T
        np.testing.assert_array_equal(prec[np.ix_(off, off)], cfg.agent.lambda0 * np.eye(off.sum()))
        assert np.all(prec[np.ix_(off, ~off)] == 0.0)
    # the used slots did learn
    assert np.any(mean[mask] != 0.0)


def test_passive_input_gets_exactly_zero_whatever_the_controller_sends():
    cfg = _chain(2, actuated=(False, True))
    plant = plants.build(cfg.plant, jnp.float64)
    consts = plant.prepare(plant.params)
    x = jnp.asarray([0.1, -0.2, 0.3, 0.0])
    a = plant.step(consts, x, jnp.asarray([0.9, 0.5]), None)
    b = plant.step(consts, x, jnp.asarray([0.0, 0.5]), None)
    assert np.array_equal(np.asarray(a), np.asarray(b))
    assert plant.signals.drives == (None, 1)


@pytest.mark.slow
def test_shared_controls_and_neighbours_presets_run_side_by_side():
    """The condition presets compose with the others on one run; the paired statistics come out."""
    cfg = carx_jax.load_config(["experiment=baselines_chain3", "episodes=40", "steps=40", "output.figures=false",
                                "conditions=[coupled,neighbours,shared_controls,uncoupled]"])
    res = carx_jax.montecarlo.run(cfg)
    assert set(res) == {"coupled", "neighbours", "shared_controls", "uncoupled"}
    surprise = {k: np.asarray(r.summaries["mean_surprise"]) for k, r in res.items()}
    assert all(np.all(np.isfinite(v)) for v in surprise.values())
    assert not np.array_equal(surprise["coupled"], surprise["shared_controls"])



def test_pid_skips_an_output_without_a_motor():
    cfg = carx_jax.load_config(["experiment=baselines_chain3", "plant.actuated=[false,true,true]", "steps=40",
                                "conditions=[pid_chain3]"])
    noise = np.random.default_rng(8).standard_normal((2, 41, 3))
    u = carx_jax.rollout_condition(cfg, "pid_chain3", noise)["u"]
    assert np.all(u[..., 0] == 0.0)
    assert np.all(np.any(u[..., 1:] != 0.0, axis=1))
