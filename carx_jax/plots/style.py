"""What every figure shares: formats, colours, atomic saving, argument checks and labels.

Nothing here draws a plot; :mod:`carx_jax.plots.episode`, :mod:`carx_jax.plots.bands`
and :mod:`carx_jax.plots.paired` do, on :class:`matplotlib.figure.Figure` objects that
are never registered with pyplot (no global GUI/backend state is touched, so the
figures are safe in tests, headless servers and worker processes).
"""

from __future__ import annotations

import os
import pathlib
import re
from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from carx_jax.io import atomic_path
from carx_jax.summary import Task

#: File formats the figures can be written in.
FORMATS: tuple[str, ...] = ("png", "pdf", "svg")

#: The goal prior's colour; no condition ever gets it.
GOAL_COLOR = "tab:green"
#: The one-step prediction band of the episode figures.
PRED_COLOR = "tab:purple"

_FIXED_COLORS = {"coupled": "tab:blue", "uncoupled": "tab:orange"}
# matplotlib's tab10 without its green, then tab20's light shades without light green:
# 18 colours, none of them the goal's.
_PALETTE = (
    "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray", "tab:olive", "tab:cyan",
    "tab:blue", "tab:orange",
    "#ff9896", "#c5b0d5", "#c49c94", "#f7b6d2", "#c7c7c7", "#dbdb8d", "#9edae5", "#aec7e8", "#ffbb78",
)


def condition_colors(names: Sequence[str]) -> dict[str, str]:
    """One colour per condition, decided by the names and their order alone.

    ``coupled`` is always blue and ``uncoupled`` orange (the paper's colours); every
    other name takes the next colour of a fixed palette that is not taken yet
    (red, purple, brown, pink, gray, olive, cyan, then blue and orange when no
    condition is called ``coupled``/``uncoupled``, then nine light shades). Up to
    18 names get distinct colours; further names reuse the palette in the same
    order. No condition gets the goal colour (green).

    Args:
        names: Condition names, in the run's order.

    Returns:
        ``{name: matplotlib colour}`` in the order of ``names``.

    Raises:
        ValueError: If a name is not a non-empty string.
    """
    if isinstance(names, str):
        raise ValueError(f"names must be a sequence of condition names, got the string {names!r}")
    names = list(dict.fromkeys(names))
    for n in names:
        if not isinstance(n, str) or not n:
            raise ValueError(f"condition names must be non-empty strings, got {n!r}")
    fixed = {n: _FIXED_COLORS[n] for n in names if n in _FIXED_COLORS}
    spare = [c for c in _PALETTE if c not in fixed.values()]
    others = [n for n in names if n not in fixed]
    chosen = {n: spare[i % len(spare)] for i, n in enumerate(others)}
    return {n: fixed.get(n) or chosen[n] for n in names}


def save_figure(fig: Figure, path: str | os.PathLike) -> pathlib.Path:
    """Saves a figure atomically.

    The figure is written to a temporary file in the destination folder and then
    moved into place (:func:`carx_jax.io.atomic_path`), so readers, or a crash
    halfway through rendering, never see a truncated file.

    Args:
        fig: Figure to save. The output format is taken from ``path``'s suffix.
        path: Destination file; its parent folder is created if missing.

    Returns:
        The destination path.

    Raises:
        ValueError: If the suffix is not one of png, pdf, svg.
    """
    path = pathlib.Path(path)
    fmt = path.suffix.lstrip(".").lower()
    if fmt not in FORMATS:
        raise ValueError(f"unsupported figure format {fmt!r} for {path}; use one of {FORMATS}")
    with atomic_path(path) as tmp:  # the temporary name carries no format, so give it explicitly
        fig.savefig(tmp, format=fmt)
    return path


