"""Summary statistics of batched episodes (per condition and agent, and paired).

Confidence intervals are normal-theory intervals over episodes: every statistic
here is a mean of i.i.d. per-episode values (episodes have independent noise), so
for the episode counts we run (hundreds and more) the CLT interval
mean +- z_{0.975} sd / sqrt(E) is appropriate. Episodes with any non-finite value
are counted as diverged and excluded, never averaged in.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

Z95 = 1.959963984540054  # standard-normal 0.975 quantile


def mean_ci(values: np.ndarray) -> dict[str, float]:
    """Mean, standard error and 95% normal CI over the first axis (finite values only)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    n = v.size
    if n == 0:
        return {"mean": None, "se": None, "ci95": [None, None], "n": 0}
    mean = float(v.mean())
    se = float(v.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
    if not np.isfinite(se):
        return {"mean": mean, "se": None, "ci95": [None, None], "n": n}
    return {"mean": mean, "se": se, "ci95": [mean - Z95 * se, mean + Z95 * se], "n": n}


def finite_episodes(traj) -> np.ndarray:
    """(episodes,) True where every recorded value of the episode is finite."""
    ok = None
    for field in traj:
        a = np.asarray(field)
        f = np.isfinite(a).reshape(a.shape[0], -1).all(axis=1)
        ok = f if ok is None else ok & f
    return ok


def condition_summary(traj, goal_mean: Sequence[float]) -> dict[str, Any]:
    """Per-agent statistics of one condition's Trajectory (episodes, steps, agents)."""
    ok = finite_episodes(traj)
    surprise = np.asarray(traj.surprise)[ok]
    goal_nll = np.asarray(traj.goal_nll)[ok]
    z = np.asarray(traj.z)[ok]
    u = np.asarray(traj.u)[ok]
    agents = []
    for i, m in enumerate(goal_mean):
        agents.append(
            {
                "agent": i,
                "mean_surprise": mean_ci(surprise[:, :, i].mean(axis=1)),
                "mean_goal_nll": mean_ci(goal_nll[:, :, i].mean(axis=1)),
                "final_position": mean_ci(z[:, -1, i]),
                "final_position_abs_error": mean_ci(np.abs(z[:, -1, i] - m)),
                "final_control": mean_ci(u[:, -1, i]),
                "episode0": {
                    "mean_surprise": float(np.asarray(traj.surprise)[0, :, i].mean()),
                    "mean_goal_nll": float(np.asarray(traj.goal_nll)[0, :, i].mean()),
                    "final_position": float(np.asarray(traj.z)[0, -1, i]),
                    "final_control": float(np.asarray(traj.u)[0, -1, i]),
                },
            }
        )
    return {"episodes": int(ok.size), "diverged": int((~ok).sum()), "agents": agents}


def paired_summary(a, b, n_agents: int) -> dict[str, Any]:
    """Per-episode paired differences b - a of mean surprise and mean goal NLL.

    With a = coupled and b = uncoupled, a positive difference means coupling did
    better (lower is better for both). Episodes diverged in either run are excluded.
    """
    ok = finite_episodes(a) & finite_episodes(b)
    out = []
    for i in range(n_agents):
        row = {"agent": i}
        for name in ("surprise", "goal_nll"):
            da = np.asarray(getattr(a, name))[ok, :, i].mean(axis=1)
            db = np.asarray(getattr(b, name))[ok, :, i].mean(axis=1)
            diff = db - da
            row[f"mean_{name}_diff"] = mean_ci(diff)
            row[f"mean_{name}_share_first_better"] = float(np.mean(diff > 0)) if diff.size else None
        out.append(row)
    return {"episodes": int(ok.sum()), "agents": out}


def summarize(trajectories: Mapping[str, Any], goal_mean: Sequence[float]) -> dict[str, Any]:
    """Summary of every condition, plus the paired comparison when both ran."""
    out: dict[str, Any] = {"conditions": {k: condition_summary(t, goal_mean) for k, t in trajectories.items()}}
    if "coupled" in trajectories and "uncoupled" in trajectories:
        out["paired_uncoupled_minus_coupled"] = paired_summary(
            trajectories["coupled"], trajectories["uncoupled"], len(goal_mean)
        )
    return out
