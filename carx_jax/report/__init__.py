"""The ``carx-jax-report`` command: one table and a set of plots for a Hydra sweep.

``carx-jax-report DIR`` reads a Hydra multirun folder (one subfolder per job, as
``carx-jax --multirun ...`` leaves it) and writes

* ``sweep.csv``: one row per (job, condition, agent) with the job's swept values
  (typed, from its composed ``.hydra/config.yaml``), every statistic of its
  ``summary.json`` with its 95% CI, and the paired comparison of each condition
  with the reference; a failed job (``error.json``, no summary.json, or one that
  does not load) still gets one row, with status ``failed``, and the report names
  it with its reason;
* ``plots/<stat>__<key>.png`` and ``plots/paired_<metric>__<key>.png``: statistics
  against each swept key that takes at least two values.

The parts, one job each:

* :mod:`~carx_jax.report.swept`: which overrides are swept keys, and their typed values;
* :mod:`~carx_jax.report.jobs`: finding and loading the job folders;
* :mod:`~carx_jax.report.table`: the rows and columns of sweep.csv (:func:`aggregate`);
* :mod:`~carx_jax.report.figures`: the plots;
* :mod:`~carx_jax.report.environment`: warnings when jobs ran in different environments;
* :mod:`~carx_jax.report.cli`: :func:`write_report` and :func:`main`.

Every file is written to a temporary name in its folder and renamed into place.
:func:`carx_jax.results.load_sweep` gives the same rows as a pandas DataFrame.
"""

from carx_jax.report.cli import main, write_report
from carx_jax.report.table import aggregate

__all__ = ["aggregate", "main", "write_report"]
