"""The paper's experiment as a plain per-episode NumPy loop: the speed reference of ``carx-jax-bench``.

What one would write without JAX: Python loops over steps, agents and plant
substeps, the precision matrix updated as written in the paper
(Lambda' = Lambda + x x', mu' = Lambda'^-1 (x y + Lambda mu)), explicit solves,
and the EFE evaluated on the whole control grid. It supports the
mass-spring-damper chain with its three integrators and the ARX-EFE agents
(coupled or not, both EFE forms, any memory lengths and terms); ``tests/``
check that it chooses the engine's controls.
"""

from __future__ import annotations

import math

import numpy as np

from carx_jax.plants import msd


def episode(noise: np.ndarray, cfg) -> dict[str, np.ndarray]:
    """One episode of the paper's agents (``cfg.agent``) on ``noise`` (steps + 1, agents): the
    controls, readings and surprises, (steps, agents) each."""
    plant, ag = cfg.plant, cfg.agent
    n, steps = len(plant.mass), noise.shape[0] - 1
    if ag.topology == "neighbours" or ag.memory_other_u or not all(plant.motors):
        raise NotImplementedError("the NumPy loop runs the paper's agents only (coupling full or none, "
                                  "memory_other_u = 0, a motor on every mass)")
    others = n - 1 if ag.coupled else 0
    d = ag.memory_y + others * ag.memory_other_y + ag.memory_u
    j = d - ag.memory_u  # the current control's slot
    grid = 0.5 * (plant.u_min + plant.u_max) + 0.5 * (plant.u_max - plant.u_min) * (
        (2.0 * np.arange(ag.n_grid) - (ag.n_grid - 1)) / (ag.n_grid - 1))
    terms = ag.efe_terms.names()
    scale = 1.0 if ag.efe_form == "paper" else 2.0
    substep = msd.numpy_substep(plant)
    sd = math.sqrt(plant.obs_noise_var)
    mu = [np.zeros(d) for _ in range(n)]
    lam = [ag.lambda0 * np.eye(d) for _ in range(n)]
    alpha, beta = [ag.alpha0] * n, [ag.beta0] * n
    ys = np.zeros((max(ag.memory_y, ag.memory_other_y, 1), n))  # most recent first
    us = np.zeros((n, ag.memory_u))
    state = np.concatenate([plant.init_position, plant.init_velocity]).astype(float)
    out = {k: np.zeros((steps, n)) for k in ("u", "y", "surprise")}

    def regressor(i, past_y, past_u):
        parts = [past_y[:ag.memory_y, i]]
        if ag.coupled:
            parts += [past_y[:ag.memory_other_y, o] for o in range(n) if o != i]
        return np.concatenate(parts + [past_u])

    y = state[:n] + sd * noise[0]
    for t in range(steps):
        for i in range(n):
            x = regressor(i, ys, us[i])
            q = x @ np.linalg.solve(lam[i], x)
            nu, loc, s2 = 2 * alpha[i], mu[i] @ x, beta[i] / alpha[i] * (1 + q)
            out["surprise"][t, i] = -(math.lgamma((nu + 1) / 2) - math.lgamma(nu / 2) - 0.5 * math.log(nu * math.pi * s2)
                                      - (nu + 1) / 2 * math.log1p((y[i] - loc) ** 2 / (nu * s2)))
            new_lam = lam[i] + np.outer(x, x)
            new_mu = np.linalg.solve(new_lam, x * y[i] + lam[i] @ mu[i])
            beta[i] += 0.5 * (y[i] ** 2 - new_mu @ new_lam @ new_mu + mu[i] @ lam[i] @ mu[i])
            alpha[i] += 0.5
            mu[i], lam[i] = new_mu, new_lam
        ys = np.vstack([y[None], ys[:-1]])
        u = np.zeros(n)
        for i in range(n):
            xs = np.repeat(regressor(i, ys, np.concatenate([[0.0], us[i][:-1]]))[None], ag.n_grid, axis=0)
            xs[:, j] = grid
            inv = np.linalg.inv(lam[i])
            m, q = xs @ mu[i], np.einsum("gd,de,ge->g", xs, inv, xs)
            efe = np.zeros(ag.n_grid)
            if "goal" in terms:
                efe += scale * (m - ag.goal_mean[i]) ** 2 / (2 * ag.goal_var[i])
            if "variance" in terms:
                efe += scale * beta[i] / (alpha[i] - 1) * (q + 1) / (2 * ag.goal_var[i])
            if "info_gain" in terms:
                efe -= scale * 0.5 * np.log1p(q)
            if "control_prior" in terms:
                efe += 0.5 * ag.eta * grid ** 2
            u[i] = grid[np.argmin(efe)]
        us = np.concatenate([u[:, None], us[:, :-1]], axis=1)
        out["u"][t], out["y"][t] = u, y
        held = np.clip(u, plant.u_min, plant.u_max)
        for _ in range(plant.substeps):
            state = substep(state, held)
        y = state[:n] + sd * noise[t + 1]
    return out


__all__ = ["episode"]
