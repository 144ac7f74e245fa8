"""Synthetic run and multirun folders for the report and results tests.

Summaries are built from the typed dataclasses of carx_jax.summary and written
with ``Summary.save``; every statistic is a formula of (job, condition index,
agent, metric index), so a test recomputes the value it expects from the same
formula instead of copying a number.
"""

from __future__ import annotations

import json
import pathlib

import yaml

from carx_jax.summary import (AgentSummary, ConditionSummary, MeanCI, PairedAgent, PairedStat, PairedSummary,
                              ShareCI, Summary, Task)

#: The metrics of every condition, in the index the value formulas use.
METRICS = ("mean_surprise", "mean_goal_nll", "final_position", "final_error", "final_control", "control_effort",
           "settle_step", "mean_efe")
#: Metrics of model-based controllers only.
MODEL_METRICS = ("mean_surprise", "mean_efe")
CONTROL_METRICS = ("final_control", "control_effort")
PAIRED = ("mean_surprise", "mean_goal_nll", "final_error", "control_effort")
#: Four conditions with underscores in their names; two of them have no surprise.
CONDITIONS = {"coupled_efe": "arx_efe", "uncoupled_efe": "arx_efe", "zero_u": "zero", "constant_u": "constant"}
HALF = 0.25  # CI half-width of every per-condition mean
PAIRED_HALF = 0.125
TASK = Task(outputs=("mass 1", "mass 2"), inputs=("force 1", "force 2"), drives=(0, 1), u_min=(-1.0, -1.0),
            u_max=(1.0, 1.0), step_seconds=0.05, goal_mean=(1.0, 2.0), goal_var=(0.1, 0.1))


def value(job: int, cond: int, agent: int, metric: str) -> float:
    """The mean of ``metric`` for (job, condition index, agent)."""
    return 10.0 * job + agent + 0.5 * cond + 100.0 * METRICS.index(metric)


def paired_value(job: int, cond: int, agent: int, metric: str) -> float:
    """The paired mean difference of ``metric`` for condition ``cond`` against the reference."""
    return -0.5 - agent - job - 100.0 * PAIRED.index(metric) - 1000.0 * cond


def settled_share(agent: int) -> float:
    return 0.5 + 0.125 * agent


def has_metric(controller: str, metric: str, drives: int | None = 0) -> bool:
    if metric in MODEL_METRICS and controller != "arx_efe":
        return False
    return not (metric in CONTROL_METRICS and drives is None)


def mean_ci(mean: float, half: float = HALF) -> MeanCI:
    return MeanCI(mean, half / 1.96, (mean - half, mean + half), 20)


def make_summary(job: int, conditions: dict[str, str] | None = None, agents: int = 2, paired: bool = True,
                 null_ci: tuple[str, int] | None = None, task: Task | None = TASK) -> Summary:
    """A Summary whose statistics encode (job, condition, agent); the first condition is the reference.

    ``null_ci=(condition, agent)``: that row's mean_goal_nll has no CI (n = 1). With a
    ``task`` whose ``drives[i]`` is None, agent i has no control metrics.
    """
    conditions = dict(CONDITIONS if conditions is None else conditions)
    names = list(conditions)
    drives = task.drives if task is not None else (0,) * agents
    out = {}
    for c, (name, controller) in enumerate(conditions.items()):
        rows = []
        for a in range(agents):
            metrics = {m: mean_ci(value(job, c, a, m)) for m in METRICS if has_metric(controller, m, drives[a])}
            if null_ci == (name, a):
                metrics["mean_goal_nll"] = MeanCI(value(job, c, a, "mean_goal_nll"), None, (None, None), 1)
            rows.append(AgentSummary(a, metrics, ShareCI(settled_share(a), (0.25, 0.75), 20), 30.0 + a))
        out[name] = ConditionSummary(controller, 20, c % 2, tuple(rows), {})
    pairs = []
    if paired:
        ref = names[0]
        for c, name in enumerate(names[1:], start=1):
            agents_ = []
            for a in range(agents):
                shared = [m for m in PAIRED if has_metric(conditions[ref], m, drives[a])
                          and has_metric(conditions[name], m, drives[a])]
                agents_.append(PairedAgent(a, {m: PairedStat(mean_ci(paired_value(job, c, a, m), PAIRED_HALF), 0.75,
                                                             (0.5, 0.875), 0.01, None if a == 1 else 0.02, 20)
                                               for m in shared}))
            pairs.append(PairedSummary(ref, name, 20, tuple(agents_)))
    return Summary({"episodes": 20, "job": job}, out, names[0] if paired else None, tuple(pairs), task)


def set_path(config: dict, key: str, v) -> None:
    node = config
    *parents, last = key.split(".")
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = v


def write_job(root: pathlib.Path, name: str, overrides: list[str], summary: Summary | None = None,
              config: dict | None = None, env: dict | None = None) -> pathlib.Path:
    """A job folder: .hydra/overrides.yaml, and where given .hydra/config.yaml, summary.json, run_info.json."""
    d = root / name
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(list(overrides)))
    if config is not None:
        (d / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    if summary is not None:
        summary.save(d / "summary.json")
    if env is not None:
        (d / "run_info.json").write_text(json.dumps({"environment": env, "wall_s": 1.0}))
    return d
