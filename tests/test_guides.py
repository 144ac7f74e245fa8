"""The guides' examples run: docs/adding-a-plant.md and docs/adding-a-controller.md.

Each guide's first Python block is a complete module (a toy plant, a toy
controller); it is executed as written, registered, and run through the engine
on the same noise as the paper's agents, and its numbers are checked against
plain NumPy computations of the same rule.
"""

import math
import pathlib
import re
import sys
import types

import numpy as np
import pytest

import carx_jax
from carx_jax import controllers, episode, experiment, load_config, montecarlo, plants

DOCS = pathlib.Path(__file__).resolve().parents[1] / "docs"


def python_blocks(guide: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", (DOCS / guide).read_text(), re.S)


def guide_module(name: str, guide: str):
    code = python_blocks(guide)[0]
    module = types.ModuleType(name)
    sys.modules[name] = module  # the dataclasses resolve their annotations through it
    exec(compile(code, str(DOCS / guide), "exec"), module.__dict__)
    return module


@pytest.fixture
def registered():
    """Register the guides' plant and controller for one test, and forget them after it."""
    from hydra.core.config_store import ConfigStore

    mods = [guide_module("guide_lag", "adding-a-plant.md"), guide_module("guide_p", "adding-a-controller.md")]
    yield mods
    plants.REGISTRY.pop("lag", None)
    controllers.REGISTRY.pop("proportional", None)
    ConfigStore.instance().repo.get("plant", {}).pop("lag.yaml", None)
    for name in ("guide_lag", "guide_p"):
        sys.modules.pop(name, None)


def test_the_proportional_controller_runs_beside_the_paper_agents(registered):
    cfg = carx_jax.ExperimentConfig(
        episodes=16, steps=25,
        conditions=("coupled", {"name": "p_half", "controller": "proportional", "settings": {"gain": 0.5}}),
    )
    res = montecarlo.run(cfg)
    p, coupled = res["p_half"].kept, res["coupled"].kept
    noise = np.asarray(episode.episode_noise(cfg.seed, np.arange(16), cfg.steps, 2))
    np.testing.assert_array_equal(p.y[:, 0], coupled.y[:, 0])  # the same noise
    np.testing.assert_array_equal(p.y[:, 0], np.sqrt(cfg.plant.obs_noise_var) * noise[:, 0])
    goal = np.asarray(cfg.agent.goal_mean)
    np.testing.assert_array_equal(p.error, goal - p.y)  # its own info, recorded
    np.testing.assert_array_equal(p.u, np.clip(0.5 * (goal - p.y), -1.0, 1.0))  # the rule, step by step
    assert np.any(np.abs(p.u) == 1.0) and np.any(np.abs(p.u) < 1.0)  # both sides of the clip exercised
    summary = experiment.summarize(cfg, res)
    assert summary.conditions["p_half"].controller == "proportional"
    assert "mean_surprise" not in summary.conditions["p_half"].metrics
    assert summary.pair("p_half").first == "coupled"


def test_the_lag_plant_composes_and_runs_every_kind_of_condition(registered):
    cfg = load_config(["plant=lag", "agent.goal_mean=[1.0]", "agent.goal_var=[1.0]", "episodes=12", "steps=30",
                       "conditions=[coupled,zero,{name:half,controller:constant,settings:{u:[0.5]}},"
                       "{name:p,controller:proportional,settings:{gain:2.0}}]", "mc.keep_trajectories=12"])
    assert cfg.plant.tau == 2.0 and cfg.signals.outputs == ("level",)
    res = montecarlo.run(cfg)
    a = math.exp(-0.5 / 2.0)
    # the constant condition against the exact solution, as a NumPy loop
    x, want = 0.0, []
    for _ in range(30):
        x = a * x + (1 - a) * 1.5 * 0.5
        want.append(x)
    np.testing.assert_allclose(res["half"].kept.z[:, :, 0], np.broadcast_to(want, (12, 30)), rtol=1e-14)
    np.testing.assert_array_equal(res["zero"].kept.z, 0.0)
    # the proportional controller closes the loop on the lag: z_{k} = a z_{k-1} + (1-a) g clip(2 (1 - y_k))
    pk = res["p"].kept
    z_prev = np.concatenate([np.zeros((12, 1)), pk.z[:, :-1, 0]], axis=1)
    np.testing.assert_allclose(pk.z[:, :, 0], a * z_prev + (1 - a) * 1.5 * np.clip(2.0 * (1.0 - pk.y[:, :, 0]), -1, 1),
                               rtol=1e-13, atol=1e-15)
    # the ARX-EFE agent learns and acts on the new plant: it moves it, and its surprise falls
    arx = res["coupled"]
    assert np.all(np.isfinite(arx.summaries["mean_surprise"])) and np.any(arx.kept.u != 0)
    s = arx.kept.surprise[:, :, 0]
    assert s[:, -10:].mean() < s[:, :10].mean()


@pytest.mark.slow
@pytest.mark.parametrize("guide", ["adding-a-plant.md", "adding-a-controller.md"])
def test_the_guides_usage_examples_run_as_written(registered, guide):
    """Every Python block after the module (how to use it) runs, on the module just registered."""
    blocks = python_blocks(guide)[1:]
    assert blocks
    for code in blocks:
        namespace: dict = {}
        exec(compile(code, guide, "exec"), namespace)
        results = namespace["results"]
        assert results and all(r.summaries["finite"].all() for r in results.values())
