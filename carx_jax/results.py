"""Reading results back into Python: one run folder (:func:`load_run`) or a whole sweep (:func:`load_sweep`).

::

    run = load_run("outputs/2024-06-01/12-00-00")
    run.summary.conditions["coupled"].agents[0].metrics["mean_goal_nll"].mean
    run.episodes["coupled"]["final_error"]          # (episodes, agents)
    run.trajectories["uncoupled"]["y"], run.time    # (kept, steps, width), (steps,)

    frame = load_sweep("multirun/2024-06-01/12-00-00")   # needs pandas: pip install 'carx-jax[analysis]'
    frame[frame.condition == "uncoupled"].plot(x="agent.eta", y="paired_mean_goal_nll_diff")
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import zipfile
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from carx_jax.summary import Summary, SummaryError

__all__ = ["Run", "RunError", "load_run", "load_sweep"]

SUMMARY_FILE = "summary.json"
EPISODES_FILE = "episodes.npz"
TRAJECTORIES_FILE = "trajectories.npz"
TIME_KEY = "time"


class RunError(SummaryError):
    """A run folder's array files do not have the documented layout; the message names the file."""


@dataclasses.dataclass(frozen=True, eq=False)
class Run:
    """One run folder, read.

    Attributes:
        summary: summary.json, typed.
        episodes: ``{condition: {metric: array}}`` from episodes.npz, each (episodes, agents),
            plus ``finite`` (episodes,); empty when the file is absent.
        trajectories: ``{condition: {field: array}}`` from trajectories.npz, each
            (kept, steps, width); empty when the file is absent.
        time: (steps,) seconds of each step, from trajectories.npz; None when absent.
        path: the folder.
    """

    summary: Summary
    episodes: Mapping[str, Mapping[str, np.ndarray]]
    trajectories: Mapping[str, Mapping[str, np.ndarray]]
    time: np.ndarray | None
    path: pathlib.Path

    @property
    def config(self) -> Mapping[str, Any]:
        """The run's config, as its summary holds it."""
        return self.summary.config


def _split(key: str, names: Sequence[str], path: pathlib.Path) -> tuple[str, str]:
    """``(condition, name)`` of an array key ``"<condition>/<name>"``.

    Format-1 files wrote ``"<condition>_<name>"``; those are split at the summary's
    condition names (the longest that matches), as names may hold underscores.
    """
    sep = "/" if "/" in key else "_"
    for cond in sorted(names, key=len, reverse=True):
        if key.startswith(cond + sep) and len(key) > len(cond) + 1:
            return cond, key[len(cond) + 1:]
    cond, sep, name = key.rpartition("/")
    if sep and cond and name:
        raise RunError(f"{path}: array {key!r} is of condition {cond!r}, which {SUMMARY_FILE} does not have "
                       f"({', '.join(names)})")
    raise RunError(f"{path}: array {key!r} is not named '<condition>/<name>' for a condition of {SUMMARY_FILE} "
                   f"({', '.join(names)})")


def _read_npz(path: pathlib.Path, names: Sequence[str],
              extra: Sequence[str] = ()) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, np.ndarray]]:
    """The arrays of ``path`` by condition, and the ``extra`` top-level ones (e.g. ``time``)."""
    by_condition: dict[str, dict[str, np.ndarray]] = {}
    top: dict[str, np.ndarray] = {}
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise RunError(f"{path}: cannot read ({type(err).__name__}: {err})") from None
    for key, value in arrays.items():
        if key in extra:
            top[key] = value
            continue
        cond, name = _split(key, names, path)
        by_condition.setdefault(cond, {})[name] = value
    return {c: by_condition[c] for c in names if c in by_condition}, top


