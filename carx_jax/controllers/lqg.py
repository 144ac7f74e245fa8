"""The ``lqg`` controller: LQR on a steady-state Kalman estimate, with the plant's exact map known.

The known-model ceiling of the baselines (issue 11): the controller is given the
plant's affine map over one agent step (``ctx.linear_model()``: phi, gamma, c,
the initial state x0 and the observation noise variance) and solves, once on the
host (:mod:`carx_jax.controllers.known_model`):

* the set point (x_ss, u_ss): x_ss = phi x_ss + gamma u_ss, c x_ss = m*;
* the LQR gain K for the cost sum (x - x_ss)' Q (x - x_ss) + (u - u_ss)' R (u - u_ss),
  Q = ``q`` on the positions (q c'c) and 0 on the velocities, R = ``r`` I;
* the steady-state Kalman gain L and prior covariance S with process covariance
  ``process_var`` I and the plant's observation noise variance.

Per step, with the state carrying the prior mean x_pred (x0 at the start)::

    pred_mean, pred_var = c x_pred, diag(c S c') + obs_var   (the prediction of y_k; its variance and
                                                            surprise constants are computed once)
    x_hat = x_pred + L (y_k - c x_pred)                     (correct)
    u_k = clip(u_ss - K (x_hat - x_ss), u_min, u_max)
    x_pred' = phi x_hat + gamma u_k                         (predict, with the clipped control)

``surprise`` is -log N(y_k; pred_mean, pred_var). A goal that no steady state
within the limits reaches gives an :class:`UnreachableGoal` warning, and the run
goes on with the controls clipped.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import checks, controllers, linalg
from carx_jax.controllers import known_model
from carx_jax.types import Array

NAME = "lqg"


UnreachableGoal = known_model.UnreachableGoal  # where it was first defined


@dataclasses.dataclass(frozen=True)
class LQGConfig:
    """The ``lqg`` section: the LQR weights and the Kalman filter's process noise.

    ``q``: weight of the squared position error (0 on the velocities); ``r``: weight of the
    squared control deviation from u_ss; ``process_var``: the filter's process covariance
    ``process_var`` I over the states.
    """

    q: float = 1.0
    r: float = 1e-3
    process_var: float = 1e-6

    def __post_init__(self):
        checks.nonneg("lqg.q", self.q)
        checks.positive("lqg.r", self.r)
        checks.nonneg("lqg.process_var", self.process_var)


class Params(NamedTuple):
    """Host arrays in the run's dtype: the model, the gains and the set point."""

    phi: Array  # (states, states)
    gamma: Array  # (states, inputs)
    c: Array  # (outputs, states)
    x0: Array  # (states,) the known initial state
    gain: Array  # (states, outputs) Kalman L
    pred_var: Array  # (outputs,) the steady predictive variance diag(c S c') + obs_var
    log_norm: Array  # (outputs,) 0.5 log(2 pi pred_var)
    half_precision: Array  # (outputs,) 0.5 / pred_var
    k: Array  # (inputs, states) LQR gain
    u_offset: Array  # (inputs,) u_ss + K x_ss
    u_min: Array  # (inputs,)
    u_max: Array  # (inputs,)


class State(NamedTuple):
    x_pred: Array  # (states,) the prior mean of the state at the next reading


class Info(NamedTuple):
    """Per output: the filter's prediction of y_k before reading it, and its surprise."""

    pred_mean: Array
    pred_var: Array
    surprise: Array


def init(params: Params, y0: Array) -> State:
    return State(x_pred=jnp.asarray(params.x0, y0.dtype))


def step(params: Params, state: State, y: Array, key=None) -> tuple[State, Array, Info]:
    mean = linalg.matvec(params.c, state.x_pred)
    x_hat = state.x_pred + linalg.matvec(params.gain, y - mean)  # correct
    u = params.u_offset - linalg.matvec(params.k, x_hat)  # u_ss - K (x_hat - x_ss)
    u = jnp.clip(u, params.u_min, params.u_max)
    x_pred = known_model.predict(x_hat, u, params.phi, params.gamma)
    surprise = known_model.surprise_of(y, mean, params.log_norm, params.half_precision)
    return State(x_pred=x_pred), u, Info(pred_mean=mean, pred_var=params.pred_var, surprise=surprise)


def build(settings: LQGConfig, ctx: controllers.Context) -> controllers.Controller:
    """The controller of ``settings`` for the plant of ``ctx`` (its exact linear map)."""
    model, sp = known_model.checked_set_point(ctx, settings.process_var, "lqg", NAME)
    sig = ctx.signals
    n_out = sig.n_outputs
    n_states, n_inputs = np.shape(model.gamma)
    k, _ = known_model.lqr(model, settings.q, settings.r)
    gain, cov = known_model.kalman(model, settings.process_var)
    dtype = np.dtype(ctx.dtype)
    arr = lambda a: np.asarray(a, dtype)
    var, log_norm, half_precision = known_model.predictive_constants(model.c, cov, model.obs_noise_var)
    params = Params(phi=arr(model.phi), gamma=arr(model.gamma), c=arr(model.c), x0=arr(model.x0), gain=arr(gain),
                    pred_var=arr(var), log_norm=arr(log_norm), half_precision=arr(half_precision), k=arr(k),
                    u_offset=arr(sp.u_ss + k @ sp.x_ss),
                    u_min=arr(sig.u_min), u_max=arr(sig.u_max))
    field = jax.ShapeDtypeStruct((n_out,), dtype)
    return controllers.Controller(name=NAME, init=init, step=step, params=params,
                                  layout=(n_states, n_inputs, n_out, ctx.dtype), summary_fields=("surprise",),
                                  info={f: field for f in Info._fields})


# chunk_size: 20 000 episodes on a 2-core CPU, 2026-12-18: 89 471 episodes/s in chunks of 1 000, 93 701 in chunks
# of 5 000 (5.1x and 5.3x the paper agent; docs/benchmark.md, "Every condition alone")
controllers.register(NAME, LQGConfig, build, section="lqg", chunk_size=5000)

__all__ = ["NAME", "Info", "LQGConfig", "Params", "State", "UnreachableGoal", "build", "init", "step"]
