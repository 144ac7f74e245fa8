"""The typed result of a run: :class:`Summary` and its parts, to and from JSON.

``summary.json`` is ``Summary.to_json()`` written with sorted keys; every reader
(``summary.md``, the figures, ``carx-jax-report``, :func:`carx_jax.load_run`)
goes through :meth:`Summary.from_json`, which checks the file once and says
what is wrong with it. The layout (docs/configuration.md, "Output files")::

    {"config": {...},                         # the entries that decide the numbers
     "reference": "coupled",                  # paired against every other condition
     "condition_order": ["coupled", ...],     # the order of the config's conditions
     "conditions": {NAME: {"controller": "arx_efe", "episodes": E, "diverged": D,
                           "agents": [{"agent": 0, METRIC: MeanCI, ..., "settled": ShareCI,
                                       "settle_step_median": x | null}, ...],
                           "per_step": {FIELD: {"mean", "ci95_lo", "ci95_hi"}}}},
     "paired": [{"first": REFERENCE, "second": NAME, "episodes": n,
                 "agents": [{"agent": 0, METRIC: PairedStat, ...}, ...]}, ...],
     "task": {"outputs": [...], "inputs": [...], "drives": [...], "u_min": [...], "u_max": [...],
              "step_seconds": s, "goal_mean": [...], "goal_var": [...]}}

A metric a condition does not record (the surprise of a controller without a
model, say) is absent from its agent rows, and from the paired rows of every
pair it is in; undefined numbers (a CI of fewer than two episodes) are ``null``,
never NaN. In the typed objects ``None`` stays ``None`` for scalars, and per-step
curves are float arrays with NaN where the JSON holds ``null``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

from carx_jax.estimates import (Curve, MeanCI, PairedStat, ShareCI, SummaryError, as_list, count, json_number,
                                mapping, number)

#: Bump when the layout changes in a way old readers cannot take.
FORMAT = 2


# --------------------------------------------------------------------------- rows


@dataclasses.dataclass(frozen=True)
class AgentSummary:
    """One agent (output) of a condition: its per-episode metrics, and settling."""

    agent: int
    metrics: Mapping[str, MeanCI]  # metric name -> MeanCI, in a fixed order; absent: not recorded
    settled: ShareCI | None = None
    settle_step_median: float | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"agent": self.agent, **{k: v.to_json() for k, v in self.metrics.items()}}
        if self.settled is not None:
            out["settled"] = self.settled.to_json()
            out["settle_step_median"] = json_number(self.settle_step_median)
        return out

    @classmethod
    def from_json(cls, d: Any, where: str = "agent") -> AgentSummary:
        d = mapping(d, where)
        metrics = {k: MeanCI.from_json(v, f"{where}.{k}") for k, v in d.items()
                   if k not in ("agent", "settled", "settle_step_median")}
        settled = ShareCI.from_json(d["settled"], f"{where}.settled") if "settled" in d else None
        return cls(count(d.get("agent"), f"{where}.agent"), metrics, settled,
                   number(d.get("settle_step_median"), f"{where}.settle_step_median"))


@dataclasses.dataclass(frozen=True)
class PairedAgent:
    agent: int
    metrics: Mapping[str, PairedStat]

    def to_json(self) -> dict[str, Any]:
        return {"agent": self.agent, **{k: v.to_json() for k, v in self.metrics.items()}}

    @classmethod
    def from_json(cls, d: Any, where: str = "agent") -> PairedAgent:
        d = mapping(d, where)
        return cls(count(d.get("agent"), f"{where}.agent"),
                   {k: PairedStat.from_json(v, f"{where}.{k}") for k, v in d.items() if k != "agent"})


@dataclasses.dataclass(frozen=True)
class PairedSummary:
    """``second`` against ``first`` (the reference) on the episodes finite in both."""

    first: str
    second: str
    episodes: int
    agents: tuple[PairedAgent, ...]

    def to_json(self) -> dict[str, Any]:
        return {"first": self.first, "second": self.second, "episodes": self.episodes,
                "agents": [a.to_json() for a in self.agents]}

    @classmethod
    def from_json(cls, d: Any, where: str = "paired") -> PairedSummary:
        d = mapping(d, where)
        names = [d.get("first"), d.get("second")]
        if not all(isinstance(n, str) and n for n in names):
            raise SummaryError(f"{where}: first and second must name conditions, got {names!r}")
        agents = as_list(d.get("agents"), f"{where}.agents")
        return cls(names[0], names[1], count(d.get("episodes"), f"{where}.episodes"),
                   tuple(PairedAgent.from_json(a, f"{where}.agents[{i}]") for i, a in enumerate(agents)))


@dataclasses.dataclass(frozen=True)
class ConditionSummary:
    """Every statistic of one condition."""

    controller: str
    episodes: int
    diverged: int
    agents: tuple[AgentSummary, ...]
    per_step: Mapping[str, Curve]

    @property
    def metrics(self) -> tuple[str, ...]:
        """The per-episode metrics this condition has (any agent), in row order."""
        names: dict[str, None] = {}
        for a in self.agents:
            names.update(dict.fromkeys(a.metrics))
        return tuple(names)

    def to_json(self) -> dict[str, Any]:
        return {"controller": self.controller, "episodes": self.episodes, "diverged": self.diverged,
                "agents": [a.to_json() for a in self.agents],
                "per_step": {k: c.to_json() for k, c in self.per_step.items()}}

    @classmethod
    def from_json(cls, d: Any, where: str = "condition") -> ConditionSummary:
        d = mapping(d, where)
        controller = d.get("controller", "arx_efe")  # format 1 files had only the ARX-EFE agents
        if not isinstance(controller, str):
            raise SummaryError(f"{where}.controller must be a string, got {controller!r:.60}")
        episodes, diverged = count(d.get("episodes"), f"{where}.episodes"), count(d.get("diverged"),
                                                                                   f"{where}.diverged")
        if diverged > episodes:
            raise SummaryError(f"{where}: diverged ({diverged}) exceeds episodes ({episodes})")
        agents = as_list(d.get("agents"), f"{where}.agents")
        per_step = mapping(d.get("per_step", {}), f"{where}.per_step")
        return cls(controller, episodes, diverged,
                   tuple(AgentSummary.from_json(a, f"{where}.agents[{i}]") for i, a in enumerate(agents)),
                   {str(k): Curve.from_json(v, f"{where}.per_step.{k}") for k, v in per_step.items()})


# --------------------------------------------------------------------------- the task


@dataclasses.dataclass(frozen=True)
class Task:
    """What every condition of a run shares: the plant's signals, its limits and the goal.

    ``drives[i]`` is the input agent i (output i) acts on, or None for a passive agent;
    the control metrics of agent i (``final_control``, ``control_effort``) and its
    control panels use that input. ``u_min``/``u_max`` are per input.
    """

    outputs: tuple[str, ...]
    inputs: tuple[str, ...]
    drives: tuple[int | None, ...]
    u_min: tuple[float, ...]
    u_max: tuple[float, ...]
    step_seconds: float
    goal_mean: tuple[float, ...]
    goal_var: tuple[float, ...]

    def __post_init__(self):
        n, m = len(self.outputs), len(self.inputs)
        for name in ("drives", "goal_mean", "goal_var"):
            if len(getattr(self, name)) != n:
                raise SummaryError(f"task.{name} must have one entry per output ({n}), got {getattr(self, name)!r}")
        for name in ("u_min", "u_max"):
            if len(getattr(self, name)) != m:
                raise SummaryError(f"task.{name} must have one entry per input ({m}), got {getattr(self, name)!r}")
        for i, d in enumerate(self.drives):
            if d is not None and not 0 <= d < m:
                raise SummaryError(f"task.drives[{i}] = {d!r}: must be an input index below {m}, or null")

    def to_json(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_json(cls, d: Any, where: str = "task") -> Task:
        d = mapping(d, where)

        def names(key):
            items = as_list(d.get(key), f"{where}.{key}")
            if not all(isinstance(x, str) for x in items):
                raise SummaryError(f"{where}.{key} must be a list of names")
            return tuple(items)

        def numbers(key):
            return tuple(number(v, f"{where}.{key}[{i}]", optional=False)
                         for i, v in enumerate(as_list(d.get(key), f"{where}.{key}")))

        drives = tuple(None if v is None else count(v, f"{where}.drives[{i}]")
                       for i, v in enumerate(as_list(d.get("drives"), f"{where}.drives")))
        return cls(names("outputs"), names("inputs"), drives, numbers("u_min"), numbers("u_max"),
                   number(d.get("step_seconds"), f"{where}.step_seconds", optional=False),
                   numbers("goal_mean"), numbers("goal_var"))

    @classmethod
    def default(cls, n: int, step_seconds: float = 1.0) -> Task:
        """Agent i drives input i, limits [-1, 1], goal N(0, 1): for summaries that carry no task."""
        return cls(tuple(f"output {i + 1}" for i in range(n)), tuple(f"input {i + 1}" for i in range(n)),
                   tuple(range(n)), (-1.0,) * n, (1.0,) * n, step_seconds, (0.0,) * n, (1.0,) * n)


# --------------------------------------------------------------------------- the whole


@dataclasses.dataclass(frozen=True)
class Summary:
    """Everything summary.json holds; conditions in the run's order."""

    config: Mapping[str, Any]
    conditions: Mapping[str, ConditionSummary]
    reference: str | None = None
    paired: tuple[PairedSummary, ...] = ()
    task: Task | None = None  # None in format-1 files

    def __post_init__(self):
        names = list(self.conditions)
        if self.reference is not None and self.reference not in self.conditions:
            raise SummaryError(f"reference {self.reference!r} is not a condition ({', '.join(names)})")
        for p in self.paired:
            for n in (p.first, p.second):
                if n not in self.conditions:
                    raise SummaryError(f"paired names {n!r}, which is not a condition ({', '.join(names)})")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.conditions)

    @property
    def n_agents(self) -> int:
        counts = {len(c.agents) for c in self.conditions.values()}
        if len(counts) != 1:
            raise SummaryError(f"conditions have different numbers of agents: {sorted(counts)}")
        return counts.pop()

    def pair(self, second: str) -> PairedSummary | None:
        """The comparison of ``second`` with the reference, or None."""
        return next((p for p in self.paired if p.second == second), None)

    def to_json(self) -> dict[str, Any]:
        return {"format": FORMAT, "config": dict(self.config), "reference": self.reference,
                "condition_order": list(self.conditions),
                "conditions": {k: c.to_json() for k, c in self.conditions.items()},
                "paired": [p.to_json() for p in self.paired],
                "task": None if self.task is None else self.task.to_json()}

    @classmethod
    def from_json(cls, d: Any) -> Summary:
        d = mapping(d, "summary")
        conditions = mapping(d.get("conditions"), "summary.conditions")
        if not conditions:
            raise SummaryError("summary.conditions is empty")
        order = d.get("condition_order", list(conditions))
        if sorted(map(str, as_list(order, "summary.condition_order"))) != sorted(map(str, conditions)):
            raise SummaryError(f"summary.condition_order {order!r} does not list the conditions {list(conditions)}")
        parsed = {str(k): ConditionSummary.from_json(conditions[k], f"summary.conditions.{k}") for k in order}
        paired = d.get("paired", [])
        if isinstance(paired, Mapping):  # format 1: one pair as a mapping
            paired = [paired]
        pairs = tuple(PairedSummary.from_json(p, f"summary.paired[{i}]")
                      for i, p in enumerate(as_list(paired, "summary.paired")))
        reference = d.get("reference", pairs[0].first if pairs else None)
        if reference is not None and not isinstance(reference, str):
            raise SummaryError(f"summary.reference must name a condition or be null, got {reference!r:.60}")
        task = None if d.get("task") is None else Task.from_json(d["task"], "summary.task")
        return cls(dict(mapping(d.get("config", {}), "summary.config")), parsed, reference, pairs, task)

    def dumps(self) -> str:
        """The JSON text summary.json holds (sorted keys, NaN refused, a trailing newline)."""
        return json.dumps(self.to_json(), indent=2, sort_keys=True, allow_nan=False) + "\n"

    def save(self, path: str | os.PathLike) -> pathlib.Path:
        from carx_jax import io

        return io.write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | os.PathLike) -> Summary:
        """Read a summary.json; :class:`SummaryError` names the file and what is wrong."""
        path = pathlib.Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise SummaryError(f"{path}: cannot read ({type(err).__name__}: {err})") from None
        try:
            return cls.from_json(data)
        except SummaryError as err:
            raise SummaryError(f"{path}: {err}") from None


def metric_order(names: Sequence[str], preferred: Sequence[str]) -> list[str]:
    """``names`` with the ``preferred`` ones first, in that order, then the rest as given."""
    first = [n for n in preferred if n in names]
    return first + [n for n in names if n not in first]


__all__ = [
    "AgentSummary",
    "ConditionSummary",
    "Curve",
    "FORMAT",
    "MeanCI",
    "PairedAgent",
    "PairedStat",
    "PairedSummary",
    "ShareCI",
    "Summary",
    "SummaryError",
    "Task",
    "metric_order",
]
