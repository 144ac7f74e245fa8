"""From per-episode arrays to the typed :class:`carx_jax.summary.Summary` of a run.

Every condition is summarised per agent over its finite episodes (diverged ones
are counted, never averaged in), whatever metrics it records; the reference
condition is paired with every other one on the episodes finite in both. The
interval and test methods are those of :mod:`carx_jax.stats`.

Inputs, per condition: ``summaries`` = {metric: (E, A) array, ...,
``"finite"``: (E,) bool} and ``per_step`` = {field: {``"s1"``: (T, W),
``"s2"``: (T, W), ``"n"``: (T,)}} (sums and sums of squares over the finite
episodes, as the engine accumulates them).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from carx_jax import stats
from carx_jax.summary import (
    AgentSummary,
    ConditionSummary,
    Curve,
    MeanCI,
    PairedAgent,
    PairedStat,
    PairedSummary,
    ShareCI,
    Summary,
    Task,
    metric_order,
)

#: Preferred order of the per-episode metrics in an agent's row; others follow as given.
SUMMARY_FIELDS: tuple[str, ...] = (
    "mean_surprise",
    "mean_goal_nll",
    "final_position",
    "final_error",
    "final_control",
    "control_effort",
    "settle_step",
)

#: Metrics compared in a pair (when both conditions record them), in this order.
PAIRED_FIELDS: tuple[str, ...] = ("mean_surprise", "mean_goal_nll", "final_error", "control_effort")

#: Metrics of the input an agent drives: absent from the rows of a passive agent.
CONTROL_FIELDS: tuple[str, ...] = ("final_control", "control_effort")

#: The controller of a condition that names none (the paper's ARX-EFE agents).
DEFAULT_CONTROLLER = "arx_efe"

_NOT_METRICS = ("finite", "settle_step")

ConditionData = tuple[Mapping[str, Any], Mapping[str, Mapping[str, Any]]]


def _names(names: Sequence[str]) -> str:
    return ", ".join(repr(n) for n in names)


def _finite_mask(summaries: Mapping[str, Any], where: str) -> np.ndarray:
    """The (E,) bool ``finite`` flags of a condition's summaries."""
    if "finite" not in summaries:
        raise ValueError(f"{where}: summaries has no 'finite' (episodes,) flags")
    finite = np.asarray(summaries["finite"]).astype(bool)
    if finite.ndim != 1:
        raise ValueError(f"{where}: summaries['finite'] must be 1-D (episodes,), got shape {finite.shape}")
    return finite


def _metric(summaries: Mapping[str, Any], name: str, episodes: int, where: str) -> np.ndarray:
    """A (E, A) per-episode metric as float64, checked against the episode count."""
    a = np.asarray(summaries[name])
    if a.ndim != 2 or a.shape[0] != episodes:
        raise ValueError(f"{where}: summaries[{name!r}] must have shape (episodes={episodes}, agents), got {a.shape}")
    return a.astype(np.float64)


def _metric_names(summaries: Mapping[str, Any]) -> list[str]:
    """The metrics of ``summaries`` in row order (``settle_step`` included where present)."""
    return metric_order([str(k) for k in summaries if k != "finite"], SUMMARY_FIELDS)


def _n_agents(summaries: Mapping[str, Any], episodes: int, where: str) -> int:
    """The agent count all metrics of a condition agree on."""
    widths = {name: _metric(summaries, name, episodes, where).shape[1] for name in _metric_names(summaries)}
    if not widths:
        raise ValueError(f"{where}: summaries has no per-episode metric (only 'finite')")
    if len(set(widths.values())) != 1:
        raise ValueError(f"{where}: metrics differ in their number of agents: {widths}")
    return next(iter(widths.values()))


def _mean_ci(values: np.ndarray) -> MeanCI:
    d = stats.mean_ci(values)
    return MeanCI(d["mean"], d["se"], tuple(d["ci95"]), d["n"])


def _curve(field: str, sums: Mapping[str, Any], where: str) -> Curve:
    missing = [k for k in ("s1", "s2", "n") if k not in sums]
    if missing:
        raise ValueError(f"{where}: per_step[{field!r}] lacks {_names(missing)} (needs 's1', 's2', 'n')")
    if np.ndim(sums["s1"]) != 2:
        raise ValueError(f"{where}: per_step[{field!r}]['s1'] must be (steps, width), got shape {np.shape(sums['s1'])}")
    return Curve(*stats.per_step_arrays(sums["s1"], sums["s2"], sums["n"]))


