"""The ``carx-jax-report`` command: one table and a set of plots for a Hydra sweep.

``carx-jax-report DIR`` reads a Hydra multirun folder (one subfolder per job, as
``carx-jax --multirun ...`` leaves it) and writes

* ``sweep.csv``: one row per (job, condition, agent) with the swept override values,
  every statistic of the job's ``summary.json`` with its 95% CI, and the paired
  comparison of the two conditions; a job without ``summary.json`` (failed or
  interrupted) still gets one row, with status ``failed``, so it is not missed, and
  the report names it with the message of its ``error.json`` when it left one;
* ``plots/<stat>__<key>.png`` and ``plots/paired_<metric>__<key>.png``: each
  statistic against each swept key that takes at least two values.

A job is any subfolder, one or two levels below DIR, that holds ``summary.json``,
``error.json`` or ``.hydra/overrides.yaml``; one with ``error.json`` counts as failed. Every file is written to a temporary name in its folder
and renamed into place. Figures are drawn on :class:`matplotlib.figure.Figure`
objects that pyplot never sees, so no global backend state is touched.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
import math
import os
import pathlib
import re
import sys
from collections import Counter
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from carx_jax.io import atomic_path

__all__ = ["aggregate", "write_report", "main"]

log = logging.getLogger(__name__)

PROG = "carx-jax-report"
#: What carx-jax writes in a multirun job's folder when the job fails (see carx_jax.cli).
ERROR_FILE = "error.json"
CSV_NAME = "sweep.csv"
PLOTS_DIR = "plots"

#: Per-condition statistics (``mean_ci`` dicts in summary.json); each gives 3 columns.
STATS = ("mean_surprise", "mean_goal_nll", "final_position", "final_error", "final_control", "settle_step")
#: Metrics of the paired comparison; each gives 6 columns.
PAIRED_METRICS = ("mean_surprise", "mean_goal_nll", "final_error")
#: Statistics that get a plot against every swept key.
PLOT_STATS = ("mean_surprise", "mean_goal_nll", "final_error", "settled_share")
#: Environment entries of run_info.json that should agree across the jobs of a sweep.
ENV_KEYS = ("carx_jax", "jax", "jaxlib", "numpy", "devices", "x64", "git_commit")
#: More lines than this in one panel and the plot keeps only the most common combination.
MAX_LINES = 8
#: A positive numeric axis spanning more than this factor is drawn on a log scale.
LOG_SPAN = 50.0

_HEAD = ("job", "status")


def _stat_columns() -> list[str]:
    cols = ["condition", "agent", "episodes", "diverged"]
    for s in STATS:
        cols += [s, f"{s}_lo", f"{s}_hi"]
    cols += ["settled_share", "settled_lo", "settled_hi", "settle_step_median"]
    for m in PAIRED_METRICS:
        p = f"paired_{m}"
        cols += [f"{p}_diff", f"{p}_diff_lo", f"{p}_diff_hi", f"{p}_share_first_better",
                 f"{p}_wilcoxon_p", f"{p}_sign_p"]
    return cols


_TAIL = tuple(_stat_columns())
_RESERVED = frozenset(_HEAD + _TAIL)

# (mean column, lower CI column, upper CI column) of each plotted statistic.
_PLOT_COLUMNS = {s: (s, f"{s}_lo", f"{s}_hi") for s in STATS}
_PLOT_COLUMNS["settled_share"] = ("settled_share", "settled_lo", "settled_hi")
_PAIRED_COLUMNS = {m: (f"paired_{m}_diff", f"paired_{m}_diff_lo", f"paired_{m}_diff_hi") for m in PAIRED_METRICS}


# --------------------------------------------------------------------------- jobs


@dataclasses.dataclass
class _Job:
    name: str                      # folder relative to DIR, "/"-separated ("." for DIR itself)
    path: pathlib.Path
    overrides: list[str]           # every override string, as written
    swept: dict[str, str]          # the kept overrides: key -> value as written
    summary: dict | None           # None when the job failed
    reason: str | None             # why it counts as failed
    env: dict | None               # run_info.json's "environment", when present
    problems: list[str]            # unreadable side files (reported as warnings)

    @property
    def ok(self) -> bool:
        return self.summary is not None

    def label(self, varying: Iterable[str] | None = None) -> str:
        """``job NAME (k=v, ...)``, showing the ``varying`` keys (all kept overrides
        when it has none of them)."""
        varying = set(varying or ())
        items = [(k, v) for k, v in self.swept.items() if k in varying] or list(self.swept.items())
        shown = ", ".join(f"{k}={v}" for k, v in items)
        return f"job {self.name} ({shown})" if shown else f"job {self.name}"


def _is_job(d: pathlib.Path) -> bool:
    return any((d / f).is_file() for f in ("summary.json", ERROR_FILE, ".hydra/overrides.yaml"))


def _subdirs(d: pathlib.Path) -> list[pathlib.Path]:
    try:
        return [c for c in d.iterdir() if c.is_dir() and not c.name.startswith(".")]
    except OSError:
        return []


def _natural_key(name: str) -> tuple:
    return tuple((0, int(p), "") if p.isdigit() else (1, 0, p) for p in name.split("/"))


def _find_job_dirs(root: pathlib.Path) -> list[pathlib.Path]:
    """Job folders one or two levels below ``root`` (a job folder is not searched further).

    When there is none and ``root`` itself is a job (a single, non-multirun output
    folder), that one job is returned.
    """
    found = []
    for child in _subdirs(root):
        if _is_job(child):
            found.append(child)
        else:
            found.extend(g for g in _subdirs(child) if _is_job(g))
    if not found and _is_job(root):
        found.append(root)
    return found


def _parse_override(text: str) -> tuple[str, str] | None:
    """``key=value`` of a kept override, or None for the ignored ones.

    ``+``/``++`` prefixes are dropped (so ``+a=1`` and ``a=1`` are the same key);
    ``sweep`` (the preset selector), ``hydra.*`` and ``mc.*`` and deletions
    (``~key``) are ignored.
    """
    text = text.strip()
    if text.startswith("~"):
        return None
    key, sep, value = text.partition("=")
    if not sep:
        return None
    key = key.strip().lstrip("+")
    root = re.split(r"[./@]", key, maxsplit=1)[0]
    if not key or root in ("sweep", "hydra", "mc"):
        return None
    return key, value.strip()


def _read_overrides(path: pathlib.Path) -> list[str]:
    from omegaconf import OmegaConf  # hydra-core's dependency; imported only when needed

    data = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
    if data is None:
        return []
    if not isinstance(data, list):
        raise ValueError("not a YAML list")
    return [str(x) for x in data]


def _read_json(path: pathlib.Path) -> Any:
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def _error_reason(path: pathlib.Path) -> str:
    """``failed: <message>`` from a job's error.json (the message names field, value and what is allowed)."""
    try:
        data = _read_json(path)
    except (OSError, ValueError) as err:
        return f"failed ({ERROR_FILE} unreadable: {type(err).__name__}: {err})"
    message = data.get("error") if isinstance(data, dict) else None
    if not isinstance(message, str) or not message.strip():
        return f"failed ({ERROR_FILE} has no message)"
    kind = data.get("type")
    return f"failed: {message}" + (f" ({kind})" if isinstance(kind, str) and kind != "ConfigError" else "")


