"""``write_report`` and the ``carx-jax-report DIR`` command line."""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
from collections.abc import Sequence
from typing import Any

from carx_jax.io import WriteError
from carx_jax.report.environment import env_warnings
from carx_jax.report.figures import PLOTS_DIR, write_plots
from carx_jax.report.jobs import load_jobs, varying_keys
from carx_jax.report.table import CSV_NAME, rows, write_csv

__all__ = ["PROG", "main", "write_report"]

PROG = "carx-jax-report"


def write_report(dir: str | os.PathLike, out: str | os.PathLike | None = None) -> dict[str, Any]:  # noqa: A002
    """Writes ``sweep.csv`` and ``plots/*.png`` for the multirun folder ``dir``.

    Args:
        dir: The Hydra multirun folder.
        out: Where to write; defaults to ``dir``.

    Returns:
        ``{"csv": path or None, "plots": [paths], "jobs": int, "ok": int, "failed": int,
        "failures": [one line per failed job], "warnings": [lines]}``. With no jobs
        at all nothing is written and ``csv`` is None; with no ok job only the CSV
        (listing the failed jobs) is written.

    Raises:
        FileNotFoundError / NotADirectoryError: ``dir`` is not a folder.
        carx_jax.io.WriteError: a file cannot be written.
    """
    jobs = load_jobs(dir)
    out_dir = pathlib.Path(dir if out is None else out)
    # Failed jobs are named by the overrides that tell them apart, not the constant ones.
    varying = varying_keys(jobs)
    result: dict[str, Any] = {
        "csv": None,
        "plots": [],
        "jobs": len(jobs),
        "ok": sum(j.ok for j in jobs),
        "failed": sum(not j.ok for j in jobs),
        "failures": [f"{j.label(varying)}: {j.reason}" for j in jobs if not j.ok],
        "warnings": [p for j in jobs for p in j.problems] + env_warnings(jobs),
    }
    if not jobs:
        return result
    table, lay = rows(jobs)
    result["csv"] = write_csv(out_dir / CSV_NAME, lay.columns, table)
    if result["ok"]:
        result["plots"] = write_plots(jobs, table, lay, out_dir / PLOTS_DIR)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """Console-script entry point; returns the exit status.

    0 when at least one job finished, 1 when DIR holds no job or every job failed
    (or the output cannot be written), 2 for a DIR that is not a folder or bad arguments.
    """
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Aggregate a carx-jax Hydra multirun folder into sweep.csv and plots.",
    )
    parser.add_argument("dir", metavar="DIR", help="the multirun folder (one subfolder per job)")
    parser.add_argument("--out", metavar="OUTDIR", default=None, help="where to write (default: DIR)")
    parser.add_argument("--quiet", "-q", action="store_true",
                        help="print nothing on stdout (warnings and errors still go to stderr)")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2), already printed
        return exc.code if isinstance(exc.code, int) else 2

    def say(line: str) -> None:
        if not args.quiet:
            print(line)

    def error(msg: str) -> None:
        print(f"{PROG}: error: {msg}", file=sys.stderr)

    root = pathlib.Path(args.dir)
    if not root.exists():
        error(f"{root} does not exist")
        return 2
    if not root.is_dir():
        error(f"{root} is not a directory")
        return 2
    try:
        result = write_report(root, args.out)
    except (OSError, WriteError) as err:
        error(f"cannot write the report: {err}")
        return 1
    for line in result["warnings"]:
        print(f"{PROG}: warning: {line}", file=sys.stderr)
    if result["jobs"] == 0:
        error(f"no jobs in {root} (no subfolder with summary.json, error.json or .hydra/overrides.yaml)")
        return 1
    for line in result["failures"]:
        say(line)
    n_plots = len(result["plots"])
    say(f"{result['jobs']} jobs, {result['ok']} ok, {result['failed']} failed: "
        f"wrote {result['csv']} and {n_plots} plot{'' if n_plots == 1 else 's'}")
    return 0 if result["ok"] else 1
