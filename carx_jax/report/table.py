"""The rows of ``sweep.csv``: one per (job, condition, agent), and the CSV file.

Columns, in order:

* ``job``, ``status`` (``ok`` / ``failed``);
* one per swept key (``override:<key>`` where the key would clash with another
  column, as ``agent=...`` does), the job's typed value;
* ``condition``, ``controller``, ``agent``, ``episodes``, ``diverged``;
* for every metric any condition of any job has (:data:`PREFERRED_METRICS` first,
  then the others sorted): ``<metric>``, ``<metric>_lo``, ``<metric>_hi`` (the mean
  and its 95% CI);
* ``settled_share``, ``settled_lo``, ``settled_hi``, ``settle_step_median``;
* ``reference`` (the job's reference condition), then for every paired metric any
  pair has (:data:`PREFERRED_PAIRED` first, then the others sorted)
  ``paired_<m>_diff``, ``_diff_lo``, ``_diff_hi``, ``_share_first_better``,
  ``_wilcoxon_p``, ``_sign_p``. ``diff = condition - reference`` (lower is better,
  so > 0 means the reference did better); these go on the rows of the condition
  compared with the reference, and the reference's own rows leave them empty.

A value that is undefined, or a metric the condition does not record, is None
(an empty cell). A failed job keeps one row, with its swept values and status
``failed``.
"""

from __future__ import annotations

import csv
import dataclasses
import os
import pathlib
from collections.abc import Iterable, Sequence
from typing import Any

from carx_jax.io import atomic_path
from carx_jax.report import swept
from carx_jax.report.jobs import Job, load_jobs, swept_keys

__all__ = ["CSV_NAME", "Layout", "PREFERRED_METRICS", "PREFERRED_PAIRED", "aggregate", "layout", "paired_columns",
           "rows", "stat_columns", "write_csv"]

CSV_NAME = "sweep.csv"
#: Display order of the per-episode metrics; others follow, sorted.
PREFERRED_METRICS = ("mean_surprise", "mean_goal_nll", "final_position", "final_error", "final_control",
                     "control_effort", "settle_step")
#: Display order of the paired metrics; others follow, sorted.
PREFERRED_PAIRED = ("mean_surprise", "mean_goal_nll", "final_error", "control_effort")

HEAD = ("job", "status")
CONDITION = ("condition", "controller", "agent", "episodes", "diverged")
SETTLED = ("settled_share", "settled_lo", "settled_hi", "settle_step_median")
REFERENCE = "reference"
PAIRED_SUFFIXES = ("diff", "diff_lo", "diff_hi", "share_first_better", "wilcoxon_p", "sign_p")


def stat_columns(metric: str) -> tuple[str, str, str]:
    """The (mean, lower CI, upper CI) columns of a metric (``settled_share`` included)."""
    if metric == "settled_share":
        return "settled_share", "settled_lo", "settled_hi"
    return metric, f"{metric}_lo", f"{metric}_hi"


def paired_columns(metric: str) -> tuple[str, ...]:
    """The six ``paired_<metric>_*`` columns, in :data:`PAIRED_SUFFIXES` order."""
    return tuple(f"paired_{metric}_{s}" for s in PAIRED_SUFFIXES)


def _ordered(names: Iterable[str], preferred: Sequence[str]) -> tuple[str, ...]:
    names = set(names)
    return tuple(n for n in preferred if n in names) + tuple(sorted(names - set(preferred)))


@dataclasses.dataclass(frozen=True)
class Layout:
    """The columns of one sweep's table."""

    keys: dict[str, str]           # swept key -> its column
    metrics: tuple[str, ...]       # per-episode metrics any condition has
    paired: tuple[str, ...]        # paired metrics any pair has

    @property
    def columns(self) -> list[str]:
        cols = [*HEAD, *self.keys.values(), *CONDITION]
        for m in self.metrics:
            cols += stat_columns(m)
        cols += [*SETTLED, REFERENCE]
        for m in self.paired:
            cols += paired_columns(m)
        return cols


