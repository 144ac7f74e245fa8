"""Array aliases and the NamedTuples shared by every layer."""

from __future__ import annotations

from typing import NamedTuple

import jax

Array = jax.Array


class Trajectory(NamedTuple):
    """Recorded per-step quantities, each shaped (episodes, steps, agents).

    Step k (0-based) of an episode:
      y:         the sensor reading y_k the agents act on;
      u:         the control u_k chosen at step k (applied until the next reading);
      z:         true positions after the plant ran with u_k;
      pred_mean: one-step prediction of y_{k+1}, mu' x(u_k), updated belief;
      pred_var:  its variance, beta/(alpha-1) (x(u_k)' Lambda^-1 x(u_k) + 1);
      surprise:  -log Student-t(y_k) under the belief before the update;
      goal_nll:  -log N(y_k; m*, v*), the goal alignment.
    """

    y: Array
    u: Array
    z: Array
    pred_mean: Array
    pred_var: Array
    surprise: Array
    goal_nll: Array
