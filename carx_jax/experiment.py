"""Run an experiment's conditions on common noise and write its files (no Hydra here).

Files written to ``outdir``:
  * ``summary.json``: config, per-condition per-agent statistics with 95% CIs and the
    paired uncoupled - coupled comparison (deterministic bytes for a given config);
  * ``run_info.json``: wall times, versions, device and precision (varies run to run);
  * ``trajectories.npz``: every Trajectory field as ``<condition>_<field>``
    (episodes, steps, agents), plus ``time`` (steps,) in seconds;
  * ``observations``/``controls``/``goal_alignment``/``surprise`` figures (paper layout).
"""

from __future__ import annotations

import logging
import os
import pathlib
import platform
import time
from typing import Any

import jax
import numpy as np

from carx_jax import io, plots, stats
from carx_jax.config import ExperimentConfig, to_dict
from carx_jax.episode import episode_noise, rollout
from carx_jax.types import Trajectory

log = logging.getLogger(__name__)


def run_conditions(cfg: ExperimentConfig) -> tuple[dict[str, Trajectory], dict[str, float]]:
    """Every condition of ``cfg`` on the same noise; returns trajectories and wall times [s]."""
    noise = episode_noise(cfg.seed, np.arange(cfg.episodes), cfg.steps, cfg.n_agents, cfg.dtype)
    trajectories, seconds = {}, {}
    for condition in cfg.conditions:
        t0 = time.perf_counter()
        traj = rollout(cfg.with_condition(condition), noise)
        traj = Trajectory(*(np.asarray(f) for f in traj))  # waits for the device
        seconds[condition] = time.perf_counter() - t0
        log.info("%s: %d episodes x %d steps in %.2f s", condition, cfg.episodes, cfg.steps, seconds[condition])
        trajectories[condition] = traj
    return trajectories, seconds


def environment_info() -> dict[str, Any]:
    """What is needed to repeat a run: versions, device, precision."""
    import carx_jax

    return {
        "carx_jax": carx_jax.__version__,
        "jax": jax.__version__,
        "jaxlib": getattr(jax.lib, "__version__", None) or _version("jaxlib"),
        "numpy": np.__version__,
        "python": platform.python_version(),
        "devices": [str(d) for d in jax.devices()],
        "x64": bool(jax.config.jax_enable_x64),
    }


def _version(dist: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:  # pragma: no cover
        return None


def run(cfg: ExperimentConfig, outdir: str | os.PathLike) -> dict[str, Any]:
    """Run ``cfg`` and write its files into ``outdir``; returns the summary."""
    outdir = pathlib.Path(outdir)
    t0 = time.perf_counter()
    trajectories, seconds = run_conditions(cfg)
    summary = {"config": to_dict(cfg), **stats.summarize(trajectories, cfg.agent.goal_mean)}
    io.write_json(outdir / "summary.json", summary)
    if cfg.output.trajectories:
        arrays = {f"{c}_{f}": getattr(t, f) for c, t in trajectories.items() for f in Trajectory._fields}
        arrays["time"] = cfg.plant.step_seconds * np.arange(1, cfg.steps + 1)
        io.write_npz(outdir / "trajectories.npz", arrays)
    if cfg.output.figures:
        plots.paper_figures(
            trajectories,
            step_seconds=cfg.plant.step_seconds,
            goal_mean=cfg.agent.goal_mean,
            goal_var=cfg.agent.goal_var,
            u_limits=(cfg.plant.u_min, cfg.plant.u_max),
            outdir=outdir,
            episode=cfg.output.figure_episode,
            fmt=cfg.output.figure_format,
        )
    info = {"seconds": {**seconds, "total": time.perf_counter() - t0}, "environment": environment_info()}
    io.write_json(outdir / "run_info.json", info)
    log.info("wrote %s (%.1f s in all)", outdir, info["seconds"]["total"])
    return summary
