"""Config: YAML and dataclass defaults agree; presets; bad values fail early and clearly."""

import dataclasses
import os
import subprocess
import sys

import pytest

import carx_jax
from carx_jax import ConfigError, load_config
from carx_jax import episode
from carx_jax.engine import program


def test_yaml_defaults_equal_dataclass_defaults():
    assert load_config() == carx_jax.ExperimentConfig()


def test_paper_defaults():
    cfg = load_config()
    p, a = cfg.plant, cfg.agent
    assert (cfg.steps, cfg.episodes, p.integrator, p.dt, p.substeps) == (90, 10000, "verlet", 0.01, 120)
    assert (p.mass, p.damping, p.stiffness, p.obs_noise_var) == ((1.0, 1.0), (0.1, 0.1), (1.0, 1.0), 1e-5)
    assert (a.alpha0, a.beta0, a.eta, a.n_grid, a.goal_mean, a.goal_var) == (2.0, 3.0, 1e-3, 999, (1.0, 2.0), (1.0, 1.0))
    assert (a.memory_y, a.memory_u, a.memory_other_y, a.coupled, a.efe_form) == (2, 2, 2, True, "paper")


def test_overrides_and_published_code_preset():
    cfg = load_config(["agent.coupled=false", "steps=30", "plant.mass=[2.0,1.0]"])
    assert cfg.agent.coupled is False and cfg.steps == 30 and cfg.plant.mass == (2.0, 1.0)
    pub = load_config(["experiment=published_code"])
    assert pub.plant.integrator == "legacy" and pub.agent.efe_form == "legacy"
    assert dataclasses.replace(pub, plant=load_config().plant, agent=load_config().agent) == load_config()


BAD = [
    (["plant.obs_noise_var=-1e-5"], "plant.obs_noise_var", "-1e-05"),
    (["agent.goal_var=[1.0,-1.0]"], "agent.goal_var[1]", ">"),
    (["plant.u_min=1.0"], "plant.u_min", "< plant.u_max"),
    (["plant.u_min=2.0", "plant.u_max=-1.0"], "plant.u_min", "< plant.u_max"),
    (["agent.n_grid=1"], "agent.n_grid", ">= 2"),
    (["steps=0"], "steps", ">= 1"),
    (["episodes=0"], "episodes", ">= 1"),
    (["plant.mass=[0.0,1.0]"], "plant.mass[0]", "> 0"),
    (["plant.dt=-0.01"], "plant.dt", "> 0"),
    (["plant.dt=0"], "plant.dt", "> 0"),
    (["plant.substeps=0"], "plant.substeps", ">= 1"),
    (["plant.integrator=rk4"], "plant.integrator", "verlet, exact, legacy"),
    (["agent.efe_form=other"], "agent.efe_form", "paper, legacy"),
    (["plant.damping=[0.1]"], "plant.damping", "one entry per mass"),
    (["agent.goal_mean=[1.0]"], "agent.goal_mean", "one entry per agent"),
    (["agent.memory_u=0"], "agent.memory_u", ">= 1"),
    (["agent.memory_y=-1"], "agent.memory_y", ">= 0"),
    (["agent.alpha0=1.0"], "agent.alpha0", "> 1"),
    (["steps=abc"], "steps", "integer"),
    (["agent.coupled=3"], "agent.coupled", "true or false"),
    (["+agent.colour=1"], "agent.colour", "unknown key"),
    (["dtype=float16"], "dtype", "float64, float32"),
    (["experiment=nope"], "experiment", "published_code"),
    (["nokey=1"], "nokey", "unknown key"),
]


@pytest.mark.parametrize("overrides,field,hint", BAD, ids=[b[0][0] for b in BAD])
def test_bad_values_raise_clear_error_before_compile(overrides, field, hint):
    before = len(episode._BATCH_PROGRAMS), len(program._COMPILED)
    with pytest.raises(ConfigError) as info:
        load_config(overrides)
    msg = str(info.value)
    assert msg.startswith(field), msg
    assert hint in msg, msg
    assert "\n" not in msg
    assert (len(episode._BATCH_PROGRAMS), len(program._COMPILED)) == before  # nothing built, nothing compiled


def test_replace_validates_too():
    with pytest.raises(ConfigError, match="plant.dt"):
        dataclasses.replace(carx_jax.PlantConfig(), dt=-1.0)


@pytest.mark.slow
def test_configs_ship_with_a_plain_install(tmp_path):
    """`pip install .` (not editable) carries the YAML: load_config works from the installed copy."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--target", str(target), root],
        check=True, cwd=tmp_path, capture_output=True,
    )
    code = (
        "import carx_jax, carx_jax.conditions as c; "
        "import carx_jax.plots, carx_jax.report, carx_jax.engine.program, carx_jax.controllers.zero; "
        "assert c.config_dir().startswith(%r), c.config_dir(); "
        "assert all(m.__file__.startswith(%r) for m in (carx_jax.plots, carx_jax.report, carx_jax.engine.program)); "
        "cfg = carx_jax.load_config(['experiment=published_code', 'conditions=[coupled,zero,constant]']); "
        "print(cfg.plant.integrator, cfg.agent.efe_form, *cfg.condition_names)" % (str(target), str(target))
    )
    env = {**os.environ, "PYTHONPATH": str(target)}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["legacy", "legacy", "coupled", "zero", "constant"]
