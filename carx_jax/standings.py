"""Standings: every condition of a run on one task score, paired against the reference.

Per episode, the **task score** of a condition is its mean goal NLL summed over
the outputs (the quantity every agent minimises the goal term of; lower is
better). Beside it the standings report the final error averaged over the
outputs and the control effort summed over the driven inputs, each as a mean
over the condition's finite episodes with a normal-theory 95% CI, the diverged
count, and, on the episodes finite in both, the paired difference of the task
score to the reference (mean with CI) and the share of episodes in which the
condition **beats** the reference (a strictly lower score; Wilson 95% CI) and
ties it.

Written by every run with two conditions or more as ``standings.json`` and
``standings.md``; :func:`standings` also works from ``episodes.npz`` of an old run
(:func:`from_run_folder`; ``python -m carx_jax.standings DIR ...`` writes its files).
The per-agent, per-metric tables stay in ``summary.md``.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from carx_jax import stats
from carx_jax.summary import Task
from carx_jax.tables import escape

__all__ = ["SCORE", "Standing", "from_run_folder", "main", "markdown", "standings", "to_json", "write",
           "write_files"]

#: What the task score is, in words (the tables' and figures' label).
SCORE = "goal NLL (sum over outputs)"


@dataclasses.dataclass(frozen=True)
class Standing:
    """One condition's row (statistics as returned by :mod:`carx_jax.stats`)."""

    condition: str
    controller: str | None
    episodes: int
    diverged: int
    score: dict  # mean_ci of the per-episode task score
    final_error: dict  # mean_ci of the per-episode final error, mean over outputs
    control_effort: dict | None  # mean_ci of the per-episode effort summed over driven inputs; None: no motor
    vs_reference: dict | None  # mean_ci of score - reference score; None for the reference itself
    beats: dict | None  # proportion_ci of episodes with a strictly lower score than the reference
    ties: int | None  # episodes with exactly the reference's score


def _task_columns(metrics: Mapping[str, np.ndarray], task: Task | None) -> dict[str, np.ndarray]:
    nll = np.asarray(metrics["mean_goal_nll"], dtype=np.float64)
    out = {"score": nll.sum(axis=1), "final_error": np.asarray(metrics["final_error"], np.float64).mean(axis=1)}
    driven = [i for i in range(nll.shape[1]) if task is None or task.drives[i] is not None]
    if driven and "control_effort" in metrics:
        out["control_effort"] = np.asarray(metrics["control_effort"], np.float64)[:, driven].sum(axis=1)
    return out


def standings(results: Mapping[str, Mapping[str, Any]], reference: str, task: Task | None = None,
              controllers: Mapping[str, str] | None = None) -> list[Standing]:
    """The standings of every condition, in the order of ``results``.

    Args:
        results: condition -> its per-episode metrics (``mean_goal_nll``, ``final_error``,
            ``control_effort`` as (episodes, agents) and ``finite`` (episodes,) bool).
        reference: the condition the others are paired against.
        task: the run's task (passive agents' control effort is left out); None: every agent drives.
        controllers: condition -> controller name, for the table.

    Raises:
        ValueError: the reference is not a condition, or the conditions differ in episodes.
    """
    if reference not in results:
        raise ValueError(f"reference {reference!r} is not one of the conditions {', '.join(results)}")
    finite = {c: np.asarray(m["finite"], bool) for c, m in results.items()}
    sizes = {c: f.shape[0] for c, f in finite.items()}
    if len(set(sizes.values())) != 1:
        raise ValueError(f"conditions must cover the same episodes, got {sizes}")
    cols = {c: _task_columns(m, task) for c, m in results.items()}
    ref = cols[reference]["score"]
    rows = []
    for c, col in cols.items():
        ok = finite[c]
        vs = beats = ties = None
        if c != reference:
            both = ok & finite[reference]
            d = col["score"][both] - ref[both]
            vs = stats.mean_ci(d)
            beats = stats.proportion_ci(int(np.count_nonzero(d < 0)), int(d.size))
            ties = int(np.count_nonzero(d == 0))
        rows.append(Standing(
            condition=c, controller=(controllers or {}).get(c), episodes=int(ok.size),
            diverged=int(np.count_nonzero(~ok)), score=stats.mean_ci(col["score"][ok]),
            final_error=stats.mean_ci(col["final_error"][ok]),
            control_effort=stats.mean_ci(col["control_effort"][ok]) if "control_effort" in col else None,
            vs_reference=vs, beats=beats, ties=ties))
    return rows


