"""The paper's single-episode figures (Section 4): one row per condition, one column per agent.

:func:`paper_figures` draws one kept episode of every condition: observations with
the one-step prediction band and the goal prior, controls, goal alignment and
surprise. Titles and labels come from the run's :class:`~carx_jax.summary.Task`
(output and input names, step time, goal, limits), never from a particular plant.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from carx_jax.plots.style import (
    GOAL_COLOR,
    PRED_COLOR,
    agent_label,
    as_field_mapping,
    check_fmt_dpi,
    check_task,
    condition_colors,
    finite_or_nan,
    no_motor,
    prepare_outdir,
    save_figure,
    step_times,
)
from carx_jax.summary import Task

__all__ = ["paper_figures"]

#: Fields every condition must have.
REQUIRED = ("y", "u", "goal_nll")
#: Fields drawn when a condition has them (a controller without a model has no prediction or surprise).
OPTIONAL = ("pred_mean", "pred_var", "surprise")

# Draws one panel: (axes, condition name, one episode's {field: (steps, width)}, agent index).
_PanelFn = Callable[[Axes, str, Mapping[str, np.ndarray], int], None]


def _episode(name: str, fields: Any, task: Task, episode: int) -> dict[str, np.ndarray]:
    """Checks one condition's kept trajectories; returns its ``episode`` as {field: (steps, width)}."""
    fields = as_field_mapping(fields, f"trajectories[{name!r}]")
    missing = [f for f in REQUIRED if f not in fields]
    if missing:
        raise ValueError(f"trajectories[{name!r}] has no field {missing[0]!r}; every condition needs {REQUIRED}, "
                         f"it has {sorted(fields)}")
    if "pred_var" in fields and "pred_mean" not in fields:
        raise ValueError(f"trajectories[{name!r}] has pred_var but no pred_mean")
    arrays = {}
    for f in REQUIRED + OPTIONAL:
        if f not in fields:
            continue
        try:
            arr = np.asarray(fields[f], dtype=float)
        except (TypeError, ValueError) as err:
            raise ValueError(f"trajectories[{name!r}][{f!r}] is not numeric: {err}") from None
        if arr.ndim != 3:
            raise ValueError(f"trajectories[{name!r}][{f!r}] must be (kept, steps, width), got shape {arr.shape}")
        width, what = (len(task.inputs), "inputs") if f == "u" else (len(task.outputs), "outputs")
        if arr.shape[2] != width:
            raise ValueError(f"trajectories[{name!r}][{f!r}] has width {arr.shape[2]} but the task has {width} "
                             f"{what}; shape {arr.shape}")
        arrays[f] = arr
    lead = {f: a.shape[:2] for f, a in arrays.items()}
    if len(set(lead.values())) != 1:
        raise ValueError(f"trajectories[{name!r}] fields differ in (kept, steps): {lead}")
    kept = arrays["y"].shape[0]
    if not 0 <= episode < kept:
        valid = f"0..{kept - 1}" if kept else "none (no episode kept)"
        raise ValueError(f"episode {episode} out of range for trajectories[{name!r}]: valid range is {valid}")
    return {f: finite_or_nan(a[episode]) for f, a in arrays.items()}


def _grid(rows: Mapping[str, Mapping[str, np.ndarray]], task: Task, *, suptitle: str, ylabel: str | None,
          panel: _PanelFn, dpi: float, legend: tuple[list, list] | None = None) -> Figure:
    """Lays out one panel per (condition row, agent column) and lets ``panel`` draw it."""
    n_rows, n_cols = len(rows), len(task.outputs)
    width = max(4.5 * n_cols + 0.5, 7.0)
    fig = Figure(figsize=(width, 2.6 * n_rows + 0.9), dpi=dpi, layout="constrained")
    axes = fig.subplots(n_rows, n_cols, sharex=True, sharey="col", squeeze=False)
    for r, (name, arrays) in enumerate(rows.items()):
        for a in range(n_cols):
            ax = axes[r, a]
            panel(ax, name, arrays, a)
            ax.set_title(f"{name} — {agent_label(task, a)}")
            ax.grid(True, alpha=0.3)
            if a == 0 and ylabel is not None:
                ax.set_ylabel(ylabel)
            if r == n_rows - 1:
                ax.set_xlabel("time [s]")
    if legend is not None:
        fig.legend(*legend, loc="outside lower center", ncols=len(legend[1]), fontsize="small", frameon=False)
    fig.suptitle(suptitle)
    return fig


