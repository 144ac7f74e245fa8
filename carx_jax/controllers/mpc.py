"""The ``mpc`` controller: linear MPC with the input limits as hard constraints, on a Kalman estimate.

The known-model ceiling with the limits respected by the plan (issue 11). Like
``lqg`` (:mod:`carx_jax.controllers.lqg`) it is given the plant's exact map over
one agent step (``ctx.linear_model()``) and solves once on the host
(:mod:`carx_jax.controllers.known_model`) the set point (x_ss, u_ss), the LQR
Riccati solution P (the terminal cost) and the steady-state Kalman filter (L, S),
with the same Q = ``q`` c'c (positions), R = ``r`` I and process covariance
``process_var`` I. On the deviations e = x - x_ss, v = u - u_ss the plan over
``horizon`` steps solves the box-constrained QP::

    min_v  sum_{k<N} e_k' Q e_k + v_k' R v_k + e_N' P e_N,   e_{k+1} = phi e_k + gamma v_k,
    subject to  u_min - u_ss <= v_k <= u_max - u_ss,

condensed on the host (Maciejowski, *Predictive Control with Constraints*, 2002,
Sec. 3.1): stacking e_{1..N} = S_x e_0 + S_u v, the cost is 0.5 v' H v + (F e_0)' v
plus a constant, with H = 2 (S_u' Qbar S_u + Rbar) and F = 2 S_u' Qbar S_x,
Qbar = blockdiag(Q, ..., Q, P). With P the LQR solution the plan's first control
is the LQR control -K e_0 whenever no limit binds, at any horizon.

Per step, the state carrying the prior mean x_pred (x0 at the start) and the last plan::

    pred_mean, pred_var = c x_pred, diag(c S c') + obs_var   (the prediction of y_k; the variance and
                                                            its surprise constants are computed once)
    x_hat = x_pred + L (y_k - c x_pred)                     (correct)
    v = QP(g = F (x_hat - x_ss))                            (solved from scratch: no warm start is needed)
    u_k = clip(u_ss + v_0, u_min, u_max)                    (already in the box, to rounding)
    x_pred' = phi x_hat + gamma u_k                         (predict)

The QP is :func:`carx_jax.qp.solve` (the dual active-set method; see there why not a library).
A goal no steady state within the limits reaches gives lqg's
:class:`~carx_jax.controllers.known_model.UnreachableGoal` warning, and the run goes on.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import checks, controllers, linalg, qp
from carx_jax.controllers import known_model
from carx_jax.types import Array

NAME = "mpc"


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """The ``mpc`` section: the horizon, the weights and filter noise (lqg's defaults), the QP solver.

    ``horizon``: steps planned; ``q``, ``r``, ``process_var``: as in the ``lqg`` section;
    ``qp_iters``: dual active-set steps per QP (each adds one bound to the active set or drops one;
    the paper plant's QPs need 4 to 11; see :func:`carx_jax.qp.solve`).
    """

    horizon: int = 10
    q: float = 1.0
    r: float = 1e-3
    process_var: float = 1e-6
    qp_iters: int = 16

    def __post_init__(self):
        checks.int_at_least("mpc.horizon", self.horizon, 1)
        checks.nonneg("mpc.q", self.q)
        checks.positive("mpc.r", self.r)
        checks.nonneg("mpc.process_var", self.process_var)
        checks.int_at_least("mpc.qp_iters", self.qp_iters, 1)


class Params(NamedTuple):
    """Host arrays in the run's dtype: the model, the filter, the set point and the condensed QP."""

    phi: Array  # (states, states)
    gamma: Array  # (states, inputs)
    c: Array  # (outputs, states)
    x0: Array  # (states,)
    gain: Array  # (states, outputs) Kalman L
    pred_var: Array  # (outputs,) the steady predictive variance diag(c S c') + obs_var
    log_norm: Array  # (outputs,) 0.5 log(2 pi pred_var)
    half_precision: Array  # (outputs,) 0.5 / pred_var
    x_ss: Array  # (states,)
    u_ss: Array  # (inputs,)
    u_min: Array  # (inputs,)
    u_max: Array  # (inputs,)
    qp: qp.BoxQP  # H: (horizon * inputs, horizon * inputs)
    f: Array  # (horizon * inputs, states): g = F e_0
    lo: Array  # (horizon * inputs,) the box on v, the limits less u_ss, per step of the plan
    hi: Array


class State(NamedTuple):
    x_pred: Array  # (states,) the prior mean of the state at the next reading


class Info(NamedTuple):
    """Per output: the filter's prediction of y_k before reading it, and its surprise."""

    pred_mean: Array
    pred_var: Array
    surprise: Array


def condense(phi, gamma, q_mat, r_mat, p_mat, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, F) of the condensed plan: its cost is 0.5 v'Hv + (F e_0)'v + const (host NumPy).

    Args:
      phi, gamma: the map e' = phi e + gamma v.
      q_mat, r_mat, p_mat: the stage weights and the terminal weight.
      horizon: N, the steps planned.
    """
    n, m = np.shape(gamma)
    s_x = np.zeros((horizon * n, n))
    s_u = np.zeros((horizon * n, horizon * m))
    power = np.eye(n)
    for k in range(horizon):  # block row k is e_{k+1} = phi^{k+1} e_0 + sum_{j<=k} phi^{k-j} gamma v_j
        power = phi @ power
        s_x[k * n:(k + 1) * n] = power
        for j in range(k + 1):
            s_u[k * n:(k + 1) * n, j * m:(j + 1) * m] = np.linalg.matrix_power(phi, k - j) @ gamma
    q_bar = np.kron(np.eye(horizon), q_mat)
    q_bar[-n:, -n:] = p_mat
    r_bar = np.kron(np.eye(horizon), r_mat)
    h = 2.0 * (s_u.T @ q_bar @ s_u + r_bar)
    return 0.5 * (h + h.T), 2.0 * s_u.T @ q_bar @ s_x


def build(settings: MPCConfig, ctx: controllers.Context) -> controllers.Controller:
    """The controller of ``settings`` for the plant of ``ctx`` (its exact linear map)."""
    model, sp = known_model.checked_set_point(ctx, settings.process_var, "mpc", NAME)
    sig = ctx.signals
    n_out = sig.n_outputs
    n_states, n_inputs = np.shape(model.gamma)
    horizon = settings.horizon
    _, p_mat = known_model.lqr(model, settings.q, settings.r)
    gain, cov = known_model.kalman(model, settings.process_var)
    var, log_norm, half_precision = known_model.predictive_constants(model.c, cov, model.obs_noise_var)
    c = np.asarray(model.c, np.float64)
    h, f = condense(np.asarray(model.phi, np.float64), np.asarray(model.gamma, np.float64), settings.q * c.T @ c,
                    settings.r * np.eye(n_inputs), p_mat, horizon)
    dtype = np.dtype(ctx.dtype)
    arr = lambda a: np.asarray(a, dtype)
    u_min, u_max = np.asarray(sig.u_min, np.float64), np.asarray(sig.u_max, np.float64)
    params = Params(phi=arr(model.phi), gamma=arr(model.gamma), c=arr(c), x0=arr(model.x0), gain=arr(gain),
                    pred_var=arr(var), log_norm=arr(log_norm), half_precision=arr(half_precision),
                    x_ss=arr(sp.x_ss), u_ss=arr(sp.u_ss),
                    u_min=arr(u_min), u_max=arr(u_max), qp=qp.prepare(h, dtype), f=arr(f),
                    lo=arr(np.tile(u_min - sp.u_ss, horizon)), hi=arr(np.tile(u_max - sp.u_ss, horizon)))
    iters = settings.qp_iters

    def init(params: Params, y0: Array) -> State:
        return State(x_pred=jnp.asarray(params.x0, y0.dtype))

    def step(params: Params, state: State, y: Array, key=None) -> tuple[State, Array, Info]:
        mean = linalg.matvec(params.c, state.x_pred)  # its variance and surprise constants are computed once
        x_hat = state.x_pred + linalg.matvec(params.gain, y - mean)  # correct
        g = linalg.matvec(params.f, x_hat - params.x_ss)
        plan = qp.solve(params.qp, g, params.lo, params.hi, iters=iters).v
        u = jnp.clip(params.u_ss + plan[:n_inputs], params.u_min, params.u_max)
        x_pred = known_model.predict(x_hat, u, params.phi, params.gamma)
        info = Info(pred_mean=mean, pred_var=params.pred_var,
                    surprise=known_model.surprise_of(y, mean, params.log_norm, params.half_precision))
        return State(x_pred=x_pred), u, info

    field = jax.ShapeDtypeStruct((n_out,), dtype)
    return controllers.Controller(name=NAME, init=init, step=step, params=params,
                                  layout=(n_states, n_inputs, n_out, horizon, iters, ctx.dtype),
                                  summary_fields=("surprise",), info={f: field for f in Info._fields})


controllers.register(NAME, MPCConfig, build, section="mpc")

__all__ = ["NAME", "Info", "MPCConfig", "Params", "State", "build", "condense"]