def _passive(drives: Sequence[int | None], agent: int) -> bool:
    return drives[agent] is None


def condition_summary(
    summaries: Mapping[str, Any],
    per_step: Mapping[str, Mapping[str, Any]],
    *,
    controller: str = DEFAULT_CONTROLLER,
    drives: Sequence[int | None] | None = None,
    where: str = "condition",
) -> ConditionSummary:
    """Per-agent statistics of one condition over its finite episodes.

    Method: episodes with ``finite == False`` are counted as diverged and
    excluded. Per agent, every metric in ``summaries`` (other than ``finite``
    and ``settle_step``) gets a normal-theory CI (:func:`stats.mean_ci`);
    with ``settle_step`` (1-based, -1 if never), "settled" is the share of
    finite episodes with ``settle_step >= 1`` (Wilson CI,
    :func:`stats.proportion_ci`), and the settle step's mean (normal CI) and
    median are over the settled finite episodes only. Control metrics
    (:data:`CONTROL_FIELDS`) are left out of passive agents' rows. Per-step
    curves come from :func:`stats.per_step_ci`.

    Args:
        summaries: metric -> (E, A) per-episode array, and ``finite`` (E,) bool.
        per_step: field -> ``{"s1": (T, W), "s2": (T, W), "n": (T,)}``.
        controller: the condition's controller name.
        drives: per agent, the input it drives or None (passive); default:
            every agent drives one.
        where: the condition's name, for error messages.

    Returns:
        The condition's :class:`ConditionSummary`; metrics in each row in
        :data:`SUMMARY_FIELDS` order, then the others as given.

    Raises:
        ValueError: naming the condition and field when a shape does not fit.
    """
    finite = _finite_mask(summaries, where)
    episodes = int(finite.size)
    n_agents = _n_agents(summaries, episodes, where)
    drives = tuple(range(n_agents)) if drives is None else tuple(drives)
    if len(drives) != n_agents:
        raise ValueError(f"{where}: {n_agents} agents but drives has {len(drives)} entries ({drives!r})")
    names = _metric_names(summaries)
    arrays = {name: _metric(summaries, name, episodes, where) for name in names}
    n_finite = int(finite.sum())
    agents = []
    for i in range(n_agents):
        metrics: dict[str, MeanCI] = {}
        settled = median = None
        for name in names:
            if name in CONTROL_FIELDS and _passive(drives, i):
                continue
            values = arrays[name][finite, i]
            if name == "settle_step":
                steps = values[np.isfinite(values) & (values >= 1)]
                share = stats.proportion_ci(int(steps.size), n_finite)
                settled = ShareCI(share["share"], tuple(share["ci95"]), share["n"])
                median = float(np.median(steps)) if steps.size else None
                values = steps
            metrics[name] = _mean_ci(values)
        agents.append(AgentSummary(i, metrics, settled, median))
    curves = {str(k): _curve(str(k), v, where) for k, v in per_step.items()}
    return ConditionSummary(str(controller), episodes, episodes - n_finite, tuple(agents), curves)


def paired_summary(
    first: str,
    first_summaries: Mapping[str, Any],
    second: str,
    second_summaries: Mapping[str, Any],
    *,
    drives: Sequence[int | None] | None = None,
) -> PairedSummary:
    """``second`` against ``first`` on the episodes finite in both.

    Method: episodes are paired by row index (the conditions of a run share
    each episode's noise); an episode diverged in either is excluded. Per agent,
    each metric of :data:`PAIRED_FIELDS` that both record (control metrics
    not for passive agents) is compared with :func:`stats.paired`
    (``diff = second - first``; lower is better, so diff > 0 favours ``first``).

    Args:
        first, second: the condition names (``first`` is the reference).
        first_summaries, second_summaries: their per-episode arrays.
        drives: per agent, the input it drives or None (passive).

    Returns:
        The :class:`PairedSummary`.

    Raises:
        ValueError: if the conditions differ in episodes or agents.
    """
    wa, wb = f"condition {first!r}", f"condition {second!r}"
    fa, fb = _finite_mask(first_summaries, wa), _finite_mask(second_summaries, wb)
    if fa.shape != fb.shape:
        raise ValueError(f"cannot pair {first!r} ({fa.size} episodes) with {second!r} ({fb.size} episodes)")
    episodes = int(fa.size)
    n_agents = _n_agents(first_summaries, episodes, wa)
    if _n_agents(second_summaries, episodes, wb) != n_agents:
        raise ValueError(f"cannot pair {first!r} and {second!r}: different numbers of agents")
    drives = tuple(range(n_agents)) if drives is None else tuple(drives)
    names = [n for n in PAIRED_FIELDS if n in first_summaries and n in second_summaries]
    xa = {n: _metric(first_summaries, n, episodes, wa) for n in names}
    xb = {n: _metric(second_summaries, n, episodes, wb) for n in names}
    ok = fa & fb
    agents = []
    for i in range(n_agents):
        metrics = {}
        for name in names:
            if name in CONTROL_FIELDS and _passive(drives, i):
                continue
            r = stats.paired(xa[name][ok, i], xb[name][ok, i])
            diff = r["diff"]
            metrics[name] = PairedStat(MeanCI(diff["mean"], diff["se"], tuple(diff["ci95"]), diff["n"]),
                                       r["share_first_better"], tuple(r["share_first_better_ci95"]),
                                       r["sign_test_p"], r["wilcoxon_p"], r["n"])
        agents.append(PairedAgent(i, metrics))
    return PairedSummary(str(first), str(second), int(ok.sum()), tuple(agents))