def paper_figures(trajectories: Mapping[str, Any], *, task: Task, outdir: str | os.PathLike, episode: int = 0,
                  fmt: str = "png", dpi: float = 150) -> list[pathlib.Path]:
    """Writes the Section-4 figures of one kept episode of every condition.

    Each figure has one row per condition (in mapping order) and one column per
    agent (output ``task.outputs[i]``); step ``k`` (0-based) is drawn at time
    ``(k + 1) * task.step_seconds``. The figures, in this order:

    * ``observations``: the observations ``y``, the one-step prediction
      ``pred_mean ± sqrt(pred_var)`` (drawn at the step it predicts, for the
      conditions that have it) and the goal prior ``goal_mean ± sqrt(goal_var)``.
    * ``controls``: agent i's panel shows the control of the input it drives,
      ``u[:, task.drives[i]]``, between that input's limits (dotted); a passive
      agent's panel (``drives[i]`` None) says it has no motor.
    * ``goal_alignment``: ``goal_nll``, ``-log N(y_t; goal mean, goal var)``.
    * ``surprise``: only the conditions that have ``surprise``; not written when
      none has it.

    Non-finite values (a blow-up) are left as gaps.

    Args:
        trajectories: Condition name -> ``{field: array (kept, steps, width)}``
            (one condition's part of trajectories.npz; a
            :class:`carx_jax.Trajectory` works too). Every condition needs ``y``
            and ``goal_nll`` (width = outputs) and ``u`` (width = inputs);
            ``pred_mean``, ``pred_var`` and ``surprise`` (width = outputs) are
            drawn where present; other fields are ignored.
        task: The run's task: output and input names, ``drives``, limits, step
            time and goal prior.
        outdir: Output folder, created if missing.
        episode: Index of the kept episode to draw.
        fmt: File format, one of "png", "pdf", "svg".
        dpi: Raster resolution.

    Returns:
        The paths written, of ``observations``, ``controls``, ``goal_alignment``
        and (where any condition has surprise) ``surprise``, in that order.

    Raises:
        ValueError: Before anything is written, on an unknown ``fmt``, a bad
            ``dpi``, no conditions, an invalid task, a missing field, arrays that
            are not (kept, steps, width) or do not match the task's outputs and
            inputs, or an episode out of range.
    """
    check_fmt_dpi(fmt, dpi)
    if not isinstance(trajectories, Mapping):
        raise ValueError(f"trajectories must be a mapping condition -> {{field: array}}, got "
                         f"{type(trajectories).__name__}")
    if not trajectories:
        raise ValueError("trajectories is empty; need at least one condition")
    if isinstance(episode, bool) or not isinstance(episode, (int, np.integer)):
        raise ValueError(f"episode must be an integer, got {episode!r}")
    check_task(task)
    colors = condition_colors(list(trajectories))
    data = {name: _episode(name, fields, task, int(episode)) for name, fields in trajectories.items()}
    g_mean = np.asarray(task.goal_mean, dtype=float)
    g_sd = np.sqrt(np.asarray(task.goal_var, dtype=float))
    dt = task.step_seconds

    def observations(ax: Axes, name: str, d: Mapping[str, np.ndarray], a: int) -> None:
        ax.axhspan(g_mean[a] - g_sd[a], g_mean[a] + g_sd[a], color=GOAL_COLOR, alpha=0.2, lw=0)
        ax.axhline(g_mean[a], color=GOAL_COLOR, lw=1.5)
        if "pred_mean" in d:
            mu = d["pred_mean"][:, a]
            tp = step_times(len(mu), dt) + dt  # the prediction made at step k targets y[k+1]
            if "pred_var" in d:
                sd = np.sqrt(np.clip(d["pred_var"][:, a], 0.0, None))
                ax.fill_between(tp, mu - sd, mu + sd, color=PRED_COLOR, alpha=0.25, lw=0)
            ax.plot(tp, mu, color=PRED_COLOR, lw=1.5)
        y = d["y"][:, a]
        ax.scatter(step_times(len(y), dt), y, s=8, color="black", zorder=3)

    def controls(ax: Axes, name: str, d: Mapping[str, np.ndarray], a: int) -> None:
        j = task.drives[a]
        if j is None:
            no_motor(ax, a)
            return
        u = d["u"][:, j]
        ax.step(step_times(len(u), dt), u, where="post", color=colors[name], lw=1.2)
        lo, hi = float(task.u_min[j]), float(task.u_max[j])
        for v in (lo, hi):
            ax.axhline(v, color="0.3", ls=":", lw=1.0)
        # Pad the limits so controls sitting on a bound stay visible; widen if data leaves them.
        pad = 0.05 * (hi - lo) if hi > lo else 0.05 * max(abs(lo), 1.0)
        ax.set_ylim(min(np.nanmin(u, initial=lo), lo) - pad, max(np.nanmax(u, initial=hi), hi) + pad)
        ax.set_ylabel(f"{task.inputs[j]}")

    def series(field: str) -> _PanelFn:
        def draw(ax: Axes, name: str, d: Mapping[str, np.ndarray], a: int) -> None:
            v = d[field][:, a]
            ax.plot(step_times(len(v), dt), v, color=colors[name], lw=1.2)
        return draw

    has_pred = any("pred_mean" in d for d in data.values())
    obs_legend = ([Line2D([], [], ls="none", marker="o", ms=4, color="black")], ["observation y"])
    if has_pred:
        obs_legend[0].append((Patch(color=PRED_COLOR, alpha=0.25, lw=0), Line2D([], [], color=PRED_COLOR, lw=1.5)))
        obs_legend[1].append("one-step prediction (±1 sd)")
    obs_legend[0].append((Patch(color=GOAL_COLOR, alpha=0.2, lw=0), Line2D([], [], color=GOAL_COLOR, lw=1.5)))
    obs_legend[1].append("goal prior (±1 sd)")
    obs_title = "Observations, one-step predictions and goal prior" if has_pred else "Observations and goal prior"
    with_surprise = {n: d for n, d in data.items() if "surprise" in d}
    specs = [
        ("observations", data, obs_title, "observation y", observations, obs_legend),
        ("controls", data, "Controls (each agent's input; dotted: the input's limits)", None, controls, None),
        ("goal_alignment", data, "Goal alignment  −log p(y_t | y*)  (lower is better)", "goal NLL",
         series("goal_nll"), None),
    ]
    if with_surprise:
        specs.append(("surprise", with_surprise, "Surprise  −log p(y_t | u_t)  (lower is better)", "surprise",
                      series("surprise"), None))

    outdir = prepare_outdir(outdir)
    paths = []
    for stem, rows, title, ylabel, panel, legend in specs:
        fig = _grid(rows, task, suptitle=f"{title} — episode {episode}", ylabel=ylabel, panel=panel, dpi=dpi,
                    legend=legend)
        paths.append(save_figure(fig, outdir / f"{stem}.{fmt}"))
    return paths
