"""carx-jax: a JAX Monte Carlo engine for coupled autoregressive active-inference agents.

Public API::

    cfg = carx_jax.load_config(["agent.coupled=false", "episodes=100"])
    traj = carx_jax.simulate(cfg)          # Trajectory of (episodes, steps, agents) arrays
    traj = carx_jax.rollout(cfg, noise)    # the same on given standard-normal noise

Importing the package enables float64 in JAX (``jax_enable_x64``) before any array
exists; ``dtype: float32`` in a config still runs the engine in single precision.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from carx_jax.config import (  # noqa: E402
    AgentConfig,
    ConfigError,
    EFETerms,
    ExperimentConfig,
    OutputConfig,
    PlantConfig,
    load_config,
)
from carx_jax.episode import episode_noise, make_episode, rollout, simulate  # noqa: E402
from carx_jax.types import Trajectory  # noqa: E402

__version__ = "0.2.0"

__all__ = [
    "AgentConfig",
    "ConfigError",
    "EFETerms",
    "ExperimentConfig",
    "OutputConfig",
    "PlantConfig",
    "Trajectory",
    "episode_noise",
    "load_config",
    "make_episode",
    "rollout",
    "simulate",
]
