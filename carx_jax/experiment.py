"""Run an experiment's conditions on common noise and write its files (no Hydra here).

Files written to ``outdir``:
  * ``summary.json``: config, per condition and agent the statistics with 95% CIs
    (over steps and episodes, and per step), settling, diverged counts, and the
    paired uncoupled - coupled comparison with sign and Wilcoxon tests (the same
    bytes for the same config); ``summary.md``, the same as tables;
  * ``run_info.json``: wall and compile times, versions, device, precision;
  * ``trajectories.npz``: the kept episodes' Trajectory fields as
    ``<condition>_<field>`` (kept, steps, agents), plus ``time`` (steps,) in seconds;
  * ``episodes.npz``: every episode's summary as ``<condition>_<statistic>``;
  * figures: the paper layout of one kept episode (``observations``, ``controls``,
    ``goal_alignment``, ``surprise``), the Monte Carlo bands over time
    (``mc_surprise``, ``mc_goal_alignment``, ``mc_position``, ``mc_control``) and the
    paired differences (``mc_paired_differences``).
  * ``mc_config.json`` and ``chunks/``: the resumable state (see :mod:`carx_jax.montecarlo`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import pathlib
import platform
import subprocess
import time
from typing import Any

import jax
import numpy as np

from carx_jax import io, montecarlo, plots, stats
from carx_jax.config import ExperimentConfig
from carx_jax.types import Trajectory

log = logging.getLogger(__name__)


def environment_info() -> dict[str, Any]:
    """What is needed to repeat a run: versions, commit, device, precision."""
    import carx_jax

    return {
        "carx_jax": carx_jax.__version__,
        "git_commit": _git_commit(),
        "jax": jax.__version__,
        "jaxlib": _version("jaxlib"),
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


def _git_commit() -> str | None:
    """The source checkout's commit, when the package runs from one."""
    here = pathlib.Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def summarize(cfg: ExperimentConfig, results: dict[str, montecarlo.ConditionResult]) -> dict[str, Any]:
    """summary.json's content: the config and the statistics of every condition."""
    body = stats.summarize({c: (r.summaries, r.per_step) for c, r in results.items()})
    return {"config": montecarlo.result_config(cfg), **body}


def write_outputs(cfg: ExperimentConfig, outdir: pathlib.Path, results, summary) -> None:
    io.write_json(outdir / "summary.json", summary)
    with io.atomic_path(outdir / "summary.md") as tmp:
        tmp.write_text(stats.summary_markdown(summary, title=f"carx-jax: {cfg.episodes} episodes per condition"))
    if cfg.output.trajectories:
        arrays = {f"{c}_{f}": getattr(r.kept, f) for c, r in results.items() for f in Trajectory._fields}
        arrays["time"] = cfg.plant.step_seconds * np.arange(1, cfg.steps + 1)
        io.write_npz(outdir / "trajectories.npz", arrays)
    if cfg.output.episode_stats:
        arrays = {f"{c}_{k}": v for c, r in results.items() for k, v in r.summaries.items()}
        io.write_npz(outdir / "episodes.npz", arrays)
    if cfg.output.figures:
        common = dict(outdir=outdir, fmt=cfg.output.figure_format)
        plots.paper_figures(
            {c: r.kept for c, r in results.items()},
            step_seconds=cfg.plant.step_seconds,
            goal_mean=cfg.agent.goal_mean,
            goal_var=cfg.agent.goal_var,
            u_limits=(cfg.plant.u_min, cfg.plant.u_max),
            episode=cfg.output.figure_episode,
            **common,
        )
        plots.mc_band_figures(
            summary,
            step_seconds=cfg.plant.step_seconds,
            goal_mean=cfg.agent.goal_mean,
            goal_var=cfg.agent.goal_var,
            u_limits=(cfg.plant.u_min, cfg.plant.u_max),
            **common,
        )
        if "coupled" in results and "uncoupled" in results:
            plots.paired_difference_figure(results["coupled"].summaries, results["uncoupled"].summaries, **common)


def run(cfg: ExperimentConfig, outdir: str | os.PathLike) -> dict[str, Any]:
    """Run ``cfg`` (resumable in ``outdir``) and write its files there; returns the summary.

    The folder is locked for the whole call: a second process on it is refused.
    """
    t0 = time.perf_counter()
    with io.folder_lock(outdir), io.stop_at_safe_points():
        results = montecarlo.run(cfg, run_dir=outdir)
        return _finish(cfg, pathlib.Path(outdir), results, t0)


def run_sweep(cfgs: list[ExperimentConfig], outdirs: list[str | os.PathLike]) -> list[dict[str, Any]]:
    """``mc.vectorize_sweep``: every job in one vmapped run, each written to its own folder."""
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        for d in outdirs:
            stack.enter_context(io.folder_lock(d))
        stack.enter_context(io.stop_at_safe_points())
        all_results = montecarlo.run_jobs(cfgs, outdirs)
        return [_finish(c, pathlib.Path(d), r, t0) for c, d, r in zip(cfgs, outdirs, all_results)]


def _finish(cfg: ExperimentConfig, outdir: pathlib.Path, results, t0: float) -> dict[str, Any]:
    summary = summarize(cfg, results)
    write_outputs(cfg, outdir, results, summary)
    first = next(iter(results.values()))
    info = {
        "seconds": {
            "chunks": first.seconds,
            "first_call_with_compile": first.compile_seconds,
            "total": time.perf_counter() - t0,
        },
        "environment": environment_info(),
        "execution": montecarlo.execution_config(cfg),
    }
    io.write_json(outdir / "run_info.json", info)
    log.info("wrote %s (%.1f s in all)", outdir, info["seconds"]["total"])
    return summary