def _reference_pairs(job: Job) -> dict:
    """condition -> its PairedSummary with the reference."""
    s = job.summary
    return {p.second: p for p in s.paired if p.first == s.reference} if s is not None else {}


def layout(jobs: Sequence[Job]) -> Layout:
    """The columns for ``jobs``: every metric and paired metric any of them has."""
    metrics: set[str] = set()
    paired: set[str] = set()
    for j in jobs:
        if j.summary is None:
            continue
        for c in j.summary.conditions.values():
            metrics.update(c.metrics)
        for p in _reference_pairs(j).values():
            for a in p.agents:
                paired.update(a.metrics)
    lay = Layout({}, _ordered(metrics, PREFERRED_METRICS), _ordered(paired, PREFERRED_PAIRED))
    fixed = set(lay.columns)
    return dataclasses.replace(lay, keys={k: (f"override:{k}" if k in fixed else k) for k in swept_keys(jobs)})


def _blank_row(job: Job, lay: Layout, columns: Sequence[str]) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(columns)
    row.update(job=job.name, status="ok" if job.ok else "failed")
    for k, col in lay.keys.items():
        row[col] = job.swept.get(k)
    return row


def _job_rows(job: Job, lay: Layout, columns: Sequence[str]) -> list[dict[str, Any]]:
    summary = job.summary
    if summary is None:
        return [_blank_row(job, lay, columns)]
    pairs = _reference_pairs(job)
    out = []
    for name, cond in summary.conditions.items():
        pair = pairs.get(name)
        paired_agents = {a.agent: a for a in pair.agents} if pair is not None else {}
        for a in cond.agents:
            row = _blank_row(job, lay, columns)
            row.update(condition=name, controller=cond.controller, agent=a.agent, episodes=cond.episodes,
                       diverged=cond.diverged, reference=summary.reference)
            for m, st in a.metrics.items():
                row.update(zip(stat_columns(m), (st.mean, *st.ci95)))
            if a.settled is not None:
                row.update(zip(stat_columns("settled_share"), (a.settled.share, *a.settled.ci95)))
            row["settle_step_median"] = a.settle_step_median
            pa = paired_agents.get(a.agent)
            for m, ps in (pa.metrics.items() if pa is not None else ()):
                row.update(zip(paired_columns(m), (ps.diff.mean, *ps.diff.ci95, ps.share_first_better,
                                                   ps.wilcoxon_p, ps.sign_test_p)))
            out.append(row)
    if not out:  # conditions without agents: keep the job visible
        out.append(_blank_row(job, lay, columns))
    return out


def rows(jobs: Sequence[Job]) -> tuple[list[dict[str, Any]], Layout]:
    """Every row of ``jobs`` (each a dict over ``Layout.columns``, in column order) and the layout."""
    lay = layout(jobs)
    columns = lay.columns
    return [r for j in jobs for r in _job_rows(j, lay, columns)], lay


def aggregate(dir: str | os.PathLike) -> list[dict[str, Any]]:  # noqa: A002 - the documented name
    """The rows of ``sweep.csv`` for the multirun folder ``dir``, as Python values.

    Each row is a dict over the same keys, in column order (see this module's
    docstring). Swept values are typed (see :mod:`carx_jax.report.swept`: floats,
    ints, strings, lists...); ``agent``, ``episodes`` and ``diverged`` are ints; the
    statistics are floats; missing values are None. Rows come in job order
    (numerically for integer folder names), then the conditions' order in
    summary.json, then agent order.

    Raises:
        FileNotFoundError / NotADirectoryError: ``dir`` is not a folder.
    """
    return rows(load_jobs(dir))[0]


def _cell(x: Any) -> str:
    return "" if x is None else swept.text(x)


def write_csv(path: str | os.PathLike, columns: Sequence[str], table: Sequence[dict]) -> pathlib.Path:
    """Write ``table`` as CSV with a header (None: an empty cell), atomically."""
    path = pathlib.Path(path)
    with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(columns)
        for r in table:
            w.writerow([_cell(r.get(c)) for c in columns])
    return path
