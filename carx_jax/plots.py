"""Paper figures (Section 4) for coupled vs. uncoupled EFE agents.

:func:`paper_figures` draws single episodes; :func:`mc_band_figures` and
:func:`paired_difference_figure` draw the Monte Carlo summaries (per-step mean
curves with 95% bands, and per-episode paired differences).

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
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from carx_jax.io import atomic_path
from carx_jax.stats import paired
from carx_jax.types import Trajectory

__all__ = ["mc_band_figures", "paired_difference_figure", "paper_figures", "save_figure"]

_FIELDS = Trajectory._fields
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


# ----------------------------------------------------------------------------- Monte Carlo figures

#: Per-step summary field -> (file stem, figure title, y label), in output order.
_MC_SPECS = (
    ("surprise", "mc_surprise",
     "Surprise  −log p(y_t | u_t): mean and 95% CI over episodes (lower is better)", "surprise"),
    ("goal_nll", "mc_goal_alignment",
     "Goal alignment  −log p(y_t | y*): mean and 95% CI over episodes (lower is better)", "goal NLL"),
    ("position", "mc_position", "Position: mean and 95% CI over episodes", "position"),
    ("control", "mc_control", "Control: mean and 95% CI over episodes", "control u"),
)
_CURVE_KEYS = ("mean", "ci95_lo", "ci95_hi")
_FIXED_COLORS = {"coupled": "tab:blue", "uncoupled": "tab:orange"}
# tab:green is the goal colour, so conditions never get it.
_SPARE_COLORS = ("tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
_HIST_COLOR = "0.6"
_MEAN_DIFF_COLOR = "tab:red"


def _check_fmt_dpi(fmt: str, dpi: int) -> None:
    if fmt not in _FORMATS:
        raise ValueError(f"unknown fmt {fmt!r}; expected one of {_FORMATS}")
    if not (isinstance(dpi, (int, float, np.number)) and dpi > 0):
        raise ValueError(f"dpi must be a positive number, got {dpi!r}")


def _condition_colors(names: Sequence[str]) -> dict[str, str]:
    """Fixed colours for coupled/uncoupled, the next unused tab colour for any other name."""
    colors = {n: _FIXED_COLORS[n] for n in names if n in _FIXED_COLORS}
    spare = [c for c in _SPARE_COLORS + tuple(_FIXED_COLORS.values()) if c not in colors.values()]
    i = 0
    for n in names:
        if n not in colors:
            colors[n] = spare[i % len(spare)]
            i += 1
    return colors


def _is_seq(x: Any) -> bool:
    return isinstance(x, (list, tuple, np.ndarray))


def _scalar(x: Any, where: str) -> float:
    """A JSON number as float; None and non-finite values become NaN."""
    if x is None:
        return np.nan
    if isinstance(x, (str, bytes)) or _is_seq(x) or isinstance(x, Mapping):
        raise ValueError(f"{where} must hold numbers or None, got {type(x).__name__} {x!r:.40}")
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{where} must hold numbers or None, got {x!r:.40}") from None
    return v if np.isfinite(v) else np.nan


def _curve(obj: Any, where: str) -> tuple[np.ndarray | None, int | None]:
    """A (T, A) nested list (None allowed for the whole, a row, or an entry) as a float array.

    Returns ``(array, steps)``: ``array`` is None when the number of agents cannot be
    told (the whole curve or every row is None); ``steps`` is None when the whole
    curve is None. Undefined entries become NaN.
    """
    if obj is None:
        return None, None
    if not _is_seq(obj):
        raise ValueError(f"{where} must be a (steps, agents) nested list, got {type(obj).__name__}")
    rows = list(obj)
    widths = {len(r) for r in rows if r is not None and _is_seq(r)}
    bad = [r for r in rows if r is not None and not _is_seq(r)]
    if bad:
        raise ValueError(f"{where} must be a (steps, agents) nested list; found a row {bad[0]!r:.40}")
    if len(widths) > 1:
        raise ValueError(f"{where} has rows of different lengths {sorted(widths)}")
    if not widths:
        return None, len(rows)
    width = widths.pop()
    out = np.full((len(rows), width), np.nan)
    for k, r in enumerate(rows):
        if r is not None:
            out[k] = [_scalar(v, where) for v in r]
    return out, len(rows)


def _mc_curves(summary: Mapping[str, Any]) -> tuple[dict[str, dict[str, Any]], int]:
    """Validates a summary and returns (condition -> {"label", field -> {key: (T, A)}}, agents)."""
    if not isinstance(summary, Mapping) or not isinstance(summary.get("conditions"), Mapping):
        raise ValueError("summary must be a mapping with a 'conditions' mapping (the engine's summary.json)")
    conditions = summary["conditions"]
    if not conditions:
        raise ValueError("summary['conditions'] is empty; need at least one condition")
    parsed: dict[str, dict[str, Any]] = {}
    widths: dict[str, int] = {}
    for name, cond in conditions.items():
        where = f"summary['conditions'][{name!r}]"
        if not isinstance(cond, Mapping):
            raise ValueError(f"{where} must be a mapping, got {type(cond).__name__}")
        counts = {}
        for key in ("episodes", "diverged"):
            v = cond.get(key)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{where}[{key!r}] must be a non-negative integer, got {v!r}")
            counts[key] = int(v)
        per_step = cond.get("per_step")
        if not isinstance(per_step, Mapping):
            raise ValueError(f"{where} has no 'per_step' mapping")
        fields: dict[str, Any] = {}
        for field, *_ in _MC_SPECS:
            curves = per_step.get(field)
            fw = f"{where}['per_step'][{field!r}]"
            if not isinstance(curves, Mapping):
                raise ValueError(f"{fw} is missing or not a mapping")
            got = {}
            for key in _CURVE_KEYS:
                if key not in curves:
                    raise ValueError(f"{fw} has no {key!r} entry")
                got[key] = _curve(curves[key], f"{fw}[{key!r}]")
            steps = {s for _, s in got.values() if s is not None}
            if len(steps) > 1:
                by_key = {k: s for k, (_, s) in got.items()}
                raise ValueError(f"{fw} entries have different numbers of steps: {by_key}")
            for key, (arr, _) in got.items():
                if arr is not None:
                    widths[f"{name}/{field}/{key}"] = arr.shape[1]
            fields[field] = (got, steps.pop() if steps else 0)
        label = f"{name} ({counts['episodes']} episodes, {counts['diverged']} diverged)"
        parsed[str(name)] = {"label": label, "fields": fields}
    by_condition: dict[str, set[int]] = {}
    for key, w in widths.items():
        by_condition.setdefault(key.split("/", 1)[0], set()).add(w)
    for name, ws in by_condition.items():
        if len(ws) > 1:
            bad = {k: w for k, w in widths.items() if k.startswith(f"{name}/")}
            raise ValueError(f"condition {name!r} has per-step curves with different numbers of agents: {bad}")
    n = {name: ws.pop() for name, ws in by_condition.items()}
    if len(set(n.values())) > 1:
        raise ValueError(f"conditions have different numbers of agents: {n}")
    if not n:
        raise ValueError("summary has no per-step values at all; cannot tell the number of agents")
    n_agents = next(iter(n.values()))
    if n_agents < 1:
        raise ValueError("per-step curves have zero agents")
    # Fill what was wholly undefined with NaN of the common shape.
    for cond in parsed.values():
        for field, (got, steps) in list(cond["fields"].items()):
            cond["fields"][field] = {
                key: arr if arr is not None else np.full((steps, n_agents), np.nan)
                for key, (arr, _) in got.items()
            }
    return parsed, n_agents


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


def mc_band_figures(summary: Mapping[str, Any], *, step_seconds: float, goal_mean: Sequence[float],
                    goal_var: Sequence[float], u_limits: tuple[float, float], outdir: str | os.PathLike,
                    fmt: str = "png", dpi: int = 150) -> list[pathlib.Path]:
    """Writes the four Monte Carlo per-step figures: mean curves with 95% bands.

    Each figure has one panel per agent (columns); every condition is overlaid in
    each panel as a mean line over a shaded 95% confidence band of that mean
    (coupled in blue, uncoupled in orange, other names in further tab colours).
    The legend names each condition with its episode and divergence counts.
    Position panels add the goal prior mean (dashed green) with a ±1 sd band;
    control panels add dotted lines at the control limits. Undefined values
    (None) are drawn as gaps.

    Args:
        summary: The engine's summary (summary.json) with
            ``summary["conditions"][name]`` holding ``episodes``, ``diverged`` and
            ``per_step[field]`` for field in ``surprise, goal_nll, position,
            control``, each ``{"mean", "ci95_lo", "ci95_hi"}`` as (steps, agents)
            nested lists in which a whole entry, a row or a value may be None.
            Step ``k`` (0-based) is at time ``(k + 1) * step_seconds``.
        step_seconds: Duration of one control step in seconds.
        goal_mean: Goal prior mean per agent.
        goal_var: Goal prior variance per agent.
        u_limits: (low, high) bounds of the control space.
        outdir: Output folder, created if missing.
        fmt: File format, one of "png", "pdf", "svg".
        dpi: Raster resolution.

    Returns:
        Paths of ``mc_surprise``, ``mc_goal_alignment``, ``mc_position`` and
        ``mc_control``, in that order.

    Raises:
        ValueError: Before anything is written, on an unknown ``fmt``, a bad
            ``dpi`` or ``step_seconds``, invalid ``u_limits``, a malformed
            summary, conditions or curves with different numbers of agents, or
            goal parameters not matching the number of agents.
    """
    _check_fmt_dpi(fmt, dpi)
    if not (isinstance(step_seconds, (int, float, np.number)) and np.isfinite(step_seconds) and step_seconds > 0):
        raise ValueError(f"step_seconds must be a positive number, got {step_seconds!r}")
    u_lo, u_hi = (float(v) for v in u_limits)
    if not u_lo < u_hi:
        raise ValueError(f"u_limits must be (low, high) with low < high, got {u_limits}")
    data, n_agents = _mc_curves(summary)
    g_mean = np.asarray(goal_mean, dtype=float).reshape(-1)
    g_var = np.asarray(goal_var, dtype=float).reshape(-1)
    for label, g in (("goal_mean", g_mean), ("goal_var", g_var)):
        if g.size != n_agents:
            raise ValueError(f"{label} has {g.size} entries but the summary has {n_agents} agents")
        if not np.all(np.isfinite(g)):
            raise ValueError(f"{label} must be finite, got {g.tolist()}")
    if np.any(g_var < 0):
        raise ValueError(f"goal_var must be non-negative, got {g_var.tolist()}")
    g_sd = np.sqrt(g_var)
    colors = _condition_colors(list(data))

    outdir = pathlib.Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    paths = []
    for field, stem, title, ylabel in _MC_SPECS:
        width = max(4.5 * n_agents + 0.5, 8.0)  # wide enough for the title with one agent
        fig = Figure(figsize=(width, 3.6), dpi=dpi, layout="constrained")
        axes = fig.subplots(1, n_agents, sharex=True, squeeze=False)[0]
        for a, ax in enumerate(axes):
            curves = [(colors[name], cond["fields"][field]) for name, cond in data.items()]
            for color, c in curves:  # every band first, so no band covers another condition's line
                _band(ax, (np.arange(len(c["ci95_lo"])) + 1) * step_seconds, c["ci95_lo"][:, a],
                      c["ci95_hi"][:, a], color)
            for color, c in curves:
                _gappy_line(ax, (np.arange(len(c["mean"])) + 1) * step_seconds, c["mean"][:, a], color)
            if field == "position":
                ax.axhspan(g_mean[a] - g_sd[a], g_mean[a] + g_sd[a], color=_GOAL_COLOR, alpha=0.12, lw=0,
                           zorder=0.5)
                ax.axhline(g_mean[a], color=_GOAL_COLOR, ls="--", lw=1.3, zorder=1.5)
            if field == "control":
                for u in (u_lo, u_hi):
                    ax.axhline(u, color="0.3", ls=":", lw=1.2)
            ax.set_title(f"agent {a + 1} (mass {a + 1})")
            ax.set_xlabel("time [s]")
            ax.grid(True, alpha=0.3)
        axes[0].set_ylabel(ylabel)
        handles: list[Any] = [(Patch(color=colors[n], alpha=0.25, lw=0), Line2D([], [], color=colors[n], lw=1.4))
                              for n in data]
        labels = [cond["label"] for cond in data.values()]
        if field == "position":
            handles.append((Patch(color=_GOAL_COLOR, alpha=0.12, lw=0),
                            Line2D([], [], color=_GOAL_COLOR, ls="--", lw=1.3)))
            labels.append("goal prior mean (±1 sd)")
        if field == "control":
            handles.append(Line2D([], [], color="0.3", ls=":", lw=1.2))
            labels.append(f"control limits [{u_lo:g}, {u_hi:g}]")
        fig.legend(handles, labels, loc="outside lower center", ncols=_legend_cols(labels, width),
                   fontsize="small", frameon=False)
        fig.suptitle(title)
        paths.append(save_figure(fig, outdir / f"{stem}.{fmt}"))
    return paths


def _per_episode(d: Any, which: str, metrics: Sequence[str]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Validates one condition's per-episode arrays; returns (finite (E,), metric -> (E, A))."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{which} must be a mapping metric -> (episodes, agents) array, got {type(d).__name__}")
    if "finite" not in d:
        raise ValueError(f"{which} has no 'finite' entry (episodes,) bool")
    finite = np.asarray(d["finite"])
    if finite.ndim != 1:
        raise ValueError(f"{which}['finite'] must be 1-D (episodes,), got shape {finite.shape}")
    out = {}
    for m in metrics:
        if m not in d:
            raise ValueError(f"{which} has no metric {m!r}; it has {sorted(k for k in d if k != 'finite')}")
        try:
            arr = np.asarray(d[m], dtype=float)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{which}[{m!r}] is not numeric: {e}") from None
        if arr.ndim != 2 or arr.shape[0] != finite.size:
            raise ValueError(f"{which}[{m!r}] must have shape (episodes={finite.size}, agents), got {arr.shape}")
        out[m] = arr
    return finite.astype(bool), out


def _hist_edges(d: np.ndarray) -> np.ndarray:
    """Bin edges for ``d`` (non-empty, finite): min(60, max(10, sqrt(n))) bins, one if all equal."""
    bins = int(min(60, max(10, round(np.sqrt(d.size)))))
    lo, hi = float(d.min()), float(d.max())
    scale = max(abs(lo), abs(hi))
    if hi - lo <= 16 * bins * np.spacing(scale):  # all equal (or too close to split): one centred bar
        c = lo / 2 + hi / 2
        w = 0.05 if scale == 0 else 0.05 * scale
        return np.array([c - w, c + w])
    f = np.linspace(0.0, 1.0, bins + 1)
    return lo * (1 - f) + hi * f  # never overflows, unlike lo + f * (hi - lo)


def _legend_cols(labels: Sequence[str], width: float) -> int:
    """How many legend entries fit side by side in ``width`` inches (small font, rough estimate)."""
    entry = 0.55 + 0.06 * max(len(s) for s in labels)
    return int(max(1, min(len(labels), width // entry)))


def _fmt_num(x: Any) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def paired_difference_figure(first: Mapping[str, Any], second: Mapping[str, Any], *,
                             names: tuple[str, str] = ("coupled", "uncoupled"),
                             metrics: Sequence[str] = ("mean_surprise", "mean_goal_nll", "final_error"),
                             outdir: str | os.PathLike, fmt: str = "png", dpi: int = 150) -> pathlib.Path:
    """Writes histograms of the per-episode paired differences ``second - first``.

    One row per metric and one column per agent. Episodes are paired by row
    (same seed and noise); episodes not finite in either condition, and pairs
    with a non-finite value, are left out. Lower is better for every metric, so
    a positive difference means ``first`` did better in that episode. Each panel
    shows the histogram, a dashed line at 0, a red line at the mean difference
    over its normal-theory 95% CI (``mean ± 1.959964 · sd / sqrt(n)``, shaded),
    and a text box with the mean difference, its CI and the share of episodes
    in which ``first`` did better (ties count as not better), as computed by
    :func:`carx_jax.stats.paired`, so they match the summary's paired block.

    Args:
        first: Metric -> (episodes, agents) per-episode values of the first
            condition, plus ``"finite"`` -> (episodes,) bool.
        second: The same for the second condition, on the same episodes.
        names: Display names of (first, second).
        metrics: Metrics to show, one row each, in order.
        outdir: Output folder, created if missing.
        fmt: File format, one of "png", "pdf", "svg".
        dpi: Raster resolution.

    Returns:
        Path of ``mc_paired_differences.<fmt>``.

    Raises:
        ValueError: Before anything is written, on an unknown ``fmt``, a bad
            ``dpi``, bad ``names`` or ``metrics``, a missing metric or
            ``finite`` entry, arrays that are not (episodes, agents), or
            conditions that differ in episodes or agents.
    """
    _check_fmt_dpi(fmt, dpi)
    if isinstance(names, str) or len(names) != 2 or not all(isinstance(n, str) and n for n in names):
        raise ValueError(f"names must be two non-empty strings (first, second), got {names!r}")
    if isinstance(metrics, str) or not metrics or not all(isinstance(m, str) for m in metrics):
        raise ValueError(f"metrics must be a non-empty sequence of metric names, got {metrics!r}")
    if len(set(metrics)) != len(metrics):
        raise ValueError(f"metrics has duplicates: {list(metrics)}")
    name_a, name_b = names
    fa, xa = _per_episode(first, f"first ({name_a!r})", metrics)
    fb, xb = _per_episode(second, f"second ({name_b!r})", metrics)
    if fa.size != fb.size:
        raise ValueError(f"cannot pair {name_a!r} ({fa.size} episodes) with {name_b!r} ({fb.size} episodes)")
    agents = {f"{w}[{m!r}]": x[m].shape[1] for w, x in ((name_a, xa), (name_b, xb)) for m in metrics}
    if len(set(agents.values())) != 1:
        raise ValueError(f"metrics have different numbers of agents: {agents}")
    n_agents = next(iter(agents.values()))
    if n_agents < 1:
        raise ValueError("per-episode arrays have zero agents")
    ok = fa & fb

    outdir = pathlib.Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    n_rows = len(metrics)
    fig = Figure(figsize=(max(4.3 * n_agents + 0.5, 7.5), 2.7 * n_rows + 1.0), dpi=dpi, layout="constrained")
    axes = fig.subplots(n_rows, n_agents, squeeze=False)
    for r, m in enumerate(metrics):
        for a in range(n_agents):
            ax = axes[r, a]
            va, vb = xa[m][ok, a], xb[m][ok, a]
            res = paired(va, vb)
            with np.errstate(over="ignore", invalid="ignore"):
                d = vb - va
            d = d[np.isfinite(d)]
            ax.set_title(f"{m} — agent {a + 1}")
            ax.grid(True, alpha=0.3)
            if r == n_rows - 1:
                ax.set_xlabel(f"{name_b} − {name_a}")
            if a == 0:
                ax.set_ylabel("episodes")
            if d.size == 0:
                ax.text(0.5, 0.5, f"no episodes finite in both\n({int(ok.sum())} of {fa.size} paired)",
                        transform=ax.transAxes, ha="center", va="center", color="0.3")
                ax.set_xticks([])
                ax.set_yticks([])
                continue
            counts, _, _ = ax.hist(d, bins=_hist_edges(d), color=_HIST_COLOR, edgecolor="white", lw=0.5)
            ax.set_ylim(0, max(float(np.max(counts)), 1.0) * 1.45)  # headroom for the text box
            ax.axvline(0.0, color="black", ls="--", lw=1.0)
            diff = res["diff"]
            lo, hi = diff["ci95"]
            if lo is not None and hi is not None:
                ax.axvspan(lo, hi, color=_MEAN_DIFF_COLOR, alpha=0.2, lw=0)
            if diff["mean"] is not None:
                ax.axvline(diff["mean"], color=_MEAN_DIFF_COLOR, lw=1.5)
            share = res["share_first_better"]
            ties = int(np.count_nonzero(d == 0))
            lines = [
                f"mean diff = {_fmt_num(diff['mean'])} [{_fmt_num(lo)}, {_fmt_num(hi)}]",
                f"{name_a} better in {'n/a' if share is None else f'{100 * share:.1f}%'} (n = {d.size})",
            ]
            if ties:
                lines.append(f"ties: {100 * ties / d.size:.1f}%")
            ax.text(0.02, 0.97, "\n".join(lines), transform=ax.transAxes, ha="left", va="top", fontsize="small",
                    bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9))
    handles = [Patch(color=_HIST_COLOR), Line2D([], [], color="black", ls="--", lw=1.0),
               (Patch(color=_MEAN_DIFF_COLOR, alpha=0.2, lw=0), Line2D([], [], color=_MEAN_DIFF_COLOR, lw=1.5))]
    labels = ["episodes", "no difference", "mean difference (95% CI)"]
    fig.legend(handles, labels, loc="outside lower center", ncols=3, fontsize="small", frameon=False)
    fig.suptitle(f"Per-episode paired differences, {name_b} − {name_a} (positive: {name_a} better)\n"
                 f"{int(ok.sum())} of {fa.size} episodes finite in both")
    return save_figure(fig, outdir / f"mc_paired_differences.{fmt}")