def check_fmt_dpi(fmt: str, dpi: float) -> None:
    """Raises ValueError unless ``fmt`` is a known format and ``dpi`` a positive number."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown fmt {fmt!r}; expected one of {FORMATS}")
    if isinstance(dpi, bool) or not isinstance(dpi, (int, float, np.number)) or not (np.isfinite(dpi) and dpi > 0):
        raise ValueError(f"dpi must be a positive number, got {dpi!r}")


def check_task(task: Task, n_outputs: int | None = None) -> Task:
    """Checks the parts of a :class:`Task` the figures use; returns it.

    Raises:
        ValueError: If ``task`` is not a Task, its step time is not positive, a
            goal entry is not finite (or a variance negative), an input's limits
            are reversed, or it has not ``n_outputs`` outputs (when given).
    """
    if not isinstance(task, Task):
        raise ValueError(f"task must be a carx_jax.summary.Task, got {type(task).__name__}")
    if not (np.isfinite(task.step_seconds) and task.step_seconds > 0):
        raise ValueError(f"task.step_seconds must be a positive number, got {task.step_seconds!r}")
    if n_outputs is not None and len(task.outputs) != n_outputs:
        raise ValueError(f"task has {len(task.outputs)} outputs {list(task.outputs)} but the data has "
                         f"{n_outputs} agents (one per output)")
    for name in ("goal_mean", "goal_var"):
        values = np.asarray(getattr(task, name), dtype=float)
        if not np.all(np.isfinite(values)):
            raise ValueError(f"task.{name} must be finite, got {list(getattr(task, name))}")
    if any(v < 0 for v in task.goal_var):
        raise ValueError(f"task.goal_var must be non-negative, got {list(task.goal_var)}")
    for j, (lo, hi) in enumerate(zip(task.u_min, task.u_max, strict=True)):
        if not lo <= hi:
            raise ValueError(f"task limits of input {j} ({task.inputs[j]!r}) must have u_min <= u_max, "
                             f"got [{lo}, {hi}]")
    return task


def agent_label(task: Task, agent: int) -> str:
    """``"agent 1 (mass 1)"``: the agent's number and the output it observes."""
    return f"agent {agent + 1} ({task.outputs[agent]})"


def no_motor(ax: Axes, agent: int) -> None:
    """Marks the panel of a passive agent (it drives no input), which has no control to draw."""
    ax.text(0.5, 0.5, f"agent {agent + 1} is passive:\nno motor, no control", transform=ax.transAxes,
            ha="center", va="center", color="0.3")
    ax.tick_params(left=False, labelleft=False)


def step_times(steps: int, step_seconds: float) -> np.ndarray:
    """The time of each step: step k (0-based) ends at ``(k + 1) * step_seconds``."""
    return (np.arange(steps) + 1) * float(step_seconds)


def finite_or_nan(a: np.ndarray) -> np.ndarray:
    """``a`` with inf replaced by NaN: a blow-up then leaves a gap instead of wrecking autoscaling."""
    return np.where(np.isfinite(a), a, np.nan)


def safe_name(name: str) -> str:
    """``name`` as a file-name part: anything but letters, digits and ``._+-`` becomes ``_``."""
    return re.sub(r"[^A-Za-z0-9._+-]", "_", name)


def legend_cols(labels: Sequence[str], width: float) -> int:
    """How many legend entries fit side by side in ``width`` inches (small font, rough estimate)."""
    entry = 0.55 + 0.06 * max(len(s) for s in labels)
    return int(max(1, min(len(labels), width // entry)))


def prepare_outdir(outdir: str | os.PathLike) -> pathlib.Path:
    """The output folder, created if missing (call only once every input has been checked)."""
    outdir = pathlib.Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    return outdir


def as_field_mapping(fields: object, where: str) -> Mapping[str, object]:
    """A condition's ``{field: array}``; a NamedTuple (e.g. :class:`carx_jax.Trajectory`) is taken as one."""
    if hasattr(fields, "_asdict"):
        fields = fields._asdict()
    if not isinstance(fields, Mapping):
        raise ValueError(f"{where} must be a mapping field -> array, got {type(fields).__name__}")
    return fields
