"""What coupling buys as a chain grows: a sweep's jobs summarised over their agents, against N.

``python -m carx_jax.report.chain DIR`` reads a multirun folder whose jobs differ in
the number of agents (``sweeps/chain.yaml``: chains of 2 to 8 masses, each job
running several coupling conditions on common noise) and writes, next to
``carx-jax-report``'s per-agent ``sweep.csv``,

* ``chain.csv``: one row per (job, condition) with the number of agents N, the
  regressor length D of a coupled agent, and for each metric the per-episode
  mean over the agents (for settling: the step from which every mass stays
  settled, episodes where one never does left out, and the share of episodes
  where all settle): its mean with a 95% CI, and its paired difference with
  the reference condition (condition - reference, CI, and the share of episodes
  where the condition is better, i.e. lower); then the job's throughput;
* ``chain.md``: the same as a Markdown table;
* ``chain.png``: the four metrics and the throughput against N, one line per
  condition.

Averaging over agents first makes one number per episode, so the CI and the
paired comparison are the ordinary ones of :func:`carx_jax.stats.mean_ci` over
episodes. Throughput is episodes x conditions per second of the chunks after the
first (the first call compiles), from the job's ``run_info.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import sys

import numpy as np

from carx_jax import stats
from carx_jax.io import atomic_path

METRICS = ("mean_surprise", "mean_goal_nll", "final_error", "settle_step")
LABELS = {"mean_surprise": "surprise", "mean_goal_nll": "goal NLL", "final_error": "final error",
          "settle_step": "settling step (all masses)"}


def _per_episode(arrays, condition: str, metric: str) -> np.ndarray:
    """One number per episode: the mean over the agents; for the settling step the last agent's
    (the step from which every mass stays settled), NaN where some mass never settles (-1)."""
    a = np.asarray(arrays[f"{condition}/{metric}"], float)
    if metric == "settle_step":
        return np.where(np.all(a >= 1, axis=1), a.max(axis=1), np.nan)
    return a.mean(axis=1)


def _jobs(root: pathlib.Path) -> list[pathlib.Path]:
    return sorted((p for p in root.iterdir() if p.is_dir() and (p / "episodes.npz").exists()),
                  key=lambda p: int(p.name) if p.name.isdigit() else p.name)


def _fmt(x: float | None, digits: int = 4) -> str:
    return "" if x is None else f"{x:.{digits}g}"


def summarise(root: str | pathlib.Path) -> list[dict]:
    """The rows of chain.csv (see the module docstring)."""
    root = pathlib.Path(root)
    rows = []
    for job in _jobs(root):
        arrays = np.load(job / "episodes.npz")
        summary = json.loads((job / "summary.json").read_text())
        info = json.loads((job / "run_info.json").read_text())
        names = list(summary.get("condition_order") or sorted({k.split("/")[0] for k in arrays.files}))
        reference = summary.get("reference") or names[0]
        cfg = json.loads((job / "mc_config.json").read_text())
        agent = cfg.get("agent", {})
        per = {c: {m: _per_episode(arrays, c, m) for m in METRICS} for c in names}
        n_agents = int(np.asarray(arrays[f"{names[0]}/{METRICS[0]}"]).shape[1])
        episodes = int(np.asarray(arrays[f"{names[0]}/{METRICS[0]}"]).shape[0])
        dim = agent.get("memory_y", 2) + (n_agents - 1) * (agent.get("memory_other_y", 2)
                                                         + agent.get("memory_other_u", 0)) + agent.get("memory_u", 2)
        sec = info.get("seconds", {})
        chunk = int(info.get("execution", {}).get("mc", {}).get("chunk_size", episodes))
        warm_s = sec.get("chunks", 0.0) - sec.get("first_call_with_compile", 0.0)
        warm_eps = episodes - min(chunk, episodes)
        throughput = warm_eps * len(names) / warm_s if warm_eps > 0 and warm_s > 0 else None
        for c in names:
            row = {"job": job.name, "n_agents": n_agents, "regressor_dim": dim, "condition": c,
                   "reference": reference, "episodes": episodes}
            for m in METRICS:
                ci = stats.mean_ci(per[c][m])
                row[m], (row[f"{m}_lo"], row[f"{m}_hi"]) = ci["mean"], ci["ci95"]
                if c != reference:
                    diff = per[c][m] - per[reference][m]
                    dci = stats.mean_ci(diff)
                    row[f"paired_{m}_diff"], (row[f"paired_{m}_lo"], row[f"paired_{m}_hi"]) = dci["mean"], dci["ci95"]
                    ok = np.isfinite(diff)
                    row[f"paired_{m}_share_better"] = float(np.mean(diff[ok] < 0)) if ok.any() else None
            settled = np.isfinite(per[c]["settle_step"])
            share = stats.proportion_ci(int(settled.sum()), episodes)
            row["settled_share"], (row["settled_lo"], row["settled_hi"]) = share["share"], share["ci95"]
            row["episodes_per_s_warm"] = throughput
            row["seconds_total"] = sec.get("total")
            rows.append(row)
    return rows


def _columns(rows: list[dict]) -> list[str]:
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    return cols


def write_csv(rows: list[dict], path: pathlib.Path) -> None:
    cols = _columns(rows)
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})


def markdown(rows: list[dict]) -> str:
    head = ["N", "D", "condition"] + [LABELS[m] for m in METRICS] + ["all settled", "episodes/s (warm)"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r["n_agents"]), str(r["regressor_dim"]), r["condition"]]
        for m in METRICS:
            cell = f"{_fmt(r[m])} [{_fmt(r[f'{m}_lo'])}, {_fmt(r[f'{m}_hi'])}]"
            if f"paired_{m}_diff" in r:
                better = r[f"paired_{m}_share_better"]
                cell += (f"<br>diff {_fmt(r[f'paired_{m}_diff'], 3)} [{_fmt(r[f'paired_{m}_lo'], 3)}, "
                         f"{_fmt(r[f'paired_{m}_hi'], 3)}]" + ("" if better is None else f", better in {100 * better:.0f}%"))
            cells.append(cell)
        cells.append(f"{100 * r['settled_share']:.1f}%")
        cells.append("" if r["episodes_per_s_warm"] is None else f"{r['episodes_per_s_warm']:,.0f}")
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def figure(rows: list[dict], path: pathlib.Path) -> None:
    from matplotlib.figure import Figure

    conds = list(dict.fromkeys(r["condition"] for r in rows))
    fig = Figure(figsize=(4.0 * (len(METRICS) + 1), 3.4), layout="constrained")
    axes = fig.subplots(1, len(METRICS) + 1)
    for c in conds:
        rs = sorted((r for r in rows if r["condition"] == c), key=lambda r: r["n_agents"])
        n = np.array([r["n_agents"] for r in rs])
        for ax, m in zip(axes, METRICS):
            nan = float("nan")
            val = lambda r, k: nan if r[k] is None else r[k]  # noqa: E731  (no estimate: a gap)
            mean = np.array([val(r, m) for r in rs], float)
            err = np.array([[val(r, m) - val(r, f"{m}_lo"), val(r, f"{m}_hi") - val(r, m)] for r in rs], float).T
            ax.errorbar(n, mean, yerr=err, marker="o", ms=4, capsize=2, label=c)
    for ax, m in zip(axes, METRICS):
        ax.set(xlabel="masses N", title=f"{LABELS[m]} (mean over masses, 95% CI)")
        ax.grid(alpha=0.3)
    jobs = sorted({(r["n_agents"], r["episodes_per_s_warm"]) for r in rows if r["episodes_per_s_warm"]})
    if jobs:
        axes[-1].plot([j[0] for j in jobs], [j[1] for j in jobs], marker="o", color="k")
    axes[-1].set(xlabel="masses N", ylabel="episodes/s (all conditions, warm)", title="throughput", yscale="log")
    axes[-1].grid(alpha=0.3)
    axes[0].legend()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m carx_jax.report.chain", description=__doc__.splitlines()[0])
    parser.add_argument("dir", help="the multirun folder (e.g. results/chain)")
    args = parser.parse_args(argv)
    root = pathlib.Path(args.dir)
    if not root.is_dir():
        print(f"{root}: not a folder", file=sys.stderr)
        return 2
    rows = summarise(root)
    if not rows:
        print(f"{root}: no job folders with episodes.npz", file=sys.stderr)
        return 2
    write_csv(rows, root / "chain.csv")
    with atomic_path(root / "chain.md") as tmp:
        pathlib.Path(tmp).write_text(markdown(rows))
    figure(rows, root / "chain.png")
    print(f"{len(rows)} rows from {len({r['job'] for r in rows})} jobs: wrote {root}/chain.csv, chain.md, chain.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
