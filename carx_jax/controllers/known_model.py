"""Known-model control kernels: the set point, LQR and the steady-state Kalman filter of a linear plant.

A known-model controller (``lqg``, ``mpc``) is handed the plant's exact affine map
over one agent step (:class:`carx_jax.plants.LinearModel`)::

    x_{k+1} = phi x_k + gamma u_k + w_k,    y_k = c x_k + v_k,

and solves everything that does not change within an episode once, on the host,
in NumPy/SciPy float64 (:func:`set_point`, :func:`lqr`, :func:`kalman`); its loop
then runs the small traceable functions of the second half of this module
(:func:`correct`, :func:`predict`, :func:`prediction`, :func:`surprise`), pure and
free of Python branches on traced values, under ``vmap`` over episodes and
``lax.scan`` over time.

The filter is the steady-state (time-invariant) Kalman filter written in its
"predict, then correct" form (Simon, *Optimal State Estimation*, 2006, Sec. 7.3;
Anderson & Moore, *Optimal Filtering*, 1979, Ch. 4)::

    S = phi (S - S c' (c S c' + R)^-1 c S) phi' + W      (the prior covariance, a DARE)
    L = S c' (c S c' + R)^-1                              (the correction gain)
    x_hat_k = x_pred_k + L (y_k - c x_pred_k)             (correct)
    x_pred_{k+1} = phi x_hat_k + gamma u_k                (predict)

and the regulator the infinite-horizon discrete LQR (Bertsekas, *Dynamic
Programming and Optimal Control*, Vol. I, Sec. 4.1) on the deviations from the
set point::

    P = Q + phi' P phi - phi' P gamma (R + gamma' P gamma)^-1 gamma' P phi
    K = (R + gamma' P gamma)^-1 gamma' P phi,     u = u_ss - K (x - x_ss).
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
import scipy.linalg

from carx_jax import linalg
from carx_jax.plants import LinearModel
from carx_jax.types import Array

#: The set point's equations must hold to this, relative to the size of the goal and the map.
SET_POINT_RTOL = 1e-9


class SetPoint(NamedTuple):
    """The steady state that holds the outputs at the goal: x_ss = phi x_ss + gamma u_ss, c x_ss = m*.

    ``reachable`` is False (and ``why`` says why) when no steady state meets the goal exactly
    (the least-squares residual is not ~0) or when its control lies outside the input limits.
    """

    x_ss: np.ndarray  # (states,)
    u_ss: np.ndarray  # (inputs,)
    reachable: bool
    why: str


def _model(model: LinearModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (np.asarray(model.phi, np.float64), np.asarray(model.gamma, np.float64),
            np.asarray(model.c, np.float64))


def set_point(model: LinearModel, goal_mean, u_min, u_max) -> SetPoint:
    """Solve the block system [[I - phi, -gamma], [c, 0]] [x; u] = [0; m*] (least squares if not square).

    Args:
      model: the plant's map over one agent step.
      goal_mean: m*, one goal per output.
      u_min, u_max: per-input limits (a scalar applies to every input).
    """
    phi, gamma, c = _model(model)
    n, m = gamma.shape
    goal = np.asarray(goal_mean, np.float64).reshape(-1)
    a = np.block([[np.eye(n) - phi, -gamma], [c, np.zeros((c.shape[0], m))]])
    b = np.concatenate([np.zeros(n), goal])
    if a.shape[0] == a.shape[1] and np.linalg.matrix_rank(a) == a.shape[0]:
        sol = np.linalg.solve(a, b)
    else:
        sol = np.linalg.lstsq(a, b, rcond=None)[0]
    x_ss, u_ss = sol[:n], sol[n:]
    residual = float(np.max(np.abs(a @ sol - b), initial=0.0))
    scale = 1.0 + float(np.max(np.abs(b), initial=0.0)) + float(np.max(np.abs(a), initial=0.0)) * float(
        np.max(np.abs(sol), initial=0.0))
    lo = np.broadcast_to(np.asarray(u_min, np.float64), (m,))
    hi = np.broadcast_to(np.asarray(u_max, np.float64), (m,))
    if residual > SET_POINT_RTOL * scale:
        return SetPoint(x_ss, u_ss, False, f"no steady state has these outputs (least-squares residual {residual:.3g})")
    outside = [j for j in range(m) if not lo[j] <= u_ss[j] <= hi[j]]
    if outside:
        detail = ", ".join(f"u_ss[{j}] = {u_ss[j]:.6g} outside [{lo[j]:g}, {hi[j]:g}]" for j in outside)
        return SetPoint(x_ss, u_ss, False, f"the steady-state control is outside the input limits ({detail})")
    return SetPoint(x_ss, u_ss, True, "")


def lqr(model: LinearModel, q: float, r: float) -> tuple[np.ndarray, np.ndarray]:
    """The infinite-horizon discrete LQR with Q = q c'c (the outputs' positions, 0 on the rest) and R = r I.

    Returns:
      ``(K, P)``: the gain (inputs, states) of u = -K x, and the Riccati solution (states, states),
      the cost-to-go x' P x (MPC's terminal cost).
    """
    phi, gamma, c = _model(model)
    q_mat = float(q) * c.T @ c
    r_mat = float(r) * np.eye(gamma.shape[1])
    p = scipy.linalg.solve_discrete_are(phi, gamma, q_mat, r_mat)
    p = 0.5 * (p + p.T)
    k = np.linalg.solve(r_mat + gamma.T @ p @ gamma, gamma.T @ p @ phi)
    return k, p


def kalman(model: LinearModel, process_var: float) -> tuple[np.ndarray, np.ndarray]:
    """The steady-state Kalman filter with process covariance ``process_var`` I (states) and observation
    covariance ``model.obs_noise_var`` I (outputs).

    Returns:
      ``(L, S)``: the correction gain (states, outputs), L = S c'(c S c' + R)^-1, and the steady prior
      (predicted) covariance S (states, states). With ``process_var`` 0 the state is known from x0 and
      the model alone: S = 0 and L = 0 (solved directly: SciPy's pencil is singular when R is 0 too).
    """
    phi, _, c = _model(model)
    n, p_out = phi.shape[0], c.shape[0]
    r_mat = float(model.obs_noise_var) * np.eye(p_out)
    if process_var == 0:
        s = np.zeros((n, n))
    else:
        s = scipy.linalg.solve_discrete_are(phi.T, c.T, float(process_var) * np.eye(n), r_mat)
        s = 0.5 * (s + s.T)
    innov = c @ s @ c.T + r_mat
    gain = np.linalg.lstsq(innov.T, (s @ c.T).T, rcond=None)[0].T  # S c' innov^-1 (innov symmetric, maybe 0)
    return gain, s


# --------------------------------------------------------------------------- traceable (JAX)


def correct(x_pred: Array, y: Array, gain: Array, c: Array) -> Array:
    """x_hat = x_pred + L (y - c x_pred): the filter's correction by the reading y (outputs,)."""
    return x_pred + linalg.matvec(gain, y - linalg.matvec(c, x_pred))


def predict(x_hat: Array, u: Array, phi: Array, gamma: Array) -> Array:
    """x_pred' = phi x_hat + gamma u: the prior of the next state under the control held."""
    return linalg.matvec(phi, x_hat) + linalg.matvec(gamma, u)


def prediction(x_pred: Array, c: Array, s: Array, obs_var: Array) -> tuple[Array, Array]:
    """The predictive distribution of the next reading, per output: mean c x_pred and variance
    diag(c S c') + obs_var (S the prior covariance)."""
    n = s.shape[0]
    cs = jnp.stack([linalg.matvec(c, s[:, k]) for k in range(n)], axis=1)  # c S, spelled out (see linalg)
    var = cs[:, 0] * c[:, 0]
    for k in range(1, n):
        var = var + cs[:, k] * c[:, k]
    return linalg.matvec(c, x_pred), var + obs_var


def predictive_constants(c, s, obs_var: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Host float64: the steady predictive variance per output, diag(c S c') + obs_var, with the
    two constants of its Gaussian surprise, 0.5 log(2 pi var) and 0.5 / var (see :func:`surprise_of`):
    with a steady-state filter they never change, so a controller computes them once."""
    c, s = np.asarray(c, np.float64), np.asarray(s, np.float64)
    var = np.einsum("ij,jk,ik->i", c, s, c) + float(obs_var)
    with np.errstate(divide="ignore"):
        return var, 0.5 * np.log(2.0 * np.pi * var), 0.5 / var


def surprise_of(y: Array, pred_mean: Array, log_norm: Array, half_precision: Array) -> Array:
    """-log N(y; pred_mean, var) from the constants of :func:`predictive_constants` (no log per step)."""
    return log_norm + half_precision * jnp.square(y - pred_mean)


def surprise(y: Array, pred_mean: Array, pred_var: Array) -> Array:
    """-log N(y; pred_mean, pred_var), per output."""
    return 0.5 * jnp.log(2.0 * jnp.pi * pred_var) + 0.5 * (y - pred_mean) ** 2 / pred_var



class UnreachableGoal(UserWarning):
    """No steady state of the plant holds the goal within the input limits; the controls are clipped."""


def checked_set_point(ctx: Any, process_var: float, section: str, name: str) -> tuple[LinearModel, SetPoint]:
    """What lqg and mpc check before solving anything: the plant's map (``ctx.linear_model()``), one goal
    per output, a filter that can predict (``process_var`` > 0 when the readings are noise-free), and the
    set point, with an :class:`UnreachableGoal` warning (and the controls clipped) when no steady state
    within the limits holds the goal. ``ctx`` is the :class:`carx_jax.controllers.Context`."""
    from carx_jax import checks

    model = ctx.linear_model()
    sig = ctx.signals
    n_out = sig.n_outputs
    checks.length("agent.goal_mean", ctx.goal_mean, n_out, f"agent ({n_out}, one per plant output)")
    if model.obs_noise_var == 0 and process_var == 0:
        raise checks.ConfigError(f"{section}.process_var ({ctx.where})", process_var,
                                 "must be > 0 when plant.obs_noise_var is 0 (else every reading's predictive "
                                 "variance is 0 and its surprise infinite)")
    sp = set_point(model, ctx.goal_mean, sig.u_min, sig.u_max)
    if not sp.reachable:
        warnings.warn(f"{ctx.where}: the goal {list(ctx.goal_mean)} is not reachable: {sp.why}; the {name} "
                      "controller runs on with its controls clipped to the limits", UnreachableGoal, stacklevel=3)
    return model, sp

__all__ = ["SET_POINT_RTOL", "SetPoint", "UnreachableGoal", "checked_set_point", "correct", "kalman", "lqr", "predict", "prediction", "predictive_constants", "set_point",
           "surprise", "surprise_of"]