def _load_job(root: pathlib.Path, d: pathlib.Path) -> _Job:
    name = "." if d == root else d.relative_to(root).as_posix()
    problems: list[str] = []
    overrides: list[str] = []
    ov_path = d / ".hydra" / "overrides.yaml"
    if ov_path.is_file():
        try:
            overrides = _read_overrides(ov_path)
        except Exception as err:  # noqa: BLE001 - any unreadable file is reported, not fatal
            problems.append(f"job {name}: cannot read .hydra/overrides.yaml ({type(err).__name__}: {err})")
    swept: dict[str, str] = {}
    for text in overrides:
        kv = _parse_override(text)
        if kv is not None:
            swept[kv[0]] = kv[1]

    summary, reason = None, None
    s_path = d / "summary.json"
    e_path = d / ERROR_FILE
    if e_path.is_file():
        # The job's last attempt failed (carx-jax writes error.json instead of results);
        # a summary.json beside it would be an earlier attempt's, not this config's.
        reason = _error_reason(e_path)
    elif not s_path.is_file():
        reason = "no summary.json (failed or unfinished)"
    else:
        try:
            data = _read_json(s_path)
        except (OSError, ValueError) as err:
            reason = f"summary.json unreadable ({type(err).__name__}: {err})"
        else:
            if not isinstance(data, dict) or not isinstance(data.get("conditions"), dict) or not data["conditions"]:
                reason = "summary.json has no conditions"
            else:
                summary = data

    env = None
    r_path = d / "run_info.json"
    if r_path.is_file():
        try:
            info = _read_json(r_path)
            env = info.get("environment") if isinstance(info, dict) else None
            if env is not None and not isinstance(env, dict):
                env = None
        except (OSError, ValueError) as err:
            problems.append(f"job {name}: cannot read run_info.json ({type(err).__name__}: {err})")
    return _Job(name, d, overrides, swept, summary, reason, env, problems)


