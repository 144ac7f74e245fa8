"""Paper figures (Section 4) for coupled vs. uncoupled EFE agents.

Everything is drawn on :class:`matplotlib.figure.Figure` objects that are never
registered with pyplot, so no global GUI/backend state is touched: the module is
safe to use from tests, headless servers and worker processes.
"""

from __future__ import annotations

import os
import pathlib
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from carx_jax.io import atomic_path

__all__ = ["paper_figures", "save_figure"]

_FIELDS = ("y", "u", "z", "pred_mean", "pred_var", "surprise", "goal_nll")
_FORMATS = ("png", "pdf", "svg")
_PRED_COLOR = "tab:purple"
_GOAL_COLOR = "tab:green"

# Draws one panel: (axes, condition name, episode arrays {field: (steps, agents)}, agent index).
_PanelFn = Callable[[Axes, str, Mapping[str, np.ndarray], int], None]


def save_figure(fig: Figure, path: str | os.PathLike) -> pathlib.Path:
    """Saves a figure atomically.

    The figure is written to a temporary file in the destination folder and then
    moved into place with :func:`os.replace`, so readers (or a crash halfway
    through rendering) never see a truncated file.

    Args:
        fig: Figure to save. The output format is taken from ``path``'s suffix.
        path: Destination file; its parent folder is created if missing.

    Returns:
        The destination path.

    Raises:
        ValueError: If the suffix is not one of png, pdf, svg.
    """
    path = pathlib.Path(path)
    fmt = path.suffix.lstrip(".").lower()
    if fmt not in _FORMATS:
        raise ValueError(f"unsupported figure format {fmt!r} for {path}; use one of {_FORMATS}")
    # The temporary name carries no format, so give it explicitly.
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=fmt)
    return path


def _episode_arrays(name: str, traj: Any, episode: int) -> dict[str, np.ndarray]:
    """Extracts one episode of every field as float arrays of shape (steps, agents)."""
    arrays = {}
    for field in _FIELDS:
        if not hasattr(traj, field):
            raise ValueError(f"trajectory {name!r} has no field {field!r}")
        arr = np.asarray(getattr(traj, field), dtype=float)
        if arr.ndim != 3:
            raise ValueError(
                f"trajectory {name!r} field {field!r} must be (episodes, steps, agents), got shape {arr.shape}")
        arrays[field] = arr
    shapes = {f: a.shape for f, a in arrays.items()}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"trajectory {name!r} fields have inconsistent shapes: {shapes}")
    n_episodes = arrays["y"].shape[0]
    if not 0 <= episode < n_episodes:
        raise ValueError(
            f"episode {episode} out of range for trajectory {name!r}: valid range is 0..{n_episodes - 1}")
    # inf (e.g. a surprise blow-up) would wreck autoscaling; NaN just leaves a gap.
    return {f: np.where(np.isfinite(a[episode]), a[episode], np.nan) for f, a in arrays.items()}


def _grid(data: Mapping[str, Mapping[str, np.ndarray]], n_agents: int, *, suptitle: str,
          ylabel: str, panel: _PanelFn, dpi: int) -> Figure:
    """Lays out one panel per (condition row, agent column) and lets ``panel`` draw it."""
    n_rows = len(data)
    fig = Figure(figsize=(4.5 * n_agents + 0.5, 2.6 * n_rows + 0.6), dpi=dpi, layout="constrained")
    axes = fig.subplots(n_rows, n_agents, sharex=True, sharey="col", squeeze=False)
    for r, (name, arrays) in enumerate(data.items()):
        for a in range(n_agents):
            ax = axes[r, a]
            panel(ax, name, arrays, a)
            ax.set_title(f"{name} — agent {a + 1} (mass {a + 1})")
            ax.grid(True, alpha=0.3)
            if a == 0:
                ax.set_ylabel(ylabel)
            if r == n_rows - 1:
                ax.set_xlabel("time [s]")
    # One legend is enough: every panel uses the same artists.
    if axes[0, 0].get_legend_handles_labels()[0]:
        axes[0, 0].legend(loc="best", fontsize="small")
    fig.suptitle(suptitle)
    return fig


