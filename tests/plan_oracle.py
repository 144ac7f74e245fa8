"""Plain-NumPy horizon-H expected free energy of issue 10, written from the issue's text.

Nothing here imports carx_jax. Each agent's regressor holds only the slots it uses
(tests/oracle.py's layout); the memories are rolled forward explicitly, step by step:

  y lags of every agent at plan step t: m_{t-1}, ..., m_1 (the predicted means of the
  earlier plan steps, each agent under its own belief), then y_k, y_{k-1}, ...;
  control lags of every agent: v_t, v_{t-1}, ..., v_1, then u_{k-1}, u_{k-2}, ...;
  the seen agents' control lags (memory_other_u > 0): at t = 1 the other holds its last
  control (u_{k-1}, u_{k-1}, u_{k-2}, ...), from t = 2 on its plan as above.

  J_i(V) = sum_t (m_it - m*)^2 / (2 v*) + b/(a-1) r_it / (2 v*) - ln(r_it) / 2 + eta v_it^2 / 2,
  r_it = 1 + phi' Lambda^-1 phi; legacy doubles the first three terms.
"""

from __future__ import annotations

import numpy as np
from oracle import _regressor

TERMS = ("goal", "variance", "info_gain", "control_prior")


def rolled_regressors(V, y_lags, u_lags, *, coupled, coupling, memory_y, memory_u, memory_other_y,
                      memory_other_u, active, mus):
    """phi[t][j]: agent j's regressor at plan step t + 1 for the joint plan V (n, H).

    y_lags (L, n): readings, row 0 = y_k. u_lags (Lu, n): past controls, row 0 = u_{k-1}.
    mus: each agent's mean (its own compact layout).
    """
    n, horizon = V.shape
    ys = np.array(y_lags, dtype=np.float64)
    out = []
    for t in range(horizon):
        planned = np.array([V[:, s] for s in range(t, -1, -1)]).reshape(t + 1, n)  # v_t+1, ..., v_1
        us = np.concatenate([planned, u_lags], axis=0)
        if t == 0:
            others_u = np.concatenate([u_lags[:1], u_lags], axis=0)
        else:
            others_u = us
        phis = [
            _regressor(j, ys, us[:, j], coupled, memory_y, memory_u, memory_other_y, coupling=coupling,
                       other_u=others_u.T, memory_other_u=memory_other_u, active=active)
            for j in range(n)
        ]
        means = np.array([float(np.dot(mus[j], phis[j])) for j in range(n)])
        out.append(phis)
        ys = np.concatenate([means[None, :], ys], axis=0)
    return out


def horizon_efe(i, V, *, mus, lams, alphas, betas, goal_mean, goal_var, eta, form="paper", terms=TERMS, **layout):
    """J_i(V) from the rolled-forward regressors (the formula of the module docstring)."""
    phis = rolled_regressors(np.asarray(V, dtype=np.float64), mus=mus, **layout)
    scale = 1.0 if form == "paper" else 2.0
    lam_inv = np.linalg.inv(lams[i])
    total = 0.0
    for t, phi in enumerate(phis):
        x = phi[i]
        m = float(mus[i] @ x)
        r = 1.0 + float(x @ lam_inv @ x)
        if "goal" in terms:
            total += scale * (m - goal_mean[i]) ** 2 / (2.0 * goal_var[i])
        if "variance" in terms:
            total += scale * betas[i] / (alphas[i] - 1.0) * r / (2.0 * goal_var[i])
        if "info_gain" in terms:
            total -= scale * 0.5 * np.log(r)
        if "control_prior" in terms:
            total += 0.5 * eta * V[i][t] ** 2
    return total


def prediction(i, V, *, mus, lams, alphas, betas, **layout):
    """(m_i1, b/(a-1) r_i1): the one-step prediction of the applied plan."""
    x = rolled_regressors(np.asarray(V, dtype=np.float64), mus=mus, **layout)[0][i]
    r = 1.0 + float(x @ np.linalg.solve(lams[i], x))
    return float(mus[i] @ x), betas[i] / (alphas[i] - 1.0) * r
