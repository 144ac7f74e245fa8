"""The plots of a sweep: statistics against each swept key.

``plots/<stat>__<key>.png`` draws a statistic of :data:`PLOT_STATS` against a swept
key with one line per condition, and ``plots/paired_<metric>__<key>.png`` a paired
difference (condition - reference) with one line per pair; each has one panel
per agent, titled by the task's output name. Nothing is averaged: every other
swept key that varies splits the lines too, unless that gives more than
:data:`MAX_LINES` lines, when only the jobs where each other key takes its most
common value are drawn (the title says so). The x axis is numeric when every
value of the key is a number (log scale when positive and spanning more than
:data:`LOG_SPAN`), and categorical otherwise (lists shown as JSON text). Each
condition keeps one colour in every plot of a report; a pair takes the colour of
the condition compared with the reference.

Figures are drawn on :class:`matplotlib.figure.Figure` objects that pyplot never
sees, so no global backend state is touched, and saved atomically.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import pathlib
import re
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from carx_jax.io import atomic_path
from carx_jax.report import swept
from carx_jax.report.jobs import Job, swept_keys
from carx_jax.report.table import Layout, paired_columns, stat_columns

__all__ = ["LOG_SPAN", "MAX_LINES", "PLOTS_DIR", "PLOT_STATS", "Plan", "condition_colors", "draw", "figures", "plan",
           "use_log", "write_plots"]

log = logging.getLogger(__name__)

PLOTS_DIR = "plots"
#: Statistics that get a plot against every swept key (those that some job has).
PLOT_STATS = ("mean_surprise", "mean_goal_nll", "final_error", "control_effort", "settled_share")
#: More lines than this in one panel and the plot keeps only the most common combination.
MAX_LINES = 8
#: A positive numeric axis spanning more than this factor is drawn on a log scale.
LOG_SPAN = 50.0
# matplotlib's tab10, written out so that a user's style sheet does not change the report's colours.
_PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
            "#bcbd22", "#17becf")
# (line style, marker) of the k-th combination of the other swept keys.
_STYLES = (("-", "o"), ("--", "s"), (":", "^"), ("-.", "D"))


def condition_colors(names: Iterable[str]) -> dict[str, str]:
    """The run figures' colour of each condition (:func:`carx_jax.plots.condition_colors`)."""
    from carx_jax.plots import condition_colors as colors

    return colors(list(dict.fromkeys(names)))


def use_log(xs: Sequence[float]) -> bool:
    """Whether a numeric axis over ``xs`` is drawn on a log scale."""
    return bool(xs) and min(xs) > 0 and max(xs) / min(xs) > LOG_SPAN


def _distinct(values: Iterable) -> list:
    return list(dict.fromkeys(values))


def _safe_name(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]", "_", key)


@dataclasses.dataclass
class Plan:
    """Which jobs one plot against ``key`` draws, and how they split into lines."""

    key: str
    jobs: list[Job]
    others: list[str]              # other swept keys that vary among ``jobs`` (one line per combination)
    note: str | None               # set when the jobs were cut down to the most common combination


def plan(jobs: Sequence[Job], key: str, keys: Sequence[str], lines_per_combo: int) -> Plan | None:
    """Jobs and line split of one plot against ``key``; None when ``key`` takes < 2 values.

    Every other varying key splits the lines. When that gives more than
    :data:`MAX_LINES` lines (``lines_per_combo`` per combination of the other keys),
    only the jobs where each other key takes its most common value are kept.
    """
    sel = [j for j in jobs if key in j.swept]
    if len(_distinct(j.group(key) for j in sel)) < 2:
        return None
    others = [k for k in keys if k != key and len(_distinct(j.group(k) for j in sel)) > 1]
    combos = _distinct(tuple(j.group(k) for k in others) for j in sel)
    note = None
    if others and lines_per_combo * len(combos) > MAX_LINES:
        modes = {k: Counter(j.group(k) for j in sel).most_common(1)[0][0] for k in others}
        sel = [j for j in sel if all(j.group(k) == v for k, v in modes.items())]
        note = "only jobs with " + ", ".join(f"{k}={'(unset)' if v is None else v}" for k, v in modes.items())
        note += " (most common values)"
        others = []
        if len(_distinct(j.group(key) for j in sel)) < 2:
            return None
    return Plan(key, sel, others, note)


