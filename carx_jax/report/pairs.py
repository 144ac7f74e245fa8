"""Paired comparisons of any two conditions of one run, beyond the run's reference.

A run pairs every condition against one reference (``stats.reference``, in ``summary.md``).
``python -m carx_jax.report.pairs RUN --pair B:A [--pair D:C ...] [--out FILE]`` reads the
run's ``episodes.npz`` and writes a Markdown table with, for each pair, agent and metric,
both conditions' means and the paired difference B - A over the episodes finite in both
(:func:`carx_jax.stats.paired`: its 95% CI, the share of episodes where B is lower, i.e.
better, and the sign test), to ``RUN/pairs.md`` unless ``--out`` says otherwise.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

from carx_jax import stats
from carx_jax.io import atomic_path

METRICS = ("mean_surprise", "mean_goal_nll", "final_error", "control_effort")
LABELS = {"mean_surprise": "surprise", "mean_goal_nll": "goal NLL", "final_error": "final error",
          "control_effort": "control effort"}


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.4g}"


def _per_agent(arrays: dict, condition: str, metric: str) -> np.ndarray | None:
    key = f"{condition}/{metric}"
    if key not in arrays:
        return None
    a = np.asarray(arrays[key], dtype=float)
    return a[:, None] if a.ndim == 1 else a


def rows(arrays: dict, pairs: list[tuple[str, str]]) -> list[dict]:
    """One row per (pair, agent, metric) that both conditions record."""
    conditions = {k.split("/", 1)[0] for k in arrays}
    out = []
    for b, a in pairs:
        for name in (a, b):
            if name not in conditions:
                have = ", ".join(sorted(conditions))
                raise ValueError(f"--pair {b}:{a}: no condition {name!r} in the run (it has {have})")
        for metric in METRICS:
            xa, xb = _per_agent(arrays, a, metric), _per_agent(arrays, b, metric)
            if xa is None or xb is None:
                continue
            for j in range(xa.shape[1]):
                if not (np.isfinite(xa[:, j]).any() and np.isfinite(xb[:, j]).any()):
                    continue  # a metric the agent lacks (a passive agent's control effort)
                p = stats.paired(xa[:, j], xb[:, j])
                ok = np.isfinite(xa[:, j]) & np.isfinite(xb[:, j])
                out.append({"pair": f"{b} - {a}", "agent": j + 1, "metric": LABELS[metric],
                            "first": float(xa[ok, j].mean()), "second": float(xb[ok, j].mean()),
                            "diff": p["diff"]["mean"], "ci": p["diff"]["ci95"], "n": p["n"],
                            "share_better": float(np.mean(xb[ok, j] < xa[ok, j])) if ok.any() else None,
                            "sign_p": p["sign_test_p"]})
    return out


def markdown(table: list[dict], run: str, pairs: list[tuple[str, str]]) -> str:
    lines = [f"# Paired comparisons: {run}", "",
             "diff = second - first per episode (episodes finite in both), mean with its 95% CI; lower is "
             "better, so diff < 0 means the second condition did better; `second better`: the share of "
             "episodes where it is strictly lower. Regenerate: `python -m carx_jax.report.pairs " + run
             + " " + " ".join(f"--pair {b}:{a}" for b, a in pairs) + "`.", "",
             "| second - first | agent | metric | first | second | diff [95% CI] | second better | sign-test p |",
             "|---|---|---|---|---|---|---|---|"]
    for r in table:
        lo, hi = r["ci"] if r["ci"] is not None else (None, None)
        lines.append(f"| {r['pair']} | {r['agent']} | {r['metric']} | {_fmt(r['first'])} | {_fmt(r['second'])} | "
                     f"{_fmt(r['diff'])} [{_fmt(lo)}, {_fmt(hi)}] | {_fmt(r['share_better'])} | "
                     f"{'n/a' if r['sign_p'] is None else format(r['sign_p'], '.2g')} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m carx_jax.report.pairs", description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a run folder (with episodes.npz)")
    ap.add_argument("--pair", action="append", required=True, metavar="SECOND:FIRST",
                    help="two condition names; the table gives SECOND - FIRST (repeatable)")
    ap.add_argument("--out", help="the Markdown file (default RUN/pairs.md)")
    args = ap.parse_args(argv)
    run = pathlib.Path(args.run)
    pairs = []
    for text in args.pair:
        second, sep, first = text.partition(":")
        if not sep or not second or not first:
            ap.error(f"--pair {text!r}: expected SECOND:FIRST, two condition names")
        pairs.append((second, first))
    path = run / "episodes.npz"
    if not path.is_file():
        ap.error(f"{path}: no such file (a run folder holds episodes.npz)")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    try:
        table = rows(arrays, pairs)
    except ValueError as err:
        ap.error(str(err))
    out = pathlib.Path(args.out) if args.out else run / "pairs.md"
    with atomic_path(out) as tmp:
        pathlib.Path(tmp).write_text(markdown(table, args.run, pairs))
    print(f"wrote {out} ({len(table)} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
