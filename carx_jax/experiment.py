"""Run an experiment's conditions on common noise and write its files (no Hydra here).

Files written to ``outdir`` (docs/configuration.md, "Output files"; :func:`carx_jax.load_run` reads them back):
  * ``summary.json``: the typed :class:`~carx_jax.summary.Summary` (config, per condition and
    agent the statistics with 95% CIs, per-step curves, the reference paired against every
    other condition); the same bytes for the same config; ``summary.md``, the same as tables;
  * ``standings.json`` and ``standings.md`` (two conditions or more): every condition's task
    score, final error and effort, paired against the reference (:mod:`carx_jax.standings`);
  * ``run_info.json``: wall and compile times, versions, device, precision, execution settings;
  * ``trajectories.npz``: the kept episodes' per-step fields as ``<condition>/<field>``
    (kept, steps, width), plus ``time`` (steps,) in seconds;
  * ``episodes.npz``: every episode's metrics as ``<condition>/<metric>``;
  * figures: one kept episode in the paper's layout, the Monte Carlo bands over time and
    the paired differences, and ``standings.<fmt>``;
  * ``mc_config.json`` and ``chunks/``: the resumable state (see :mod:`carx_jax.engine.runfolder`).

This module is what the CLI talks to: it also holds the checks the CLI runs before
Hydra makes a folder, and the process set-up.
"""

from __future__ import annotations

import logging
import os
import pathlib
import platform
import subprocess
import time
from typing import Any

import jax
import numpy as np

from carx_jax import io, montecarlo, plots, standings, stats
from carx_jax.config import ExperimentConfig
from carx_jax.engine import runfolder
from carx_jax.engine.process import enable_compile_cache, split_host_devices
from carx_jax.summary import Summary, Task

log = logging.getLogger(__name__)

RunFolderError = runfolder.RunFolderError


def prepare_process() -> None:
    """What the process needs before JAX starts its backend (one XLA device per CPU core)."""
    split_host_devices()


def compile_cache(setting: str) -> str | None:
    return enable_compile_cache(setting)


def check_folder(folder: str | os.PathLike, cfg: ExperimentConfig) -> str | None:
    """Why ``folder`` cannot take a run of ``cfg`` (another config's run, another process), or None."""
    folder = pathlib.Path(folder)
    runfolder.check(folder, cfg)  # raises RunFolderError for another config, or chunks of other code
    busy = io.folder_holder(folder)
    if busy:
        return f"{folder} is in use by another carx-jax run ({busy}); wait for it to finish or use another folder"
    return None


def check_sweep(cfgs: list[ExperimentConfig]) -> None:
    """ValueError unless the jobs of a vectorised sweep can share one compiled program."""
    montecarlo.vectorizable(cfgs)


def check_chunk(cfg: ExperimentConfig) -> None:
    """ValueError when a chunk of ``cfg`` cannot fit in the free memory (nothing is compiled)."""
    from carx_jax.engine.plan import check_chunk as check

    check(cfg)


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


def task_of(cfg: ExperimentConfig) -> Task:
    """The run's Task: the plant's signals, its limits and step time, and the goal."""
    sig = cfg.signals
    return Task(outputs=sig.outputs, inputs=sig.inputs, drives=sig.drives, u_min=sig.u_min, u_max=sig.u_max,
                step_seconds=sig.step_seconds, goal_mean=tuple(cfg.agent.goal_mean),
                goal_var=tuple(cfg.agent.goal_var))


def summarize(cfg: ExperimentConfig, results: dict[str, montecarlo.ConditionResult]) -> Summary:
    """summary.json's content: the result config and the statistics of every condition."""
    return stats.summarize(
        {c: (r.summaries, r.per_step) for c, r in results.items()},
        controllers={c: r.controller for c, r in results.items()},
        reference=cfg.reference,
        task=task_of(cfg),
        config=runfolder.result_config(cfg),
    )


def write_outputs(cfg: ExperimentConfig, outdir: pathlib.Path, results, summary: Summary) -> None:
    summary.save(outdir / "summary.json")
    with io.atomic_path(outdir / "summary.md") as tmp:
        tmp.write_text(stats.summary_markdown(summary, title=f"carx-jax: {cfg.episodes} episodes per condition"))
    if len(results) > 1:
        table = standings.standings({c: r.summaries for c, r in results.items()}, summary.reference, summary.task,
                                    {c: r.controller for c, r in results.items()})
        standings.write_files(outdir, table, summary.reference, f"Standings: {cfg.episodes} episodes per condition",
                              cfg.output.figure_format if cfg.output.figures else None)
    if cfg.output.trajectories:
        arrays = {f"{c}/{f}": v for c, r in results.items() for f, v in r.kept.items()}
        arrays["time"] = cfg.signals.step_seconds * np.arange(1, cfg.steps + 1)
        io.write_npz(outdir / "trajectories.npz", arrays)
    if cfg.output.episode_stats:
        arrays = {f"{c}/{k}": v for c, r in results.items() for k, v in r.summaries.items()}
        io.write_npz(outdir / "episodes.npz", arrays)
    if cfg.output.figures:
        common = dict(outdir=outdir, fmt=cfg.output.figure_format)
        plots.paper_figures({c: r.kept for c, r in results.items()}, task=summary.task,
                            episode=cfg.output.figure_episode, **common)
        plots.mc_band_figures(summary, **common)
        ref = summary.reference
        others = {c: r.summaries for c, r in results.items() if c != ref}
        if others:
            plots.paired_difference_figures(results[ref].summaries, others, reference_name=ref, task=summary.task,
                                            **common)


def run(cfg: ExperimentConfig, outdir: str | os.PathLike) -> Summary:
    """Run ``cfg`` (resumable in ``outdir``) and write its files there; returns the summary.

    The folder is owned for the whole call (:func:`carx_jax.engine.runfolder.session`):
    a second process on it is refused, and SIGINT/SIGTERM stop between chunks.
    """
    return run_sweep([cfg], [outdir], vectorize=False)[0]


def run_sweep(cfgs: list[ExperimentConfig], outdirs: list[str | os.PathLike], *, vectorize: bool = True
              ) -> list[Summary]:
    """``mc.vectorize_sweep``: every job in one vmapped run, each written to its own folder."""
    t0 = time.perf_counter()
    with runfolder.session(outdirs):
        all_results = montecarlo.run_in_session(cfgs, list(outdirs), vectorize=vectorize)
        return [_finish(c, pathlib.Path(d), r, t0) for c, d, r in zip(cfgs, outdirs, all_results)]


def _finish(cfg: ExperimentConfig, outdir: pathlib.Path, results, t0: float) -> Summary:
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
        "execution": runfolder.execution_config(cfg),
    }
    io.write_json(outdir / "run_info.json", info)
    log.info("wrote %s (%.1f s in all)", outdir, info["seconds"]["total"])
    return summary


__all__ = ["RunFolderError", "check_chunk", "check_folder", "check_sweep", "compile_cache", "environment_info",
           "prepare_process", "run", "run_sweep", "summarize", "task_of", "write_outputs"]