@dataclasses.dataclass
class _Line:
    label: str
    color: str
    style: int                                                   # index into _STYLES
    points: dict[int, list[tuple[Any, Any, Any, Any]]] = dataclasses.field(default_factory=dict)
    # agent -> [(swept value, y, lo, hi), ...]


def _lines(p: Plan, rows_of: dict[str, list[dict]], cols: Sequence[str], colors: dict[str, str],
           paired: bool) -> list[_Line]:
    lines: dict[str, _Line] = {}
    combos: dict[tuple, int] = {}
    for job in p.jobs:
        combo = tuple(job.group(k) for k in p.others)
        style = combos.setdefault(combo, len(combos))
        shown = ", ".join(f"{k}={'(unset)' if v is None else v}" for k, v in zip(p.others, combo))
        for r in rows_of[job.name]:
            if r["agent"] is None or (paired and r[cols[0]] is None):
                continue
            name = f"{r['condition']} - {r['reference']}" if paired else str(r["condition"])
            label = f"{name}, {shown}" if shown else name
            line = lines.setdefault(label, _Line(label, colors.get(r["condition"], _PALETTE[0]), style))
            line.points.setdefault(r["agent"], []).append((job.swept[p.key], r[cols[0]], r[cols[1]], r[cols[2]]))
    return list(lines.values())


def _f(x: Any) -> float:
    return float(x) if swept.is_number(x) else math.nan


def _axis(values: Sequence[Any]) -> tuple[dict[str, float], bool, bool, list[str]]:
    """Position of each value (by its text), whether the axis is numeric and log, and the distinct texts."""
    texts = _distinct(swept.text(v) for v in values)
    by_text = {swept.text(v): v for v in values}
    numeric = all(swept.is_number(by_text[t]) for t in texts)
    if numeric:
        position = {t: float(by_text[t]) for t in texts}
        return position, True, use_log(list(position.values())), texts
    return {t: float(i) for i, t in enumerate(texts)}, False, False, texts


def _panel_titles(jobs: Sequence[Job], agents: Sequence[int]) -> list[str]:
    tasks = [j.summary.task for j in jobs if j.summary is not None and j.summary.task is not None]
    titles = []
    for a in agents:
        names = _distinct(t.outputs[a] for t in tasks if a < len(t.outputs))
        titles.append(" / ".join(names) if names else f"agent {a + 1}")
    return titles


def draw(lines: Sequence[_Line], key: str, ylabel: str, title: str, jobs: Sequence[Job],
         zero_line: bool) -> Figure | None:
    """One panel per agent, one errorbar line per entry of ``lines``; None if nothing is finite."""
    points = [pt for line in lines for pts in line.points.values() for pt in pts]
    if not any(math.isfinite(_f(pt[1])) for pt in points):
        return None
    position, numeric, log_x, texts = _axis([pt[0] for pt in points])
    agents = sorted({a for line in lines for a in line.points})

    n = len(agents)
    title_lines = title.count("\n") + 1
    # Fixed margins (in inches) instead of a layout engine: several times faster to save.
    width, height = 0.9 + 4.0 * n, 3.6 + 0.2 * title_lines
    fig = Figure(figsize=(width, height))
    fig.subplots_adjust(left=0.8 / width, right=1 - 0.15 / width, bottom=0.55 / height,
                        top=1 - (0.45 + 0.2 * title_lines) / height, wspace=0.9 / 4.0)
    axes = fig.subplots(1, n, squeeze=False)[0]
    for ax, agent, panel in zip(axes, agents, _panel_titles(jobs, agents)):
        for i, line in enumerate(lines):
            pts = sorted(line.points.get(agent, []), key=lambda pt: position[swept.text(pt[0])])
            if not pts:
                continue
            x = np.array([position[swept.text(pt[0])] for pt in pts])
            if not numeric and len(lines) > 1:  # dodge so that the error bars do not overlap
                x = x + 0.2 * (i / (len(lines) - 1) - 0.5)
            y, lo, hi = (np.array([_f(pt[k]) for pt in pts]) for k in (1, 2, 3))
            yerr = np.clip(np.vstack([y - lo, hi - y]), 0.0, None)  # NaN (no CI) stays NaN: no bar
            ls, marker = _STYLES[line.style % len(_STYLES)]
            ax.errorbar(x, y, yerr=yerr, color=line.color, ls=ls, marker=marker, ms=4, capsize=3, lw=1.2,
                        label=line.label)
        if zero_line:
            ax.axhline(0.0, color="0.4", lw=0.8, ls="--", zorder=0)
        if log_x:
            ax.set_xscale("log")
        if not numeric:
            ax.set_xticks([position[t] for t in texts], texts)
        ax.set_xlabel(key)
        ax.set_title(panel)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel(ylabel)
    if len(lines) > 1:
        axes[-1].legend(fontsize="small", frameon=False)
    fig.suptitle(title, fontsize="medium")
    return fig