def load_run(dir: str | os.PathLike) -> Run:  # noqa: A002 - the documented name
    """Read a run folder: summary.json and, where present, episodes.npz and trajectories.npz.

    Raises:
        FileNotFoundError: ``dir`` is not a folder or has no summary.json.
        SummaryError: summary.json does not load (:class:`RunError`, a SummaryError, for
            an npz file that cannot be read or names a condition the summary lacks).
    """
    path = pathlib.Path(dir)
    if not path.is_dir():
        raise FileNotFoundError(f"{path} is not a folder" if path.exists() else f"{path} does not exist")
    if not (path / SUMMARY_FILE).is_file():
        hint = " (it holds error.json: the run failed)" if (path / "error.json").is_file() else \
            " (not a carx-jax run folder, or the run did not finish)"
        raise FileNotFoundError(f"{path} has no {SUMMARY_FILE}{hint}")
    summary = Summary.load(path / SUMMARY_FILE)
    episodes: dict = {}
    trajectories: dict = {}
    time = None
    if (path / EPISODES_FILE).is_file():
        episodes, _ = _read_npz(path / EPISODES_FILE, summary.names)
    if (path / TRAJECTORIES_FILE).is_file():
        trajectories, top = _read_npz(path / TRAJECTORIES_FILE, summary.names, extra=(TIME_KEY,))
        time = top.get(TIME_KEY)
    return Run(summary, episodes, trajectories, time, path)


# --------------------------------------------------------------------------- sweeps


#: Columns of integer counts: pandas' nullable ``Int64`` (a failed job's row has <NA>).
INT_COLUMNS = ("agent", "episodes", "diverged")
#: Columns of names: ``object`` of str (None where missing).
TEXT_COLUMNS = ("job", "status", "condition", "controller", "reference")


def _pandas():
    try:
        import pandas
    except ImportError:
        raise ImportError("load_sweep needs pandas: pip install 'carx-jax[analysis]' (or pip install pandas)") \
            from None
    return pandas


def _frozen(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return tuple(_frozen(x) for x in v)
    return v


def _swept_series(pd, values: list):
    """A swept key's column: bool, int64 (Int64 with gaps), float64 (NaN for gaps) or object
    (strings; lists as tuples; None for gaps)."""
    present = [v for v in values if v is not None]
    gaps = len(present) < len(values)
    if present and all(isinstance(v, bool) for v in present):
        return pd.Series(values, dtype="boolean" if gaps else bool)
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pd.Series(values, dtype="Int64" if gaps else np.int64)
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return pd.Series([np.nan if v is None else float(v) for v in values], dtype=np.float64)
    return pd.Series([_frozen(v) for v in values], dtype=object)


def load_sweep(dir: str | os.PathLike):  # noqa: A002 - the documented name
    """The rows of a sweep's ``sweep.csv`` as a pandas DataFrame (read from the job folders).

    One row per (job, condition, agent) and the same columns as sweep.csv (see
    :mod:`carx_jax.report.table`). Swept keys keep their types: ``float64``,
    ``int64`` (nullable ``Int64`` when some job lacks the key), ``bool``, or
    ``object`` (strings, and lists as tuples); ``agent``, ``episodes`` and
    ``diverged`` are nullable ``Int64`` (<NA> on a failed job's row); the names
    (``job``, ``status``, ``condition``, ``controller``, ``reference``) are ``object``;
    every statistic is ``float64`` with NaN where undefined or not recorded.

    Raises:
        ImportError: pandas is not installed (``pip install 'carx-jax[analysis]'``).
        FileNotFoundError / NotADirectoryError: ``dir`` is not a folder.
    """
    pd = _pandas()
    from carx_jax.report.jobs import load_jobs
    from carx_jax.report.table import rows

    table, lay = rows(load_jobs(dir))
    keys = set(lay.keys.values())
    columns = {}
    for col in lay.columns:
        values = [r[col] for r in table]
        if col in keys:
            columns[col] = _swept_series(pd, values)
        elif col in INT_COLUMNS:
            columns[col] = pd.Series(values, dtype="Int64")
        elif col in TEXT_COLUMNS:
            columns[col] = pd.Series(values, dtype=object)
        else:
            columns[col] = pd.Series([np.nan if v is None else float(v) for v in values], dtype=np.float64)
    return pd.DataFrame(columns, columns=lay.columns)
