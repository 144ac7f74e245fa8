"""summary.md: a :class:`carx_jax.summary.Summary` as Markdown tables.

One table per condition (a row per agent, a column per metric the condition
records, then the settled share and the median settle step) under a heading
that names the condition and its controller, and one paired table per pair
(the reference against each other condition). Means read ``mean [lo, hi]``
with 95% CIs and 3 significant digits, p-values ``1.2e-30``, undefined or
not-applicable numbers ``n/a``. Names are escaped so that ``|`` and
emphasis characters in condition names cannot break a table.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

from carx_jax.aggregate import PAIRED_FIELDS, SUMMARY_FIELDS
from carx_jax.summary import ConditionSummary, MeanCI, PairedSummary, ShareCI, Summary, Task, metric_order

#: Column labels of the usual metrics; any other metric shows its name with spaces.
LABELS: Mapping[str, str] = {
    "mean_surprise": "mean surprise",
    "mean_goal_nll": "mean goal NLL",
    "final_position": "final position",
    "final_error": "final error",
    "final_control": "final control",
    "control_effort": "control effort",
    "settle_step": "mean settle step",
}

_SPECIAL = re.compile(r"([\\`*\[\]<>|~])")
_EDGE_UNDERSCORE = re.compile(r"(?<![0-9A-Za-z])_|_(?![0-9A-Za-z])")  # intraword _ never emphasises


def escape(text: Any) -> str:
    """``text`` safe inside a Markdown table cell or heading (``|`` becomes ``\\|``, etc.)."""
    s = " ".join(str(text).split())  # a newline would end the row
    return _EDGE_UNDERSCORE.sub(r"\\_", _SPECIAL.sub(r"\\\1", s))


def label(metric: str) -> str:
    """The column label of ``metric``."""
    return escape(LABELS.get(metric, metric.replace("_", " ")))


def _num(x: float | int | None) -> str:
    """A number with 3 significant digits, or ``n/a``."""
    if x is None or not math.isfinite(x):
        return "n/a"
    return f"{x:.3g}"


def _pval(x: float | None) -> str:
    """A p-value like ``1.2e-30``, or ``n/a``."""
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.1e}"


def _with_ci(value: float | None, ci: Sequence[float | None]) -> str:
    """``value [lo, hi]``; only the value when the CI is undefined; ``n/a`` without a value."""
    if _num(value) == "n/a":
        return "n/a"
    if len(ci) != 2 or "n/a" in (_num(ci[0]), _num(ci[1])):
        return _num(value)
    return f"{_num(value)} [{_num(ci[0])}, {_num(ci[1])}]"


def _mean_cell(stat: MeanCI | None) -> str:
    return "n/a" if stat is None else _with_ci(stat.mean, stat.ci95)


def _share_cell(stat: ShareCI | None) -> str:
    return "n/a" if stat is None else _with_ci(stat.share, stat.ci95)


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return [_row(header), "|" + "|".join(["---"] * len(header)) + "|", *(_row(r) for r in rows)]


def _agent_cells(task: Task | None, agent: int) -> list[str]:
    if task is None:
        return [str(agent)]
    return [str(agent), escape(task.outputs[agent]) if agent < len(task.outputs) else "n/a"]


def _agent_header(task: Task | None) -> list[str]:
    return ["agent"] if task is None else ["agent", "output"]


def condition_table(name: str, cond: ConditionSummary, task: Task | None = None) -> list[str]:
    """The lines of one condition's section: heading, controller and counts, its table."""
    metrics = metric_order(list(cond.metrics), SUMMARY_FIELDS)
    settles = any(a.settled is not None for a in cond.agents)
    header = _agent_header(task) + [label(m) for m in metrics]
    if settles:
        header += ["settled share", "median settle step"]
    rows = []
    for a in cond.agents:
        cells = _agent_cells(task, a.agent) + [_mean_cell(a.metrics.get(m)) for m in metrics]
        if settles:
            cells += [_share_cell(a.settled), _num(a.settle_step_median)]
        rows.append(cells)
    return [f"## Condition: {escape(name)}", "",
            f"Controller: {escape(cond.controller)}; episodes: {cond.episodes}, diverged: {cond.diverged}", "",
            *_table(header, rows), ""]


def paired_table(pair: PairedSummary, task: Task | None = None) -> list[str]:
    """The lines of one pair's section: heading, the sign convention, its table."""
    first, second = escape(pair.first), escape(pair.second)
    header = _agent_header(task) + ["metric", f"mean diff ({second} - {first})", f"share {first} better",
                                    "sign-test p", "Wilcoxon p"]
    rows = []
    for a in pair.agents:
        for metric in metric_order(list(a.metrics), PAIRED_FIELDS):
            s = a.metrics[metric]
            rows.append(_agent_cells(task, a.agent) + [label(metric), _mean_cell(s.diff),
                                                       _with_ci(s.share_first_better, s.share_first_better_ci95),
                                                       _pval(s.sign_test_p), _pval(s.wilcoxon_p)])
    return [f"## Paired: {second} - {first}", "",
            f"Episodes finite in both: {pair.episodes}; diff = {second} - {first}, "
            f"so diff > 0 means {first} did better.", "",
            *_table(header, rows), ""]


def summary_markdown(summary: Summary | Mapping[str, Any], title: str = "carx-jax summary") -> str:
    """Render a run's summary as Markdown.

    One section per condition, in the run's order (see :func:`condition_table`),
    then one per pair, the reference first (see :func:`paired_table`).

    Args:
        summary: a :class:`Summary`, or its JSON form (checked by
            :meth:`Summary.from_json`).
        title: the top-level heading.

    Returns:
        The Markdown text, ending with a newline.
    """
    if not isinstance(summary, Summary):
        summary = Summary.from_json(summary)
    lines = [f"# {escape(title)}", "",
             "Means over finite episodes with 95% normal-theory CIs [lo, hi]; shares with Wilson 95% CIs. "
             "Lower is better for every metric; n/a: undefined or not applicable.", ""]
    for name, cond in summary.conditions.items():
        lines += condition_table(name, cond, summary.task)
    for pair in summary.paired:
        lines += paired_table(pair, summary.task)
    return "\n".join(lines)


__all__ = ["LABELS", "condition_table", "escape", "label", "paired_table", "summary_markdown"]