def summarize(
    conditions: Mapping[str, ConditionData],
    *,
    controllers: Mapping[str, str] | None = None,
    reference: str | None = None,
    task: Task | None = None,
    config: Mapping[str, Any] | None = None,
) -> Summary:
    """The typed summary of a run: every condition, and the reference paired with each other one.

    Method: each condition via :func:`condition_summary` (control metrics left
    out for agents with ``task.drives[i] is None``), then
    :func:`paired_summary` of the reference against every other condition in
    condition order.

    Args:
        conditions: name -> ``(summaries, per_step)`` (see the module
            docstring), in the run's order.
        controllers: name -> controller name; a condition not named gets
            ``"arx_efe"``.
        reference: the condition paired against every other; default the first.
        task: the run's :class:`Task`; default ``Task.default(A)``.
        config: the result config stored in the summary; default ``{}``.

    Returns:
        The :class:`Summary` (``to_json()`` is summary.json's content: plain
        Python numbers, ``None`` where undefined).

    Raises:
        ValueError: with no condition, an unknown reference or controller
            entry, a task whose outputs do not match the agents, conditions with
            different agent or (for a pair) episode counts, or a badly shaped
            array; the message names what and what is allowed.
    """
    if not isinstance(conditions, Mapping) or not conditions:
        raise ValueError("conditions must be a non-empty mapping name -> (summaries, per_step)")
    names = [str(n) for n in conditions]
    data = {}
    for name, value in conditions.items():
        if not isinstance(value, (tuple, list)) or len(value) != 2:
            raise ValueError(f"conditions[{name!r}] must be a (summaries, per_step) pair, got {type(value).__name__}")
        data[str(name)] = value
    controllers = dict(controllers or {})
    unknown = [n for n in controllers if n not in data]
    if unknown:
        raise ValueError(f"controllers names {_names(unknown)}, which are not conditions (allowed: {_names(names)})")
    reference = names[0] if reference is None else reference
    if reference not in data:
        raise ValueError(f"reference {reference!r} is not a condition (allowed: {_names(names)})")
    where = {n: f"condition {n!r}" for n in names}
    counts = {n: _n_agents(s, int(_finite_mask(s, where[n]).size), where[n]) for n, (s, _) in data.items()}
    if len(set(counts.values())) != 1:
        raise ValueError(f"conditions differ in their number of agents: {counts}")
    n_agents = counts[names[0]]
    task = Task.default(n_agents) if task is None else task
    if len(task.outputs) != n_agents:
        raise ValueError(f"task has {len(task.outputs)} outputs {task.outputs!r} but the conditions have {n_agents} agents")
    summaries = {
        n: condition_summary(s, ps, controller=controllers.get(n, DEFAULT_CONTROLLER), drives=task.drives,
                             where=where[n])
        for n, (s, ps) in data.items()
    }
    pairs = tuple(paired_summary(reference, data[reference][0], n, data[n][0], drives=task.drives)
                  for n in names if n != reference)
    return Summary(dict(config or {}), summaries, reference, pairs, task)


__all__ = [
    "CONTROL_FIELDS",
    "DEFAULT_CONTROLLER",
    "PAIRED_FIELDS",
    "SUMMARY_FIELDS",
    "condition_summary",
    "paired_summary",
    "summarize",
]
