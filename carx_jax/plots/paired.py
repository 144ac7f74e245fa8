"""Monte Carlo figures of paired episodes: the reference condition against each other one.

:func:`paired_difference_figures` draws, for every other condition, histograms of
the per-episode differences ``other - reference`` (same seeds, same noise) per
metric and agent, with the statistics of :func:`carx_jax.stats.paired`, so the
numbers on the figure are those of summary.json's paired block.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from carx_jax.plots.style import check_fmt_dpi, check_task, prepare_outdir, safe_name, save_figure
from carx_jax.stats import paired
from carx_jax.summary import Task

__all__ = ["DEFAULT_METRICS", "paired_difference_figures"]

#: Metrics compared by default (those of them both conditions have), one row each.
DEFAULT_METRICS: tuple[str, ...] = ("mean_surprise", "mean_goal_nll", "final_error", "control_effort")
#: Metrics of the input an agent drives: meaningless for a passive agent.
CONTROL_METRICS: tuple[str, ...] = ("final_control", "control_effort")
_HIST_COLOR = "0.6"
_MEAN_DIFF_COLOR = "tab:red"


def _per_episode(d: Any, which: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Checks one condition's per-episode arrays; returns (finite (E,), metric -> (E, A))."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{which} must be a mapping metric -> (episodes, agents) array, got {type(d).__name__}")
    if "finite" not in d:
        raise ValueError(f"{which} has no 'finite' entry (episodes,) bool")
    finite = np.asarray(d["finite"])
    if finite.ndim != 1:
        raise ValueError(f"{which}['finite'] must be 1-D (episodes,), got shape {finite.shape}")
    out = {}
    for m, v in d.items():
        if m == "finite":
            continue
        try:
            arr = np.asarray(v, dtype=float)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{which}[{m!r}] is not numeric: {e}") from None
        if arr.ndim != 2 or arr.shape[0] != finite.size:
            raise ValueError(f"{which}[{m!r}] must have shape (episodes={finite.size}, agents), got {arr.shape}")
        out[m] = arr
    agents = {m: a.shape[1] for m, a in out.items()}
    if len(set(agents.values())) > 1:
        raise ValueError(f"{which}: metrics have different numbers of agents: {agents}")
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


def _fmt_num(x: Any) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def _note(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.3")
    ax.set_xticks([])
    ax.set_yticks([])


def _figure(ref: str, other: str, fa: np.ndarray, xa: Mapping[str, np.ndarray], fb: np.ndarray,
            xb: Mapping[str, np.ndarray], metrics: Sequence[str], task: Task | None, dpi: float) -> Figure:
    ok = fa & fb
    n_agents = next(iter(xa.values())).shape[1]
    n_rows = len(metrics)
    fig = Figure(figsize=(max(4.3 * n_agents + 0.5, 7.5), 2.7 * n_rows + 1.1), dpi=dpi, layout="constrained")
    axes = fig.subplots(n_rows, n_agents, squeeze=False)
    for r, m in enumerate(metrics):
        for a in range(n_agents):
            ax = axes[r, a]
            ax.set_title(f"{m} — agent {a + 1}" + ("" if task is None else f" ({task.outputs[a]})"))
            ax.grid(True, alpha=0.3)
            if r == n_rows - 1:
                ax.set_xlabel(f"{other} − {ref}")
            if a == 0:
                ax.set_ylabel("episodes")
            if task is not None and m in CONTROL_METRICS and task.drives[a] is None:
                _note(ax, f"agent {a + 1} is passive:\nno control to compare")
                continue
            va, vb = xa[m][ok, a], xb[m][ok, a]
            res = paired(va, vb)
            with np.errstate(over="ignore", invalid="ignore"):
                d = vb - va
            d = d[np.isfinite(d)]
            if d.size == 0:
                _note(ax, f"no episodes finite in both\n({int(ok.sum())} of {fa.size} paired)")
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
                f"{ref} better in {'n/a' if share is None else f'{100 * share:.1f}%'} (n = {d.size})",
            ]
            if ties:
                lines.append(f"ties: {100 * ties / d.size:.1f}%")
            ax.text(0.02, 0.97, "\n".join(lines), transform=ax.transAxes, ha="left", va="top", fontsize="small",
                    bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9))
    handles = [Patch(color=_HIST_COLOR), Line2D([], [], color="black", ls="--", lw=1.0),
               (Patch(color=_MEAN_DIFF_COLOR, alpha=0.2, lw=0), Line2D([], [], color=_MEAN_DIFF_COLOR, lw=1.5))]
    labels = ["episodes", "no difference", "mean difference (95% CI)"]
    fig.legend(handles, labels, loc="outside lower center", ncols=3, fontsize="small", frameon=False)
    fig.suptitle(f"Per-episode paired differences, {other} − {ref} (positive: {ref} better)\n"
                 f"{int(ok.sum())} of {fa.size} episodes finite in both")
    return fig


def paired_difference_figures(reference_summaries: Mapping[str, Any], others: Mapping[str, Mapping[str, Any]], *,
                              reference_name: str, metrics: Sequence[str] | None = None,
                              outdir: str | os.PathLike, fmt: str = "png", dpi: float = 150,
                              task: Task | None = None) -> list[pathlib.Path]:
    """Writes histograms of the per-episode paired differences ``other - reference``.

    One figure per other condition (in mapping order), one row per metric and
    one column per agent. Episodes are paired by index (same seed and noise);
    episodes not finite in either condition, and pairs with a non-finite value,
    are left out. Lower is better for every metric, so a positive difference
    means the reference did better in that episode. Each panel shows the
    histogram, a dashed line at 0, a red line at the mean difference over its
    normal-theory 95% CI (shaded), and a text box with the mean difference,
    its CI and the share of episodes in which the reference did better (ties
    count as not better), all from :func:`carx_jax.stats.paired`, so they match
    summary.json. A pair shows the requested metrics that both conditions have.

    File names: with exactly one other condition, ``mc_paired_differences.<fmt>``;
    with several, ``mc_paired_<other>.<fmt>`` per other condition, where any
    character of the name other than letters, digits and ``._+-`` becomes ``_``.

    Args:
        reference_summaries: The reference condition's per-episode metrics,
            ``{metric: (episodes, agents)}`` plus ``"finite"`` (episodes,) bool
            (one condition's part of episodes.npz).
        others: Condition name -> the same for every condition paired with the
            reference, on the same episodes.
        reference_name: The reference condition's name.
        metrics: Metrics to compare, one row each, in order; each pair shows
            those of them both conditions have. None: :data:`DEFAULT_METRICS`.
        outdir: Output folder, created if missing.
        fmt: File format, one of "png", "pdf", "svg".
        dpi: Raster resolution.
        task: The run's task, if known: columns are titled with its output names
            and the control metrics of a passive agent are marked as such.

    Returns:
        The paths written, one per other condition, in mapping order.

    Raises:
        ValueError: Before anything is written, on an unknown ``fmt``, a bad
            ``dpi``, bad names or ``metrics``, no other condition, the
            reference among ``others``, a missing ``finite`` entry, arrays that
            are not (episodes, agents), conditions that differ in episodes or
            agents, a requested metric that no pair has, a pair with no metric
            in common, or two names that give the same file name.
    """
    check_fmt_dpi(fmt, dpi)
    if not isinstance(reference_name, str) or not reference_name:
        raise ValueError(f"reference_name must be a non-empty string, got {reference_name!r}")
    if not isinstance(others, Mapping) or not others:
        raise ValueError("others must be a non-empty mapping condition -> per-episode metrics")
    for name in others:
        if not isinstance(name, str) or not name:
            raise ValueError(f"condition names must be non-empty strings, got {name!r}")
    if reference_name in others:
        raise ValueError(f"the reference {reference_name!r} is among others ({list(others)}); pair it with the rest")
    if metrics is None:
        metrics = DEFAULT_METRICS
    elif isinstance(metrics, str) or not metrics or not all(isinstance(m, str) and m for m in metrics):
        raise ValueError(f"metrics must be a non-empty sequence of metric names, got {metrics!r}")
    if len(set(metrics)) != len(metrics):
        raise ValueError(f"metrics has duplicates: {list(metrics)}")
    fa, xa = _per_episode(reference_summaries, f"the reference {reference_name!r}")
    parsed = {name: _per_episode(d, f"condition {name!r}") for name, d in others.items()}
    plans = {}
    for name, (fb, xb) in parsed.items():
        if fb.size != fa.size:
            raise ValueError(f"cannot pair {reference_name!r} ({fa.size} episodes) with {name!r} ({fb.size} episodes)")
        shown = [m for m in metrics if m in xa and m in xb]
        if not shown:
            raise ValueError(f"{reference_name!r} and {name!r} have none of the metrics {list(metrics)} in common "
                             f"({reference_name!r}: {sorted(xa)}; {name!r}: {sorted(xb)})")
        agents = {w: x[shown[0]].shape[1] for w, x in ((reference_name, xa), (name, xb))}
        if len(set(agents.values())) != 1 or min(agents.values()) < 1:
            raise ValueError(f"cannot pair conditions with different (or zero) numbers of agents: {agents}")
        plans[name] = shown
    if metrics is not DEFAULT_METRICS:
        unused = [m for m in metrics if not any(m in shown for shown in plans.values())]
        if unused:
            raise ValueError(f"no pair has the metric {unused[0]!r}; the reference has {sorted(xa)}")
    if task is not None:
        check_task(task, next(iter(xa.values())).shape[1])
    stems = ({next(iter(others)): "mc_paired_differences"} if len(others) == 1
             else {name: f"mc_paired_{safe_name(name)}" for name in others})
    by_stem: dict[str, list[str]] = {}
    for name, stem in stems.items():
        by_stem.setdefault(stem, []).append(name)
    for stem, names in by_stem.items():
        if len(names) > 1:
            raise ValueError(f"conditions {names} would all be written to {stem}.{fmt}; rename one of them")

    outdir = prepare_outdir(outdir)
    paths = []
    for name, shown in plans.items():
        fb, xb = parsed[name]
        fig = _figure(reference_name, name, fa, xa, fb, xb, shown, task, dpi)
        paths.append(save_figure(fig, outdir / f"{stems[name]}.{fmt}"))
    return paths