def _load_jobs(root: str | os.PathLike) -> list[_Job]:
    root = pathlib.Path(root)
    if not root.exists():
        raise FileNotFoundError(f"{root} does not exist")
    if not root.is_dir():
        raise NotADirectoryError(f"{root} is not a directory")
    jobs = [_load_job(root, d) for d in _find_job_dirs(root)]
    jobs.sort(key=lambda j: _natural_key(j.name))
    return jobs


def _swept_keys(jobs: Iterable[_Job]) -> list[str]:
    keys: dict[str, None] = {}
    for j in jobs:
        for k in j.swept:
            keys.setdefault(k, None)
    return list(keys)


def _key_columns(keys: Sequence[str]) -> dict[str, str]:
    """CSV column of each swept key: the key itself, or ``override:<key>`` where it
    would clash with a fixed column (``agent=...`` selects a config group)."""
    return {k: (f"override:{k}" if k in _RESERVED else k) for k in keys}


# --------------------------------------------------------------------------- rows


def _num(x: Any) -> int | float | None:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return None
    return x


def _ci(d: Any, key: str = "ci95") -> tuple[Any, Any]:
    ci = d.get(key) if isinstance(d, dict) else None
    if isinstance(ci, (list, tuple)) and len(ci) == 2:
        return _num(ci[0]), _num(ci[1])
    return None, None


def _dict(x: Any) -> dict:
    return x if isinstance(x, dict) else {}


def _agent_id(entry: dict, index: int) -> Any:
    a = entry.get("agent", index)
    return a if isinstance(a, (int, str)) and not isinstance(a, bool) else index


def _blank_row(job: _Job, keycols: dict[str, str]) -> dict[str, Any]:
    row: dict[str, Any] = {"job": job.name, "status": "ok" if job.ok else "failed"}
    for k, col in keycols.items():
        row[col] = job.swept.get(k)
    for col in _TAIL:
        row[col] = None
    return row


def _paired_by_agent(summary: dict) -> tuple[dict[Any, dict], tuple[str, ...]]:
    paired = _dict(summary.get("paired"))
    agents = paired.get("agents")
    if not isinstance(agents, list):
        return {}, ()
    by_agent = {_agent_id(a, i): a for i, a in enumerate(agents) if isinstance(a, dict)}
    pair = tuple(c for c in (paired.get("first"), paired.get("second")) if isinstance(c, str))
    return by_agent, pair


