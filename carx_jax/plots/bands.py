"""Monte Carlo figures over time: each condition's per-step mean with its 95% band.

:func:`mc_band_figures` reads a :class:`~carx_jax.summary.Summary` and writes one
figure per per-step field any condition has (``surprise``, ``goal_nll``,
``position``, ``control``, then whatever else a controller summarises), one panel
per agent, every condition that has the field overlaid.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Mapping
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from carx_jax.plots.style import (
    GOAL_COLOR,
    agent_label,
    check_fmt_dpi,
    check_task,
    condition_colors,
    legend_cols,
    no_motor,
    prepare_outdir,
    safe_name,
    save_figure,
    step_times,
)
from carx_jax.summary import Curve, Summary, Task

__all__ = ["mc_band_figures"]

#: Known per-step fields -> (file stem, title, y label, lower is better), in drawing order.
KNOWN_FIELDS: dict[str, tuple[str, str, str, bool]] = {
    "surprise": ("mc_surprise", "Surprise  −log p(y_t | u_t)", "surprise", True),
    "goal_nll": ("mc_goal_alignment", "Goal alignment  −log p(y_t | y*)", "goal NLL", True),
    "position": ("mc_position", "True output", "true output", False),
    "control": ("mc_control", "Control", "control u", False),
}
_LIMIT_STYLE = dict(color="0.3", ls=":", lw=1.2)


def _as_summary(summary: Any) -> Summary:
    if isinstance(summary, Mapping):  # summary.json as loaded: checked once by Summary.from_json
        summary = Summary.from_json(summary)
    if not isinstance(summary, Summary):
        raise ValueError(f"summary must be a carx_jax.summary.Summary (or its JSON form), got "
                         f"{type(summary).__name__}")
    if not summary.conditions:
        raise ValueError("summary has no conditions; need at least one")
    return summary


def _fields(summary: Summary) -> list[str]:
    """The per-step fields any condition has: the known ones in their order, then the rest as they come."""
    seen: dict[str, None] = {}
    for cond in summary.conditions.values():
        seen.update(dict.fromkeys(cond.per_step))
    return [f for f in KNOWN_FIELDS if f in seen] + [f for f in seen if f not in KNOWN_FIELDS]


def _check_curve(curve: Any, where: str, width: int, what: str) -> None:
    if not isinstance(curve, Curve):
        raise ValueError(f"{where} must be a carx_jax.summary.Curve, got {type(curve).__name__}")
    shapes = {k: np.shape(getattr(curve, k)) for k in ("mean", "ci95_lo", "ci95_hi")}
    if len(set(shapes.values())) != 1 or len(shapes["mean"]) != 2:
        raise ValueError(f"{where}: mean, ci95_lo and ci95_hi must be (steps, width) arrays of one shape, "
                         f"got {shapes}")
    steps, got = shapes["mean"]
    if steps and got != width:
        raise ValueError(f"{where} has width {got} but the task has {width} {what}")


def _isolated(ok: np.ndarray) -> np.ndarray:
    """Entries of ``ok`` whose neighbours are both False (a line through them draws nothing)."""
    prev = np.concatenate([[False], ok[:-1]])
    nxt = np.concatenate([ok[1:], [False]])
    return ok & ~prev & ~nxt


def _band(ax: Axes, t: np.ndarray, lo: np.ndarray, hi: np.ndarray, color: str) -> None:
    """A shaded band; NaN leaves gaps, a lone defined step still shows as a bar."""
    ok = np.isfinite(lo) & np.isfinite(hi)
    if ok.any():
        ax.fill_between(t, np.where(ok, lo, 0.0), np.where(ok, hi, 0.0), where=ok, color=color, alpha=0.25, lw=0)
        lone = _isolated(ok)
        if lone.any():
            ax.vlines(t[lone], lo[lone], hi[lone], color=color, alpha=0.35, lw=3)


def _gappy_line(ax: Axes, t: np.ndarray, y: np.ndarray, color: str) -> None:
    """A line; NaN leaves gaps, a lone defined step still shows as a dot."""
    ok = np.isfinite(y)
    if ok.any():
        ax.plot(t, y, color=color, lw=1.4)
        lone = _isolated(ok)
        if lone.any():
            ax.plot(t[lone], y[lone], ls="none", marker="o", ms=3, color=color)


def _figure(summary: Summary, task: Task, field: str, colors: Mapping[str, str], *, timed: bool,
            dpi: float) -> Figure:
    _, head, ylabel, lower = KNOWN_FIELDS.get(field, (None, field, field, False))
    n = len(task.outputs)
    width = max(4.5 * n + 0.5, 8.0)  # wide enough for the title with one agent
    fig = Figure(figsize=(width, 3.8), dpi=dpi, layout="constrained")
    axes = fig.subplots(1, n, sharex=True, squeeze=False)[0]
    have = {name: c for name, c in summary.conditions.items() if field in c.per_step}
    dt = task.step_seconds if timed else 1.0
    for a, ax in enumerate(axes):
        col = task.drives[a] if field == "control" else a
        ax.set_title(agent_label(task, a) if field != "control" or col is None
                     else f"{agent_label(task, a)}: {task.inputs[col]}")
        ax.set_xlabel("time [s]" if timed else "step")
        ax.grid(True, alpha=0.3)
        if col is None:
            no_motor(ax, a)
            continue
        curves = [(colors[name], c.per_step[field]) for name, c in have.items() if c.per_step[field].steps]
        for color, c in curves:  # every band first, so no band covers another condition's line
            _band(ax, step_times(c.steps, dt), c.ci95_lo[:, col], c.ci95_hi[:, col], color)
        for color, c in curves:
            _gappy_line(ax, step_times(c.steps, dt), c.mean[:, col], color)
        if field == "position":
            sd = float(np.sqrt(task.goal_var[a]))
            ax.axhspan(task.goal_mean[a] - sd, task.goal_mean[a] + sd, color=GOAL_COLOR, alpha=0.12, lw=0, zorder=0.5)
            ax.axhline(task.goal_mean[a], color=GOAL_COLOR, ls="--", lw=1.3, zorder=1.5)
        if field == "control":
            for v in (task.u_min[col], task.u_max[col]):
                ax.axhline(v, **_LIMIT_STYLE)
    axes[0].set_ylabel(ylabel)

    handles: list[Any] = [(Patch(color=colors[n], alpha=0.25, lw=0), Line2D([], [], color=colors[n], lw=1.4))
                          for n in have]
    labels = [f"{name} ({c.controller}, {c.episodes} episodes, {c.diverged} diverged)" for name, c in have.items()]
    if field == "position":
        handles.append((Patch(color=GOAL_COLOR, alpha=0.12, lw=0), Line2D([], [], color=GOAL_COLOR, ls="--", lw=1.3)))
        labels.append("goal prior mean (±1 sd)")
    if field == "control":
        limits = {(task.u_min[j], task.u_max[j]) for j in task.drives if j is not None}
        handles.append(Line2D([], [], **_LIMIT_STYLE))
        labels.append(f"input limits [{min(limits)[0]:g}, {min(limits)[1]:g}]" if len(limits) == 1
                      else "input limits")
    fig.legend(handles, labels, loc="outside lower center", ncols=legend_cols(labels, width), fontsize="small",
               frameon=False)
    fig.suptitle(f"{head}: mean and 95% CI over episodes{' (lower is better)' if lower else ''}")
    return fig


def mc_band_figures(summary: Summary, *, outdir: str | os.PathLike, fmt: str = "png",
                    dpi: float = 150) -> list[pathlib.Path]:
    """Writes the Monte Carlo per-step figures: mean curves over their 95% bands.

    One figure per per-step field that any condition has, in the order
    ``surprise``, ``goal_nll``, ``position``, ``control``, then any other field
    in the order the conditions list them. Each figure has one panel per agent;
    every condition that has the field is overlaid as its mean line over the
    shaded 95% confidence band of that mean, in :func:`condition_colors`. The
    legend names each condition with its controller, episode and diverged
    counts. ``position`` panels add the goal prior mean (dashed green, ±1 sd
    band); the ``control`` field's columns are inputs, so agent i's panel shows
    input ``task.drives[i]`` with that input's limits (dotted), and a passive
    agent's panel says it has no motor. Undefined values (NaN) are gaps.

    Step ``k`` (0-based) is drawn at ``(k + 1) * task.step_seconds`` seconds,
    with ``summary.task``; a summary without a task (format 1) uses
    ``Task.default(summary.n_agents)`` and counts steps instead of seconds.

    File stems: ``mc_surprise``, ``mc_goal_alignment``, ``mc_position``,
    ``mc_control`` for the four known fields, ``mc_<field>`` for any other
    (characters other than letters, digits and ``._+-`` become ``_``).

    Args:
        summary: The run's :class:`~carx_jax.summary.Summary` (a summary.json
            mapping is read with :meth:`Summary.from_json`).
        outdir: Output folder, created if missing.
        fmt: File format, one of "png", "pdf", "svg".
        dpi: Raster resolution.

    Returns:
        The paths written, in the field order above (empty when no condition
        has a per-step field).

    Raises:
        ValueError: Before anything is written, on an unknown ``fmt``, a bad
            ``dpi``, a summary without conditions, conditions with different
            numbers of agents, an invalid task, or a curve whose arrays differ
            in shape or whose width is not the task's outputs (inputs for
            ``control``).
    """
    check_fmt_dpi(fmt, dpi)
    summary = _as_summary(summary)
    n_agents = summary.n_agents
    task = check_task(summary.task if summary.task is not None else Task.default(n_agents), n_agents)
    fields = _fields(summary)
    for name, cond in summary.conditions.items():
        for field, curve in cond.per_step.items():
            width, what = (len(task.inputs), "inputs") if field == "control" else (len(task.outputs), "outputs")
            _check_curve(curve, f"summary.conditions[{name!r}].per_step[{field!r}]", width, what)
    stems = {f: KNOWN_FIELDS[f][0] if f in KNOWN_FIELDS else f"mc_{safe_name(f)}" for f in fields}
    clash = [f for f in fields if list(stems.values()).count(stems[f]) > 1]
    if clash:
        raise ValueError(f"per-step fields {clash} would all be written to {stems[clash[0]]}.{fmt}")
    colors = condition_colors(list(summary.conditions))

    outdir = prepare_outdir(outdir)
    paths = []
    for field in fields:
        fig = _figure(summary, task, field, colors, timed=summary.task is not None, dpi=dpi)
        paths.append(save_figure(fig, outdir / f"{stems[field]}.{fmt}"))
    return paths
