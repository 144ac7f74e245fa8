"""float32 against float64 for ``carx-jax-bench``: the speed, and how far the summary statistics
and the control sequences drift apart on the same noise, at 90 to 10 000 steps (``drift.json``,
the ``float32`` entries of ``bench.json``)."""

from __future__ import annotations

import dataclasses

import numpy as np

from carx_jax import montecarlo, stats
from carx_jax.bench import _cfg, time_engine


def _summary_means(results) -> dict[str, float]:
    summary = stats.summarize({c: (r.summaries, r.per_step) for c, r in results.items()})
    out = {}
    for c, cond in summary.conditions.items():
        for a in cond.agents:
            for key in ("mean_surprise", "mean_goal_nll", "final_error", "final_control"):
                out[f"{c}/agent{a.agent}/{key}"] = a.metrics[key].mean
    return out


#: Episodes per planning preset (horizon > 1) when ``--conditions all`` surveys every preset: at 20 000
#: a horizon-3 Newton preset takes about 5 minutes a call (docs/planning.md has their speed against H).


def float32_drift(episodes: int) -> dict:
    t64 = time_engine(episodes, dtype="float64")
    t32 = time_engine(episodes, dtype="float32")
    m64, m32 = _summary_means(t64["results"]), _summary_means(t32["results"])
    diffs = {k: abs(m64[k] - m32[k]) for k in m64}
    worst = max(diffs, key=diffs.get)
    u64 = t64["results"]["coupled"].summaries["final_control"]
    u32 = t32["results"]["coupled"].summaries["final_control"]
    return {
        "episodes_per_condition": episodes,
        "float64_episodes_per_s": t64["episodes_per_s"],
        "float32_episodes_per_s": t32["episodes_per_s"],
        "speedup_float32": t32["episodes_per_s"] / t64["episodes_per_s"],
        "largest_statistic_change": {"statistic": worst, "abs": diffs[worst], "float64": m64[worst]},
        "share_episodes_final_control_differs": float(np.mean(np.any(u64 != u32, axis=1))),
    }


def horizon_drift(steps_list=(90, 1000, 10000), episodes: int = 200, kept: int = 32) -> list[dict]:
    """float32 against float64 on the same noise, at several horizons (both conditions).

    Per horizon: the share of the first ``kept`` episodes whose control sequence
    differs anywhere, the median first step at which it does, the share of all their
    (step, agent) controls that differ, the largest change of a summary mean over
    ``episodes`` episodes (and which), and the diverged (non-finite) episodes of each.
    """
    rows = []
    for steps in steps_list:
        res = {}
        for dtype in ("float64", "float32"):
            cfg = _cfg(episodes, steps=steps, dtype=dtype, chunk=min(episodes, 1000))
            cfg = dataclasses.replace(cfg, mc=dataclasses.replace(cfg.mc, keep_trajectories=kept))
            res[dtype] = montecarlo.run(cfg)
        m64, m32 = _summary_means(res["float64"]), _summary_means(res["float32"])
        diffs = {k: abs(m64[k] - m32[k]) for k in m64 if m64[k] is not None and m32[k] is not None}
        worst = max(diffs, key=diffs.get)
        differs, first, share = [], [], []
        for c in res["float64"]:
            u64 = np.asarray(res["float64"][c].kept.u, np.float64)
            u32 = np.asarray(res["float32"][c].kept.u, np.float64)
            d = np.any(u64 != u32, axis=2)  # (episodes, steps)
            differs.append(d.any(axis=1))
            first += [int(np.argmax(row)) + 1 for row in d if row.any()]
            share.append(float(np.mean(u64 != u32)))
        rows.append({
            "steps": steps,
            "episodes_per_condition": episodes,
            "share_episodes_controls_differ": float(np.mean(np.concatenate(differs))),
            "median_first_differing_step": float(np.median(first)) if first else None,
            "share_controls_differ": float(np.mean(share)),
            "largest_statistic_change": {"statistic": worst, "abs": diffs[worst], "float64": m64[worst]},
            "diverged": {d: {c: int((~r.summaries["finite"]).sum()) for c, r in res[d].items()} for d in res},
        })
        r = rows[-1]
        print(f"  float32 at {steps:>6} steps: controls differ in {r['share_episodes_controls_differ']:.0%} of "
              f"episodes (median first step {r['median_first_differing_step']}), largest statistic change "
              f"{diffs[worst]:.3g} ({worst}); diverged {r['diverged']['float32']}", flush=True)
    return rows