def _job_rows(job: _Job, keycols: dict[str, str]) -> list[dict[str, Any]]:
    if not job.ok:
        return [_blank_row(job, keycols)]
    summary = job.summary
    paired, pair = _paired_by_agent(summary)
    rows = []
    for cond, data in summary["conditions"].items():
        data = _dict(data)
        agents = data.get("agents")
        agents = [a for a in agents if isinstance(a, dict)] if isinstance(agents, list) else []
        for i, a in enumerate(agents):
            row = _blank_row(job, keycols)
            agent = _agent_id(a, i)
            row.update(condition=cond, agent=agent, episodes=_num(data.get("episodes")),
                       diverged=_num(data.get("diverged")))
            for s in STATS:
                st = _dict(a.get(s))
                row[s] = _num(st.get("mean"))
                row[f"{s}_lo"], row[f"{s}_hi"] = _ci(st)
            settled = _dict(a.get("settled"))
            row["settled_share"] = _num(settled.get("share"))
            row["settled_lo"], row["settled_hi"] = _ci(settled)
            row["settle_step_median"] = _num(a.get("settle_step_median"))
            # The paired columns go on both rows of the compared conditions (when the
            # summary does not name them, on every condition row).
            if agent in paired and (not pair or cond in pair):
                pa = paired[agent]
                for m in PAIRED_METRICS:
                    pm = _dict(pa.get(m))
                    diff = _dict(pm.get("diff"))
                    p = f"paired_{m}"
                    row[f"{p}_diff"] = _num(diff.get("mean"))
                    row[f"{p}_diff_lo"], row[f"{p}_diff_hi"] = _ci(diff)
                    row[f"{p}_share_first_better"] = _num(pm.get("share_first_better"))
                    row[f"{p}_wilcoxon_p"] = _num(pm.get("wilcoxon_p"))
                    row[f"{p}_sign_p"] = _num(pm.get("sign_test_p"))
            rows.append(row)
    if not rows:  # conditions without agents: keep the job visible
        rows.append(_blank_row(job, keycols))
    return rows


def _rows(jobs: Sequence[_Job]) -> tuple[list[dict[str, Any]], list[str]]:
    keycols = _key_columns(_swept_keys(jobs))
    columns = list(_HEAD) + list(keycols.values()) + list(_TAIL)
    rows = [r for j in jobs for r in _job_rows(j, keycols)]
    return rows, columns


def aggregate(dir: str | os.PathLike) -> list[dict[str, Any]]:  # noqa: A002 - the documented name
    """The rows of ``sweep.csv`` for the multirun folder ``dir``.

    Each row is a dict with the same keys, in column order: ``job``, ``status``, one
    per swept key, then ``condition``, ``agent``, the statistics and the paired
    columns. Missing values are None; swept values are strings, as written in
    the overrides. Rows come in job order (numerically for integer folder names),
    then condition order of summary.json, then agent order.

    Raises:
        FileNotFoundError / NotADirectoryError: ``dir`` is not a folder.
    """
    return _rows(_load_jobs(dir))[0]


# --------------------------------------------------------------------------- csv


def _cell(x: Any) -> str:
    if x is None:
        return ""
    if isinstance(x, float):
        return repr(x)
    return str(x)


def _write_csv(path: pathlib.Path, columns: Sequence[str], rows: Sequence[dict]) -> pathlib.Path:
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(columns)
            for r in rows:
                w.writerow([_cell(r.get(c)) for c in columns])
    return path


# --------------------------------------------------------------------------- environment


_MISSING = object()


def _env_text(v: Any) -> str:
    if v is _MISSING:
        return "(missing)"
    return v if isinstance(v, str) else json.dumps(v)


def _env_warnings(jobs: Sequence[_Job]) -> list[str]:
    envs = [(j.name, j.env) for j in jobs if j.env is not None]
    out = []
    for key in ENV_KEYS:
        if not any(key in e for _, e in envs):
            continue
        groups: dict[str, list[str]] = {}
        for name, e in envs:
            groups.setdefault(_env_text(e.get(key, _MISSING)), []).append(name)
        if len(groups) > 1:
            parts = []
            for value, names in groups.items():
                shown = ", ".join(names[:5]) + (f", ... ({len(names)} in all)" if len(names) > 5 else "")
                parts.append(f"{value} (job{'s' if len(names) > 1 else ''} {shown})")
            out.append(f"jobs ran in different environments: {key} is " + "; ".join(parts))
    return out


# --------------------------------------------------------------------------- plots


def _as_float(v: str | None) -> float | None:
    try:
        x = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _distinct(values: Iterable) -> list:
    return list(dict.fromkeys(values))


def _use_log(xs: Sequence[float]) -> bool:
    return bool(xs) and min(xs) > 0 and max(xs) / min(xs) > LOG_SPAN


def _safe_name(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]", "_", key)


@dataclasses.dataclass
class _Plan:
    """Which jobs one plot against ``key`` draws, and how they split into lines."""

    key: str
    jobs: list[_Job]
    others: list[str]              # other swept keys that vary among ``jobs`` (one line per combination)
    note: str | None               # set when the jobs were cut down to the most common combination


