"""Synthetic per-episode summaries and per-step sums shaped like the engine's, for the summary tests."""

import numpy as np

#: The metric set of the pre-redesign engine (ARX-EFE agents, two conditions).
OLD_METRICS = ("mean_surprise", "mean_goal_nll", "final_position", "final_error", "final_control")
OLD_PER_STEP = ("surprise", "goal_nll", "position", "control")


def fake_condition(rng, E=60, A=2, T=12, diverged=(), shift=0.0, tol=0.2, metrics=OLD_METRICS,
                   per_step_fields=OLD_PER_STEP, settle=True, extra=()):
    """``(summaries, per_step)`` of one synthetic condition.

    Args:
        rng: a NumPy Generator.
        E, A, T: episodes, agents, steps.
        diverged: episode indices flagged not finite (holding garbage: NaN, inf, 1e6, settle 5).
        shift: moves the outputs and the surprise (to make conditions differ).
        tol: settling band around the goal 1.0.
        metrics: which of ``mean_surprise``, ``mean_goal_nll``, ``final_position``,
            ``final_error``, ``final_control``, ``control_effort`` to record.
        per_step_fields: which per-step fields to record.
        settle: whether to record ``settle_step``.
        extra: names of further (E, A) metrics (uniform draws).
    """
    y = 1.0 + shift + rng.normal(0, 0.3, (E, T, A)).cumsum(axis=1) * 0.1
    surprise = np.abs(rng.normal(shift + 1.0, 0.5, (E, T, A)))
    u = rng.normal(0, 1, (E, T, A))
    goal = 1.0
    within = np.abs(y - goal) < tol
    # 1-based settle step: first k with every j >= k within tol; -1 if the last is not.
    tail_ok = np.flip(np.logical_and.accumulate(np.flip(within, axis=1), axis=1), axis=1)
    first = np.argmax(tail_ok, axis=1) + 1
    all_metrics = {
        "mean_surprise": surprise.mean(axis=1),
        "mean_goal_nll": (0.5 * (y - goal) ** 2).mean(axis=1) + 0.919,
        "final_position": y[:, -1],
        "final_error": np.abs(y[:, -1] - goal),
        "final_control": u[:, -1],
        "control_effort": (u**2).mean(axis=1),
    }
    summaries = {name: all_metrics[name] for name in metrics}
    for name in extra:
        summaries[name] = rng.uniform(0, 1, (E, A))
    if settle:
        summaries["settle_step"] = np.where(tail_ok[:, -1], first, -1).astype(np.int64)
    summaries["finite"] = np.ones(E, dtype=bool)
    bad = np.array(sorted(diverged), dtype=int)
    if bad.size:
        summaries["finite"][bad] = False
        for name in summaries:
            if name in ("finite", "settle_step"):
                continue
            # A diverged episode may hold finite garbage (its trace blew up elsewhere) as well as NaN/inf.
            summaries[name][bad] = 1e6
            summaries[name][bad[::2], 0] = np.nan
            summaries[name][bad[1::2], -1] = np.inf
        if settle:
            summaries["settle_step"][bad] = 5  # garbage that must not be counted
    ok = summaries["finite"]
    traces = {"surprise": surprise, "goal_nll": 0.5 * (y - goal) ** 2 + 0.919, "position": y, "control": u}
    per_step = {
        f: {"s1": traces[f][ok].sum(axis=0), "s2": (traces[f][ok] ** 2).sum(axis=0), "n": np.full(T, int(ok.sum()))}
        for f in per_step_fields
    }
    return summaries, per_step