def _save(fig: Figure, path: pathlib.Path) -> pathlib.Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    return path


def figures(jobs: Sequence[Job], table: Sequence[dict], lay: Layout) -> Iterator[tuple[str, Figure]]:
    """Every plot of the sweep as ``(file name, Figure)`` (see the module docstring), drawn lazily.

    Args:
        jobs: The sweep's jobs (failed ones are skipped).
        table: Their rows (:func:`carx_jax.report.table.rows`).
        lay: The table's layout.
    """
    ok = [j for j in jobs if j.ok]
    keys = swept_keys(ok)
    rows_of: dict[str, list[dict]] = {}
    for r in table:
        rows_of.setdefault(r["job"], []).append(r)
    colors = condition_colors(r["condition"] for r in table if r["condition"] is not None)
    stats = [s for s in PLOT_STATS if s in lay.metrics or s == "settled_share"]
    for key in keys:
        with_key = [r for j in ok if key in j.swept for r in rows_of[j.name] if r["condition"] is not None]
        n_conditions = len(_distinct(r["condition"] for r in with_key))
        refs = _distinct(r["reference"] for r in with_key if r["reference"] is not None)
        specs = [(s, stat_columns(s), False, s, n_conditions) for s in stats]
        for m in lay.paired:
            cols = paired_columns(m)
            n_pairs = len(_distinct((r["condition"], r["reference"]) for r in with_key if r[cols[0]] is not None))
            specs.append((f"paired_{m}", cols[:3], True, f"{m}: condition - reference", max(n_pairs, 1)))
        for name, cols, paired, ylabel, per_combo in specs:
            p = plan(ok, key, keys, per_combo)
            if p is None:
                log.debug("no plot %s against %s: fewer than 2 values", name, key)
                continue
            title = f"{name} vs {key} (95% CI)"
            if paired:  # diff = condition - reference, lower is better: > 0 favours the reference
                title = (f"paired {name[len('paired_'):]} vs {key} (95% CI; > 0: "
                         f"{' / '.join(map(str, refs)) or 'reference'} better)")
            if p.note:
                title += f"\n{p.note}"
            fig = draw(_lines(p, rows_of, cols, colors, paired), key, ylabel, title, p.jobs, zero_line=paired)
            if fig is None:
                log.debug("no plot %s against %s: no values", name, key)
                continue
            yield f"{name}__{_safe_name(key)}.png", fig


def write_plots(jobs: Sequence[Job], table: Sequence[dict], lay: Layout,
                plots_dir: pathlib.Path) -> list[pathlib.Path]:
    """Save every plot of :func:`figures` in ``plots_dir``; returns the files written."""
    return [_save(fig, plots_dir / name) for name, fig in figures(jobs, table, lay)]