def _plan(jobs: Sequence[_Job], key: str, keys: Sequence[str], lines_per_combo: int) -> _Plan | None:
    """Jobs and line split of one plot against ``key``; None when ``key`` takes < 2 values.

    Nothing is averaged: every other varying key splits the lines. When that gives
    more than :data:`MAX_LINES` lines (``lines_per_combo`` per combination of the
    other keys), only the jobs where each other key takes its most common value are kept.
    """
    sel = [j for j in jobs if key in j.swept]
    if len(_distinct(j.swept[key] for j in sel)) < 2:
        return None
    others = [k for k in keys if k != key and len(_distinct(j.swept.get(k, "") for j in sel)) > 1]
    combos = _distinct(tuple(j.swept.get(k, "") for k in others) for j in sel)
    note = None
    if others and lines_per_combo * len(combos) > MAX_LINES:
        modes = {k: Counter(j.swept.get(k, "") for j in sel).most_common(1)[0][0] for k in others}
        sel = [j for j in sel if all(j.swept.get(k, "") == v for k, v in modes.items())]
        note = "only jobs with " + ", ".join(f"{k}={v}" for k, v in modes.items()) + " (most common values)"
        others = []
        if len(_distinct(j.swept[key] for j in sel)) < 2:
            return None
    return _Plan(key, sel, others, note)


# A line: label -> {agent: [(x value as written, y, lo, hi), ...]}
_Lines = dict[str, dict[Any, list[tuple[str, Any, Any, Any]]]]


def _collect_lines(plan: _Plan, rows_of: dict[str, list[dict]], cols: tuple[str, str, str],
                   paired: bool) -> _Lines:
    lines: _Lines = {}
    for job in plan.jobs:
        combo = ", ".join(f"{k}={job.swept.get(k, '')}" for k in plan.others)
        seen_agents = set()
        for r in rows_of[job.name]:
            if r["agent"] is None:
                continue
            if paired:
                # The paired columns are repeated on both condition rows: take one.
                if r["agent"] in seen_agents or r[cols[0]] is None:
                    continue
                seen_agents.add(r["agent"])
                label = combo or "paired"
            else:
                label = f"{r['condition']}, {combo}" if combo else str(r["condition"])
            lines.setdefault(label, {}).setdefault(r["agent"], []).append(
                (job.swept[plan.key], r[cols[0]], r[cols[1]], r[cols[2]]))
    return lines


def _f(x: Any) -> float:
    return float(x) if _num(x) is not None else math.nan


def _draw(lines: _Lines, key: str, ylabel: str, title: str, zero_line: bool) -> Figure | None:
    """One panel per agent, one errorbar line per entry of ``lines``; None if nothing is finite."""
    points = [p for by_agent in lines.values() for pts in by_agent.values() for p in pts]
    if not any(math.isfinite(_f(p[1])) for p in points):
        return None
    values = _distinct(p[0] for p in points)
    numeric = all(_as_float(v) is not None for v in values)
    if numeric:
        position = {v: _as_float(v) for v in values}
        log_x = _use_log(list(position.values()))
    else:
        position = {v: float(i) for i, v in enumerate(values)}
        log_x = False
    agents = sorted({a for by_agent in lines.values() for a in by_agent}, key=lambda a: (str(type(a)), a))

    n = len(agents)
    title_lines = title.count("\n") + 1
    # Fixed margins (in inches) instead of a layout engine: several times faster to save.
    width, height = 0.9 + 4.0 * n, 3.6 + 0.2 * title_lines
    fig = Figure(figsize=(width, height))
    fig.subplots_adjust(left=0.8 / width, right=1 - 0.15 / width, bottom=0.55 / height,
                        top=1 - (0.45 + 0.2 * title_lines) / height, wspace=0.9 / 4.0)
    axes = fig.subplots(1, n, squeeze=False)[0]
    n_lines = len(lines)
    for ax, agent in zip(axes, agents):
        for i, (label, by_agent) in enumerate(lines.items()):
            pts = sorted(by_agent.get(agent, []), key=lambda p: position[p[0]])
            if not pts:
                continue
            x = np.array([position[p[0]] for p in pts])
            if not numeric and n_lines > 1:  # dodge so that the error bars do not overlap
                x = x + 0.2 * (i / (n_lines - 1) - 0.5)
            y = np.array([_f(p[1]) for p in pts])
            lo = np.array([_f(p[2]) for p in pts])
            hi = np.array([_f(p[3]) for p in pts])
            yerr = np.clip(np.vstack([y - lo, hi - y]), 0.0, None)  # NaN (no CI) stays NaN: no bar
            ax.errorbar(x, y, yerr=yerr, marker="o", ms=4, capsize=3, lw=1.2, label=label)
        if zero_line:
            ax.axhline(0.0, color="0.4", lw=0.8, ls="--", zorder=0)
        if log_x:
            ax.set_xscale("log")
        if not numeric:
            ax.set_xticks([position[v] for v in values], [str(v) for v in values])
        ax.set_xlabel(key)
        ax.set_title(f"agent {int(agent) + 1} (mass {int(agent) + 1})")  # as in the run's figures
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel(ylabel)
    if n_lines > 1:
        axes[-1].legend(fontsize="small", frameon=False)
    fig.suptitle(title, fontsize="medium")
    return fig


