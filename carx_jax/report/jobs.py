"""Finding and loading the job folders of a Hydra multirun folder.

A job is any subfolder, one or two levels below the multirun folder, that holds
``summary.json``, ``error.json`` or ``.hydra/overrides.yaml`` (a job folder is not
searched further); when there is none and the folder itself is a job (a single
run), that one. A job is ``ok`` when its summary.json loads as a
:class:`carx_jax.summary.Summary`; it is failed when it left ``error.json`` (its
last attempt failed: a summary.json beside it is an earlier attempt's), has no
summary.json, or its summary.json does not load (the :class:`SummaryError`
message is the reason).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Iterable
from typing import Any

from carx_jax.report import swept
from carx_jax.summary import Summary, SummaryError

__all__ = ["ERROR_FILE", "Job", "find_job_dirs", "load_job", "load_jobs", "natural_key", "swept_keys",
           "varying_keys"]

#: What carx-jax writes in a multirun job's folder when the job fails (see carx_jax.cli).
ERROR_FILE = "error.json"
SUMMARY_FILE = "summary.json"
OVERRIDES_FILE = ".hydra/overrides.yaml"
CONFIG_FILE = ".hydra/config.yaml"


@dataclasses.dataclass
class Job:
    """One job folder of a sweep, as read."""

    name: str                      # folder relative to DIR, "/"-separated ("." for DIR itself)
    path: pathlib.Path
    overrides: list[str]           # every override string, as written
    written: dict[str, str]        # the kept overrides: key -> value text as written
    swept: dict[str, Any]          # the kept overrides: key -> typed value (see carx_jax.report.swept)
    summary: Summary | None        # None when the job failed
    reason: str | None             # why it counts as failed
    env: dict | None               # run_info.json's "environment", when present
    problems: list[str]            # unreadable side files and the like (reported as warnings)

    @property
    def ok(self) -> bool:
        return self.summary is not None

    def group(self, key: str) -> str | None:
        """The swept value of ``key`` as text, for grouping and labels (None: the job has no such key)."""
        return swept.text(self.swept[key]) if key in self.swept else None

    def label(self, varying: Iterable[str] | None = None) -> str:
        """``job NAME (k=v, ...)`` with the overrides as written, showing the ``varying`` keys
        (all kept overrides when it has none of them)."""
        varying = set(varying or ())
        items = [(k, v) for k, v in self.written.items() if k in varying] or list(self.written.items())
        shown = ", ".join(f"{k}={v}" for k, v in items)
        return f"job {self.name} ({shown})" if shown else f"job {self.name}"


def _is_job(d: pathlib.Path) -> bool:
    return any((d / f).is_file() for f in (SUMMARY_FILE, ERROR_FILE, OVERRIDES_FILE))


def _subdirs(d: pathlib.Path) -> list[pathlib.Path]:
    try:
        return [c for c in d.iterdir() if c.is_dir() and not c.name.startswith(".")]
    except OSError:
        return []


def natural_key(name: str) -> tuple:
    """Sort key of a job name: integer parts numerically (``a/2`` before ``a/10``)."""
    return tuple((0, int(p), "") if p.isdigit() else (1, 0, p) for p in name.split("/"))


def find_job_dirs(root: pathlib.Path) -> list[pathlib.Path]:
    """Job folders one or two levels below ``root``, or ``root`` itself when it is the only job."""
    found = []
    for child in _subdirs(root):
        if _is_job(child):
            found.append(child)
        else:
            found.extend(g for g in _subdirs(child) if _is_job(g))
    if not found and _is_job(root):
        found.append(root)
    return found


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


def _problem(name: str, what: str, err: BaseException) -> str:
    return f"job {name}: cannot read {what} ({type(err).__name__}: {err})"


def _swept(d: pathlib.Path, name: str, problems: list[str]) -> tuple[list[str], dict[str, str], dict[str, Any]]:
    overrides: list[str] = []
    if (d / OVERRIDES_FILE).is_file():
        try:
            overrides = swept.read_overrides(d / OVERRIDES_FILE)
        except Exception as err:  # noqa: BLE001 - any unreadable file is reported, not fatal
            problems.append(_problem(name, OVERRIDES_FILE, err))
    written: dict[str, str] = {}
    for text in overrides:
        kv = swept.parse_override(text)
        if kv is not None:
            written[kv[0]] = kv[1]
    config = None
    if written and (d / CONFIG_FILE).is_file():
        try:
            config = swept.read_config(d / CONFIG_FILE)
        except Exception as err:  # noqa: BLE001 - the override texts are typed instead
            problems.append(_problem(name, CONFIG_FILE, err) + "; its overrides are read as written")
    return overrides, written, {k: swept.swept_value(config, k, v) for k, v in written.items()}


def _summary(d: pathlib.Path, name: str, problems: list[str]) -> tuple[Summary | None, str | None]:
    if (d / ERROR_FILE).is_file():
        return None, _error_reason(d / ERROR_FILE)
    if not (d / SUMMARY_FILE).is_file():
        return None, f"no {SUMMARY_FILE} (failed or unfinished)"
    try:
        summary = Summary.load(d / SUMMARY_FILE)
    except SummaryError as err:
        return None, str(err)
    except Exception as err:  # noqa: BLE001 - a summary.py check that is missing must not stop the report
        return None, f"{d / SUMMARY_FILE}: does not load ({type(err).__name__}: {err})"
    for p in summary.paired:
        if p.first != summary.reference:
            problems.append(f"job {name}: {SUMMARY_FILE} compares {p.second!r} with {p.first!r}, not with the "
                            f"reference {summary.reference!r}; sweep.csv leaves that pair out")
    return summary, None


def _environment(d: pathlib.Path, name: str, problems: list[str]) -> dict | None:
    path = d / "run_info.json"
    if not path.is_file():
        return None
    try:
        info = _read_json(path)
    except (OSError, ValueError) as err:
        problems.append(_problem(name, "run_info.json", err))
        return None
    env = info.get("environment") if isinstance(info, dict) else None
    return env if isinstance(env, dict) else None


def load_job(root: pathlib.Path, d: pathlib.Path) -> Job:
    """Read the job folder ``d`` of the multirun folder ``root``; unreadable files become
    the job's reason to fail or its problems, never an exception."""
    name = "." if d == root else d.relative_to(root).as_posix()
    problems: list[str] = []
    overrides, written, values = _swept(d, name, problems)
    summary, reason = _summary(d, name, problems)
    env = _environment(d, name, problems)
    return Job(name, d, overrides, written, values, summary, reason, env, problems)


def load_jobs(root: str | os.PathLike) -> list[Job]:
    """Every job of the multirun folder ``root``, in natural order of their names.

    Raises:
        FileNotFoundError / NotADirectoryError: ``root`` is not a folder.
    """
    root = pathlib.Path(root)
    if not root.exists():
        raise FileNotFoundError(f"{root} does not exist")
    if not root.is_dir():
        raise NotADirectoryError(f"{root} is not a directory")
    jobs = [load_job(root, d) for d in find_job_dirs(root)]
    jobs.sort(key=lambda j: natural_key(j.name))
    return jobs


def swept_keys(jobs: Iterable[Job]) -> list[str]:
    """Every swept key of ``jobs``, in order of first appearance."""
    keys: dict[str, None] = {}
    for j in jobs:
        keys.update(dict.fromkeys(j.swept))
    return list(keys)


def varying_keys(jobs: list[Job]) -> list[str]:
    """The swept keys whose value is not the same in every job (a job without the key counts)."""
    return [k for k in swept_keys(jobs) if len({j.group(k) for j in jobs}) > 1]
