"""carx-jax: a JAX Monte Carlo engine for coupled autoregressive active-inference agents.

Public API::

    cfg = carx_jax.load_config(["conditions=[coupled,uncoupled,zero]", "episodes=100"])
    traj = carx_jax.simulate(cfg)          # the paper agent's Trajectory, (episodes, steps, agents) arrays
    traj = carx_jax.rollout(cfg, noise)    # the same on given standard-normal noise
    run = carx_jax.load_run("outputs/...") # a run folder's typed summary and per-episode arrays

Importing the package enables float64 in JAX (``jax_enable_x64``) before any array
exists; ``dtype: float32`` in a config still runs the engine in single precision.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from carx_jax.checks import ConfigError  # noqa: E402
from carx_jax.compose import load_config  # noqa: E402
from carx_jax.conditions import ConditionConfig  # noqa: E402
from carx_jax.config import (  # noqa: E402
    AgentConfig,
    EFETerms,
    ExperimentConfig,
    OutputConfig,
    PlantConfig,
)
from carx_jax.controllers import Context, Controller  # noqa: E402
from carx_jax.episode import episode_noise, rollout, rollout_condition, simulate  # noqa: E402
from carx_jax.plants import Plant, Signals  # noqa: E402
from carx_jax.results import load_run, load_sweep  # noqa: E402
from carx_jax.summary import Summary  # noqa: E402
from carx_jax.types import Trajectory  # noqa: E402

from carx_jax import montecarlo  # noqa: E402  (carx_jax.montecarlo.run after a plain `import carx_jax`)

__version__ = "0.3.0"

__all__ = [
    "AgentConfig",
    "ConditionConfig",
    "ConfigError",
    "Context",
    "Controller",
    "EFETerms",
    "ExperimentConfig",
    "OutputConfig",
    "Plant",
    "PlantConfig",
    "Signals",
    "Summary",
    "Trajectory",
    "episode_noise",
    "load_config",
    "load_run",
    "load_sweep",
    "montecarlo",
    "rollout",
    "rollout_condition",
    "simulate",
]
