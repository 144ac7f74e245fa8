"""Figures of a run, for any set of conditions and any plant.

* :func:`paper_figures` (:mod:`~carx_jax.plots.episode`): one kept episode of every
  condition in the paper's layout (observations, controls, goal alignment, surprise).
* :func:`mc_band_figures` (:mod:`~carx_jax.plots.bands`): Monte Carlo per-step means
  with 95% bands from a :class:`~carx_jax.summary.Summary`.
* :func:`paired_difference_figures` (:mod:`~carx_jax.plots.paired`): per-episode
  paired differences of every condition against the reference.
* :func:`standings_figure` (:mod:`~carx_jax.plots.standings`): every condition's
  task score and share of episodes beating the reference.
* :func:`condition_colors` and :func:`save_figure` (:mod:`~carx_jax.plots.style`):
  the colours every figure gives the conditions, and atomic saving.

Titles and labels come from the run's :class:`~carx_jax.summary.Task` (output and
input names, step time, goal, limits). Everything is drawn on
:class:`matplotlib.figure.Figure` objects never registered with pyplot, and every
input is checked before anything is written.
"""

from carx_jax.plots.bands import mc_band_figures
from carx_jax.plots.episode import paper_figures
from carx_jax.plots.paired import DEFAULT_METRICS, paired_difference_figures
from carx_jax.plots.standings import standings_figure
from carx_jax.plots.style import FORMATS, condition_colors, save_figure

__all__ = [
    "DEFAULT_METRICS",
    "FORMATS",
    "condition_colors",
    "mc_band_figures",
    "paired_difference_figures",
    "paper_figures",
    "save_figure",
    "standings_figure",
]
