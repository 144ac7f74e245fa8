"""The standings figure: every condition's task score and its share of episodes beating the reference."""

from __future__ import annotations

import os
import pathlib
from collections.abc import Sequence

from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter

from carx_jax.plots.style import (
    check_fmt_dpi,
    condition_colors,
    prepare_outdir,
    save_figure,
)
from carx_jax.standings import SCORE, Standing

__all__ = ["standings_figure"]


def _interval(stat: dict | None, key: str = "mean") -> tuple[float, float, float] | None:
    if stat is None or stat.get(key) is None or None in stat["ci95"]:
        return None
    lo, hi = stat["ci95"]
    return stat[key], stat[key] - lo, hi - stat[key]


def standings_figure(rows: Sequence[Standing], reference: str, outdir: str | os.PathLike, fmt: str = "png",
                     dpi: float = 150.0, title: str | None = None) -> pathlib.Path:
    """Writes ``standings.<fmt>``: two panels, conditions sorted by their mean task score (best on top).

    Left: the mean task score with its 95% CI (the reference's as a dashed line). Right: the share of
    episodes in which the condition beats the reference, with its Wilson 95% CI (0.5 dotted).
    """
    check_fmt_dpi(fmt, dpi)
    if not rows:
        raise ValueError("no conditions to draw")
    order = sorted(rows, key=lambda r: (r.score["mean"] is None, -(r.score["mean"] or 0.0)))
    colors = condition_colors([r.condition for r in rows])
    fig = Figure(figsize=(10.5, 0.42 * len(order) + 1.6), dpi=dpi, layout="constrained")
    left, right = fig.subplots(1, 2, sharey=True, width_ratios=(3, 2))
    ys = range(len(order))
    ref_row = next(r for r in rows if r.condition == reference)
    for y, r in zip(ys, order):
        score = _interval(r.score)
        if score is not None:
            left.errorbar(score[0], y, xerr=[[score[1]], [score[2]]], fmt="o", color=colors[r.condition],
                          capsize=3, ms=5)
        beats = _interval(r.beats, "share")
        if beats is not None:
            right.errorbar(beats[0], y, xerr=[[beats[1]], [beats[2]]], fmt="s", color=colors[r.condition],
                           capsize=3, ms=5)
        if r.diverged:
            left.annotate(f"{r.diverged} diverged", (1.0, y), xycoords=("axes fraction", "data"), ha="right",
                          va="center", fontsize="x-small", color="0.3")
    if ref_row.score["mean"] is not None:
        left.axvline(ref_row.score["mean"], color="0.4", ls="--", lw=1.0)
    right.axvline(0.5, color="0.4", ls=":", lw=1.0)
    means = [r.score["mean"] for r in rows if r.score["mean"] is not None]
    if means and min(means) > 0 and max(means) > 10 * min(means):  # a far-off condition would flatten the rest
        left.set_xscale("log")
        plain = FuncFormatter(lambda v, _: f"{v:g}")
        left.xaxis.set_major_formatter(plain)
        left.xaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if f"{v:g}"[0] in "25" else ""))
    left.set_yticks(list(ys), [r.condition for r in order])
    left.set_xlabel(f"{SCORE}, mean per episode (95% CI)")
    right.set_xlabel(f"share of episodes beating {reference} (95% CI)")
    right.set_xlim(-0.03, 1.03)
    for ax in (left, right):
        ax.grid(True, axis="x", alpha=0.3)
    fig.suptitle(title or f"Every condition on the same episodes, paired against {reference} (lower score is better)")
    return save_figure(fig, prepare_outdir(outdir) / f"standings.{fmt}")