def paper_figures(trajectories: Mapping[str, Any], *, step_seconds: float, goal_mean: Sequence[float],
                  goal_var: Sequence[float], u_limits: tuple[float, float], outdir: str | os.PathLike,
                  episode: int = 0, fmt: str = "png", dpi: int = 150) -> list[pathlib.Path]:
    """Writes the four Section-4 figures for one episode.

    Each figure has one row per condition (in mapping order, normally coupled on
    top and uncoupled below) and one column per agent.

    Args:
        trajectories: Condition name -> trajectory with fields ``y, u, z, pred_mean,
            pred_var, surprise, goal_nll``, each shaped (episodes, steps, agents).
            Step ``k`` is at time ``(k + 1) * step_seconds``.
        step_seconds: Duration of one control step in seconds.
        goal_mean: Goal prior mean per agent.
        goal_var: Goal prior variance per agent.
        u_limits: (low, high) bounds of the control space, used for y limits.
        outdir: Output folder, created if missing.
        episode: Episode index to plot.
        fmt: File format, one of "png", "pdf", "svg".
        dpi: Raster resolution.

    Returns:
        Paths of ``observations``, ``controls``, ``goal_alignment`` and
        ``surprise`` figures, in that order.

    Raises:
        ValueError: On empty input, malformed or inconsistent trajectories, an
            out-of-range episode, goal parameters not matching the number of
            agents, invalid ``u_limits`` or an unknown ``fmt``.
    """
    if fmt not in _FORMATS:
        raise ValueError(f"unknown fmt {fmt!r}; expected one of {_FORMATS}")
    if not trajectories:
        raise ValueError("trajectories is empty; need at least one condition")
    if not step_seconds > 0:
        raise ValueError(f"step_seconds must be positive, got {step_seconds}")
    u_lo, u_hi = (float(v) for v in u_limits)
    if not u_lo < u_hi:
        raise ValueError(f"u_limits must be (low, high) with low < high, got {u_limits}")

    data = {name: _episode_arrays(name, traj, episode) for name, traj in trajectories.items()}
    agents = {name: arrays["y"].shape[1] for name, arrays in data.items()}
    if len(set(agents.values())) != 1:
        raise ValueError(f"conditions have different numbers of agents: {agents}")
    n_agents = next(iter(agents.values()))
    g_mean = np.asarray(goal_mean, dtype=float).reshape(-1)
    g_sd = np.sqrt(np.asarray(goal_var, dtype=float).reshape(-1))
    for label, g in (("goal_mean", g_mean), ("goal_var", g_sd)):
        if g.size != n_agents:
            raise ValueError(f"{label} has {g.size} entries but trajectories have {n_agents} agents")

    def times(n: int, shift: int = 0) -> np.ndarray:
        return (np.arange(n) + 1 + shift) * step_seconds

    def observations(ax: Axes, name: str, d: Mapping[str, np.ndarray], a: int) -> None:
        y, mu = d["y"][:, a], d["pred_mean"][:, a]
        sd = np.sqrt(np.clip(d["pred_var"][:, a], 0.0, None))
        # The prediction made at step k targets y[k+1], so it belongs at t_{k+1}.
        tp = times(len(mu), shift=1)
        ax.axhspan(g_mean[a] - g_sd[a], g_mean[a] + g_sd[a], color=_GOAL_COLOR, alpha=0.2, lw=0)
        ax.axhline(g_mean[a], color=_GOAL_COLOR, lw=1.5, label="goal prior (±1 sd)")
        ax.fill_between(tp, mu - sd, mu + sd, color=_PRED_COLOR, alpha=0.25, lw=0)
        ax.plot(tp, mu, color=_PRED_COLOR, lw=1.5, label="one-step prediction (±1 sd)")
        ax.scatter(times(len(y)), y, s=8, color="black", zorder=3, label="observation")

    def controls(ax: Axes, name: str, d: Mapping[str, np.ndarray], a: int) -> None:
        u = d["u"][:, a]
        ax.step(times(len(u)), u, where="post", color="tab:blue", lw=1.2)
        # Pad the limits so controls sitting on a bound stay visible; widen if data leaves them.
        pad = 0.05 * (u_hi - u_lo)
        lo, hi = np.nanmin(u, initial=u_lo), np.nanmax(u, initial=u_hi)
        ax.set_ylim(min(lo, u_lo) - pad, max(hi, u_hi) + pad)

    def series(field: str, color: str) -> _PanelFn:
        def draw(ax: Axes, name: str, d: Mapping[str, np.ndarray], a: int) -> None:
            v = d[field][:, a]
            ax.plot(times(len(v)), v, color=color, lw=1.2)
        return draw

    specs = [
        ("observations", "Observations, one-step predictions and goal prior", "position", observations),
        ("controls", "Controls", "control u", controls),
        ("goal_alignment", "Goal alignment  −log p(y_t | y*)  (lower is better)", "goal NLL",
         series("goal_nll", "tab:green")),
        ("surprise", "Surprise  −log p(y_t | u_t)  (lower is better)", "surprise",
         series("surprise", "tab:red")),
    ]
    outdir = pathlib.Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    paths = []
    for stem, title, ylabel, panel in specs:
        fig = _grid(data, n_agents, suptitle=f"{title} — episode {episode}", ylabel=ylabel,
                    panel=panel, dpi=dpi)
        paths.append(save_figure(fig, outdir / f"{stem}.{fmt}"))
    return paths
