"""The fast Numba kernel of :mod:`carx_jax.peer` (``variant="fast"``; imports numba at the top).

The same algorithm as :mod:`carx_jax._peer_numba`, written for speed rather than
for the engine's rounding: the precision's inverse kept by Sherman-Morrison
rank-one updates (no Cholesky factor, no substitutions), the mean in gain form,
the moments read off the inverse (q0 = x0' Linv x0, w = (Linv x0)_j, p = Linv_jj),
and the stationary cubic's rising roots in closed form (Cardano, or the
trigonometric form for three real roots, then one Newton step) instead of
bisection. The candidates are the engine's kind (the grid's ends and +-1 cell
around each rising root, clipped to the range; with one real root and the
discriminant within round-off of 0, the real part of the complex pair stands in
for a second, so that a near-double root is not missed), each distinct grid
point scored once by J from the moments, with the engine's tie rules.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from carx_jax._peer_numba import fill_memories, plant_step, push, regressor

INT32_MAX = 2147483647
SQRT3_2 = 0.5 * math.sqrt(3.0)
NEWTON = 1  # Newton steps polishing each closed-form root
NEAR_DOUBLE = 1e-6  # |discriminant| below this share of its terms' size: treat the pair as maybe real


@njit(cache=True, error_model="numpy", inline="always")
def _newton(c0, c1, c2, c3, r):
    for _ in range(NEWTON):
        f = ((c0 * r + c1) * r + c2) * r + c3
        df = (3.0 * c0 * r + 2.0 * c1) * r + c2
        if df != 0.0:
            step = f / df
            if math.isfinite(step):
                r = r - step
    return r


@njit(cache=True, error_model="numpy")
def rising_roots(c0, c1, c2, c3):
    """(largest, smallest, both): the largest and smallest real roots of c0 u^3 + c1 u^2 + c2 u + c3
    (c0 > 0), ``both`` True; with one real root, that root and the real part of the complex pair, ``both``
    True only when the discriminant is within round-off of 0 (a near-double root the engine may see)."""
    a = c1 / c0
    b = c2 / c0
    c = c3 / c0
    a3 = a / 3.0
    pp = b - a * a3
    qq = (2.0 * a3 * a3 - b) * a3 + c
    half_q = 0.5 * qq
    third_p = pp / 3.0
    disc = half_q * half_q + third_p * third_p * third_p
    near_double = disc <= NEAR_DOUBLE * (half_q * half_q + abs(third_p * third_p * third_p))
    if disc > 0.0:
        sq = math.sqrt(disc)
        big = -half_q - sq if half_q >= 0.0 else -half_q + sq
        aa = np.cbrt(big)
        bb = -third_p / aa if aa != 0.0 else 0.0
        r1 = aa + bb - a3
        r2 = -0.5 * (aa + bb) - a3
    else:
        m = 2.0 * math.sqrt(max(-third_p, 0.0))
        if m == 0.0:
            r1 = -a3
            r2 = -a3
        else:
            arg = 3.0 * qq / (pp * m) if pp != 0.0 else 0.0
            arg = min(max(arg, -1.0), 1.0)
            phi = math.acos(arg) / 3.0
            cphi = math.cos(phi)
            sphi = math.sqrt(max(1.0 - cphi * cphi, 0.0))  # phi in [0, pi/3]
            r1 = m * cphi - a3  # the largest
            r2 = m * (-0.5 * cphi - SQRT3_2 * sphi) - a3  # the smallest: m cos(phi + 2 pi / 3)
        near_double = True
    return _newton(c0, c1, c2, c3, r1), _newton(c0, c1, c2, c3, r2), near_double


@njit(cache=True, error_model="numpy", inline="always")
def _centre(r, lo, hi, cell):
    if math.isnan(r):
        r = lo
    r = min(max(r, lo), hi)
    return int(math.floor((r - lo) / cell + 0.5))


@njit(cache=True, error_model="numpy", inline="always")
def _efe(m0, s, q0, w, p, u, kb, goal_mean, ka, kc, e_):
    m = m0 + s * u
    q = q0 + 2.0 * w * u + p * u * u
    dd = m - goal_mean
    return ka * (dd * dd) + kb * (q + 1.0) - kc * math.log1p(q) + e_ * u * u


@njit(cache=True, error_model="numpy", inline="always")
def inv_quad(linv, mean, x, v):
    """v = Lambda^-1 x, and (mean . x, x' Lambda^-1 x)."""
    d = x.shape[0]
    m = 0.0
    q = 0.0
    for k in range(d):
        acc = 0.0
        for l in range(d):
            acc += linv[k, l] * x[l]
        v[k] = acc
        m += mean[k] * x[k]
        q += x[k] * acc
    return m, q


@njit(cache=True, error_model="numpy", inline="always")
def act(linv, mean, alpha, beta, x0, j, grid, lo, hi, centred, goal_mean, goal_var, eta, scale, v0):
    """(grid index, J at it) from the inverse precision ``linv``."""
    n = grid.shape[0]
    m0, q0 = inv_quad(linv, mean, x0, v0)
    s = mean[j]
    w = v0[j]
    p = linv[j, j]
    symmetric = (s == 0.0) and (w == 0.0) and centred
    ka = scale / (2.0 * goal_var)
    kb = scale * beta / (alpha - 1.0) / (2.0 * goal_var)
    kc = scale * 0.5
    e_ = 0.5 * eta
    dd = m0 - goal_mean
    l0 = 2.0 * (ka * s * dd + kb * w)
    l1 = 2.0 * (ka * s * s + kb * p + e_)
    c0 = l1 * p
    c1 = l0 * p + l1 * 2.0 * w
    c2 = l0 * 2.0 * w + l1 * (q0 + 1.0) - 2.0 * kc * p
    c3 = l0 * (q0 + 1.0) - 2.0 * kc * w
    r1, r2, both = rising_roots(c0, c1, c2, c3)
    cell = (hi - lo) / (n - 1)
    ca = _centre(r1, lo, hi, cell)
    cb = _centre(r2, lo, hi, cell)
    base = n - (n + 1) // 2
    best = math.inf
    best_key = INT32_MAX
    a_lo = max(ca - 1, 0)
    a_hi = min(ca + 1, n - 1)
    for c in range(8):  # the engine's 8 candidates, each distinct grid point scored once
        if c == 0:
            ci = 0
        elif c == 1:
            ci = n - 1
        elif c < 5:
            ci = ca + c - 3
            if ci <= 0 or ci >= n - 1:
                continue
        else:
            ci = cb + c - 6
            if not both or ci <= 0 or ci >= n - 1 or a_lo <= ci <= a_hi:
                continue
        upper = ci if ci >= base else n - 1 - ci
        at = upper if symmetric else ci
        key = -upper if symmetric else ci
        v = _efe(m0, s, q0, w, p, grid[at], kb, goal_mean, ka, kc, e_)
        if v < best or (v == best and key < best_key):
            best = v
            best_key = key
    index = n - 1 + best_key if symmetric else best_key
    return index, best


@njit(cache=True, error_model="numpy")
def episode(noise, phi, gamma, init_state, obs_std, u_min, u_max, grid, centred, gather, features, j, hist,
            mem_u, log_norm, alpha0, beta0, lambda0, eta, goal_mean, goal_var, scale,
            out_u, out_y, out_z, out_surprise, out_efe):
    """One episode (the engine's order: read, score and update, act, step the plant)."""
    n_agents, d = gather.shape
    steps = out_u.shape[0]
    ns = init_state.shape[0]
    mean = np.zeros((n_agents, d))
    linv = np.zeros((n_agents, d, d))
    for i in range(n_agents):
        for k in range(d):
            linv[i, k, k] = 1.0 / lambda0
    alpha = np.full(n_agents, alpha0)
    beta = np.full(n_agents, beta0)
    yhist = np.zeros((n_agents, hist))
    uhist = np.zeros((n_agents, mem_u))
    flat = np.zeros(n_agents * hist + n_agents * mem_u)
    x = np.zeros(d)
    v = np.zeros(d)
    state = init_state.copy()
    nxt = np.zeros(ns)
    u = np.zeros(n_agents)
    y = np.zeros(n_agents)
    half_log_pi = 0.5 * math.log(math.pi)
    for i in range(n_agents):
        y[i] = state[i] + obs_std * noise[0, i]
    for step in range(steps):
        fill_memories(yhist, uhist, flat, False)
        ln = log_norm[step]
        for i in range(n_agents):
            regressor(flat, gather, features, i, x)
            li = linv[i]
            loc, r = inv_quad(li, mean[i], x, v)
            err = y[i] - loc
            denom = 1.0 + r
            nu = 2.0 * alpha[i]
            scale2 = beta[i] / alpha[i] * denom
            z2 = err * err / (nu * scale2)
            logpdf = ln - half_log_pi - 0.5 * math.log(nu * scale2) - 0.5 * (nu + 1.0) * math.log1p(z2)
            out_surprise[step, i] = -logpdf
            ratio = err / denom
            inv_denom = 1.0 / denom
            for k in range(d):
                mean[i, k] += v[k] * ratio
                vk = v[k] * inv_denom
                for l in range(k, d):
                    upd = li[k, l] - vk * v[l]
                    li[k, l] = upd
                    li[l, k] = upd
            alpha[i] += 0.5
            beta[i] += 0.5 * err * err / denom
        for i in range(n_agents):
            push(yhist, i, y[i])
        fill_memories(yhist, uhist, flat, True)
        for i in range(n_agents):
            regressor(flat, gather, features, i, x)
            index, best = act(linv[i], mean[i], alpha[i], beta[i], x, j, grid, u_min, u_max, centred,
                              goal_mean[i], goal_var[i], eta, scale, v)
            u[i] = grid[index]
            out_efe[step, i] = best
        for i in range(n_agents):
            push(uhist, i, u[i])
            out_u[step, i] = u[i]
            out_y[step, i] = y[i]
        for i in range(n_agents):
            u[i] = min(max(u[i], u_min), u_max)
        plant_step(phi, gamma, state, u, nxt)
        for i in range(n_agents):
            out_z[step, i] = state[i]
            y[i] = state[i] + obs_std * noise[step + 1, i]


@njit(parallel=True, cache=True, error_model="numpy")
def episodes(noise, phi, gamma, init_state, obs_std, u_min, u_max, grid, centred, gather, features, j, hist,
             mem_u, log_norm, alpha0, beta0, lambda0, eta, goal_mean, goal_var, scale,
             out_u, out_y, out_z, out_surprise, out_efe):
    """:func:`episode` for every row of ``noise`` (episodes, steps + 1, agents), in parallel over episodes."""
    for e in prange(noise.shape[0]):
        episode(noise[e], phi, gamma, init_state, obs_std, u_min, u_max, grid, centred, gather, features, j,
                hist, mem_u, log_norm, alpha0, beta0, lambda0, eta, goal_mean, goal_var, scale,
                out_u[e], out_y[e], out_z[e], out_surprise[e], out_efe[e])