def to_json(rows: Sequence[Standing], reference: str) -> dict[str, Any]:
    return {"format": 1, "score": SCORE, "reference": reference,
            "conditions": [dataclasses.asdict(r) for r in rows]}


def _ci(stat: dict | None) -> str:
    if stat is None or stat.get("mean") is None:
        return "n/a"
    lo, hi = stat["ci95"]
    return f"{_num(stat['mean'])} [{_num(lo)}, {_num(hi)}]"


def _share(stat: dict | None) -> str:
    if stat is None or stat.get("share") is None:
        return ""
    lo, hi = stat["ci95"]
    return f"{_num(stat['share'])} [{_num(lo)}, {_num(hi)}]"


def _num(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.4g}"


def markdown(rows: Sequence[Standing], reference: str, title: str = "Standings") -> str:
    """The standings as a Markdown table, sorted by the mean task score (best first)."""
    order = sorted(rows, key=lambda r: (r.score["mean"] is None, r.score["mean"] or 0.0))
    lines = [f"# {escape(title)}", "",
             f"Task score per episode: {SCORE}; lower is better. Means over each condition's finite episodes "
             "with 95% normal-theory CIs; the paired columns use the episodes finite in both conditions, "
             f"against **{escape(reference)}**; shares with Wilson 95% CIs. Final error: mean over outputs; "
             "control effort: mean u^2 summed over the driven inputs.", "",
             f"| rank | condition | controller | {SCORE} | final error | control effort | diverged | "
             f"score - {escape(reference)} | share beating {escape(reference)} | ties |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for i, r in enumerate(order, 1):
        name = f"**{escape(r.condition)}**" if r.condition == reference else escape(r.condition)
        lines.append(f"| {i} | {name} | {escape(r.controller or '')} | {_ci(r.score)} | {_ci(r.final_error)} | "
                     f"{_ci(r.control_effort)} | {r.diverged} / {r.episodes} | "
                     f"{'' if r.vs_reference is None else _ci(r.vs_reference)} | {_share(r.beats)} | "
                     f"{'' if r.ties is None else r.ties} |")
    return "\n".join(lines) + "\n"


def from_run_folder(folder: str | os.PathLike) -> tuple[list[Standing], str]:
    """The standings of a finished run folder (its ``episodes.npz`` and ``summary.json``)."""
    from carx_jax.summary import Summary

    folder = pathlib.Path(folder)
    summary = Summary.load(folder / "summary.json")
    with np.load(folder / "episodes.npz") as z:
        arrays = {k: z[k] for k in z.files}
    results = {c: {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith(f"{c}/")}
               for c in summary.conditions}
    controllers = {c: s.controller for c, s in summary.conditions.items()}
    return standings(results, summary.reference, summary.task, controllers), summary.reference


def write_files(folder: str | os.PathLike, rows: Sequence[Standing], reference: str, title: str,
                fmt: str | None = "png") -> list[pathlib.Path]:
    """Writes ``standings.json``, ``standings.md`` and (``fmt`` not None) ``standings.<fmt>`` into ``folder``."""
    from carx_jax import io
    from carx_jax.plots.standings import standings_figure

    folder = pathlib.Path(folder)
    out = [io.write_json(folder / "standings.json", to_json(rows, reference))]
    with io.atomic_path(folder / "standings.md") as tmp:
        tmp.write_text(markdown(rows, reference, title=title))
    out.append(folder / "standings.md")
    if fmt is not None:
        out.append(standings_figure(rows, reference, folder, fmt=fmt))
    return out


def write(folder: str | os.PathLike, fmt: str = "png") -> list[pathlib.Path]:
    """(Re)writes the standings files of a finished run folder from its ``episodes.npz``."""
    rows, ref = from_run_folder(folder)
    return write_files(folder, rows, ref, f"Standings: {rows[0].episodes} episodes per condition", fmt)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m carx_jax.standings DIR ...``: the standings files of finished runs (from episodes.npz)."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(prog="python -m carx_jax.standings", description=main.__doc__)
    parser.add_argument("folders", nargs="+", help="finished run folders (with summary.json and episodes.npz)")
    parser.add_argument("--format", default="png", choices=("png", "pdf", "svg"), help="the figure's format")
    args = parser.parse_args(argv)
    for folder in args.folders:
        try:
            for path in write(folder, args.format):
                print(f"wrote {path}")
        except (OSError, ValueError, KeyError) as err:
            print(f"python -m carx_jax.standings: error: {folder}: {err}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