def _save(fig: Figure, path: pathlib.Path) -> pathlib.Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    return path


def _pair_names(jobs: Sequence[_Job]) -> tuple[str, str]:
    for j in jobs:
        p = _dict(j.summary.get("paired"))
        if isinstance(p.get("first"), str) and isinstance(p.get("second"), str):
            return p["first"], p["second"]
    return "first", "second"


def _write_plots(jobs: Sequence[_Job], rows: Sequence[dict], plots_dir: pathlib.Path) -> list[pathlib.Path]:
    ok = [j for j in jobs if j.ok]
    keys = _swept_keys(ok)
    rows_of: dict[str, list[dict]] = {}
    for r in rows:
        rows_of.setdefault(r["job"], []).append(r)
    first, second = _pair_names(ok)
    written = []
    for key in keys:
        conds = _distinct(r["condition"] for j in ok if key in j.swept for r in rows_of[j.name]
                          if r["condition"] is not None)
        specs = [(s, _PLOT_COLUMNS[s], False, s, max(len(conds), 1)) for s in PLOT_STATS]
        # carx_jax.stats.paired: diff = second - first, lower is better, so > 0 favours first.
        specs += [(f"paired_{m}", _PAIRED_COLUMNS[m], True, f"{m}: {second} - {first}", 1)
                  for m in PAIRED_METRICS]
        for name, cols, paired, ylabel, per_combo in specs:
            plan = _plan(ok, key, keys, per_combo)
            if plan is None:
                log.debug("no plot %s against %s: fewer than 2 values", name, key)
                continue
            lines = _collect_lines(plan, rows_of, cols, paired)
            title = f"{name} vs {key} (95% CI)"
            if paired:
                title = f"paired {name[len('paired_'):]} vs {key} (95% CI; > 0: {first} better)"
            if plan.note:
                title += f"\n{plan.note}"
            fig = _draw(lines, key, ylabel, title, zero_line=paired)
            if fig is None:
                log.debug("no plot %s against %s: no values", name, key)
                continue
            written.append(_save(fig, plots_dir / f"{name}__{_safe_name(key)}.png"))
    return written


# --------------------------------------------------------------------------- report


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
    """
    jobs = _load_jobs(dir)
    out_dir = pathlib.Path(dir if out is None else out)
    warnings = [p for j in jobs for p in j.problems] + _env_warnings(jobs)
    # Failed jobs are named by the overrides that tell them apart, not the constant ones.
    varying = [k for k in _swept_keys(jobs) if len(_distinct(j.swept.get(k) for j in jobs)) > 1]
    result: dict[str, Any] = {
        "csv": None,
        "plots": [],
        "jobs": len(jobs),
        "ok": sum(j.ok for j in jobs),
        "failed": sum(not j.ok for j in jobs),
        "failures": [f"{j.label(varying)}: {j.reason}" for j in jobs if not j.ok],
        "warnings": warnings,
    }
    if not jobs:
        return result
    rows, columns = _rows(jobs)
    result["csv"] = _write_csv(out_dir / CSV_NAME, columns, rows)
    if result["ok"]:
        result["plots"] = _write_plots(jobs, rows, out_dir / PLOTS_DIR)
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
    except OSError as err:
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


if __name__ == "__main__":
    sys.exit(main())
