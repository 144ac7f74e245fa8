"""The Numba kernels of :mod:`carx_jax.peer` (imports numba at the top: load it through ``carx_jax.peer``).

Every function spells out the engine's arithmetic in the engine's order
(:mod:`carx_jax.agent.belief`, :mod:`carx_jax.agent.efe`, :mod:`carx_jax.linalg`,
the plant's one affine map per agent step), one scalar operation at a time, so
that the peer rounds as the engine does wherever the compilers agree (no fast
math here: no reassociation, no fused multiply-adds).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

INT32_MAX = 2147483647


@njit(cache=True, error_model="numpy")
def forward(chol, b, out):
    """out = L^-1 b (belief.forward)."""
    d = chol.shape[0]
    for i in range(d):
        acc = b[i]
        for k in range(i):
            acc = acc - chol[i, k] * out[k]
        out[i] = acc / chol[i, i]


@njit(cache=True, error_model="numpy")
def backward(chol, b, out):
    """out = L'^-1 b (belief.backward)."""
    d = chol.shape[0]
    for i in range(d - 1, -1, -1):
        acc = b[i]
        for k in range(i + 1, d):
            acc = acc - chol[k, i] * out[k]
        out[i] = acc / chol[i, i]


@njit(cache=True, error_model="numpy")
def dot(a, b):
    """linalg.dot: left to right from a[0] b[0]."""
    acc = a[0] * b[0]
    for k in range(1, a.shape[0]):
        acc = acc + a[k] * b[k]
    return acc


@njit(cache=True, error_model="numpy")
def chol_rank1_update(chol, z, t, suffix, new):
    """new = lower Cholesky factor of L L' + x x' with z = L^-1 x (belief.chol_rank1_update)."""
    d = chol.shape[0]
    t[0] = 1.0
    for k in range(d):
        t[k + 1] = t[k] + z[k] * z[k]
    for r in range(d):
        suffix[r] = 0.0
    for k in range(d - 1, -1, -1):
        diag = math.sqrt(t[k + 1] / t[k])
        v = z[k] / math.sqrt(t[k + 1] * t[k])
        for r in range(d):
            new[r, k] = diag * chol[r, k] + v * suffix[r]
        for r in range(d):
            suffix[r] = suffix[r] + z[k] * chol[r, k]


@njit(cache=True, error_model="numpy")
def horner(c0, c1, c2, c3, u):
    return ((c0 * u + c1) * u + c2) * u + c3


@njit(cache=True, error_model="numpy")
def round_half_even(x):
    """jnp.round: to the nearest integer, ties to even."""
    f = math.floor(x)
    diff = x - f
    if diff > 0.5:
        return f + 1.0
    if diff < 0.5:
        return f
    return f if f % 2.0 == 0.0 else f + 1.0


@njit(cache=True, error_model="numpy")
def clean_root(r, lo, hi):
    """jnp.clip(jnp.nan_to_num(r, nan=lo, posinf=hi, neginf=lo), lo, hi)."""
    if math.isnan(r):
        r = lo
    elif r == math.inf:
        r = hi
    elif r == -math.inf:
        r = lo
    return min(max(r, lo), hi)


@njit(cache=True, error_model="numpy")
def efe_at(m0, s, q0, w, p, u, beta, alpha, goal_mean, goal_var, eta, scale):
    """efe.efe_at + efe_from_moments with every term on."""
    m = m0 + s * u
    q = q0 + 2.0 * w * u + p * u * u
    d = m - goal_mean
    total = scale * (d * d) / (2.0 * goal_var)
    total = total + scale * beta / (alpha - 1.0) * (q + 1.0) / (2.0 * goal_var)
    total = total - scale * 0.5 * math.log1p(q)
    total = total + 0.5 * eta * u * u
    return total


@njit(cache=True, error_model="numpy")
def piece_centre(c0, c1, c2, c3, a, b, iters, lo, cell):
    """One monotone piece of candidate_indices: the grid cell of the bracketed root, 0 if none."""
    f_a = horner(c0, c1, c2, c3, a)
    bracket = f_a * horner(c0, c1, c2, c3, b) <= 0.0
    rising = f_a <= 0.0
    for _ in range(iters):
        mid = 0.5 * (a + b)
        go_right = (horner(c0, c1, c2, c3, mid) <= 0.0) == rising
        if go_right:
            a = mid
        else:
            b = mid
    if bracket:
        return int(round_half_even((0.5 * (a + b) - lo) / cell))
    return 0


@njit(cache=True, error_model="numpy")
def act(chol, mean, alpha, beta, x0, j, grid, lo, hi, centred, iters, goal_mean, goal_var, eta, scale, f, g, ej, cand):
    """efe.act with search="stationary" and every term on: (grid index, J at it)."""
    n = grid.shape[0]
    d = x0.shape[0]
    for k in range(d):
        ej[k] = 0.0
    ej[j] = 1.0
    forward(chol, x0, f)
    forward(chol, ej, g)
    m0 = dot(mean, x0)
    s = mean[j]
    q0 = dot(f, f)
    w = dot(f, g)
    p = dot(g, g)
    symmetric = (s == 0.0) and (w == 0.0) and centred
    # stationary_cubic
    a_ = scale / (2.0 * goal_var)
    b_ = scale * beta / (alpha - 1.0) / (2.0 * goal_var)
    c_ = scale * 0.5
    e_ = 0.5 * eta
    dd = m0 - goal_mean
    l0 = 2.0 * (a_ * s * dd + b_ * w)
    l1 = 2.0 * (a_ * s * s + b_ * p + e_)
    qq0, qq1, qq2 = q0 + 1.0, 2.0 * w, p
    c0 = l1 * qq2
    c1 = l0 * qq2 + l1 * qq1
    c2 = l0 * qq1 + l1 * qq0 - 2.0 * c_ * p
    c3 = l0 * qq0 - 2.0 * c_ * w
    # candidate_indices, rising_only (the variance term is on)
    da, db, dc = 3.0 * c0, 2.0 * c1, c2
    disc = db * db - 4.0 * da * dc
    sq = math.sqrt(max(disc, 0.0))
    qq = -0.5 * (db + (sq if db >= 0 else -sq))
    if disc >= 0:  # error_model="numpy": x / 0 is +-inf or nan, as in XLA
        r1 = qq / da
        r2 = dc / qq
    else:
        r1 = lo
        r2 = lo
    r1 = clean_root(r1, lo, hi)
    r2 = clean_root(r2, lo, hi)
    c_lo, c_hi = min(r1, r2), max(r1, r2)
    cell = (hi - lo) / (n - 1)
    cand[0] = 0
    cand[1] = n - 1
    centre_a = piece_centre(c0, c1, c2, c3, lo, c_lo, iters, lo, cell)
    centre_b = piece_centre(c0, c1, c2, c3, c_hi, hi, iters, lo, cell)
    for o in range(3):
        cand[2 + o] = min(max(centre_a + o - 1, 0), n - 1)
        cand[5 + o] = min(max(centre_b + o - 1, 0), n - 1)
    # choose_candidate
    base = n - (n + 1) // 2
    best = math.inf
    best_key = INT32_MAX
    for c in range(cand.shape[0]):
        ci = cand[c]
        upper = ci if ci >= base else n - 1 - ci
        at = upper if symmetric else ci
        key = -upper if symmetric else ci
        v = efe_at(m0, s, q0, w, p, grid[at], beta, alpha, goal_mean, goal_var, eta, scale)
        if v < best or (v == best and key < best_key):
            best = v
            best_key = key
    index = n - 1 + best_key if symmetric else best_key
    return index, best


@njit(cache=True, error_model="numpy", inline="always")
def fill_memories(yhist, uhist, flat, after_read):
    """The agents' memories side by side in ``flat`` (outputs, then controls). ``after_read``: the
    layout for choosing u_k, with 0 in the current control's slot and the older controls behind it."""
    n_agents, hist = yhist.shape
    mem_u = uhist.shape[1]
    for i in range(n_agents):
        for h in range(hist):
            flat[i * hist + h] = yhist[i, h]
        if after_read:
            flat[n_agents * hist + i * mem_u] = 0.0
            for h in range(1, mem_u):
                flat[n_agents * hist + i * mem_u + h] = uhist[i, h - 1]
        else:
            for h in range(mem_u):
                flat[n_agents * hist + i * mem_u + h] = uhist[i, h]


@njit(cache=True, error_model="numpy", inline="always")
def regressor(flat, gather, features, i, x):
    """Agent i's regressor from the memories: its own gathered slots, 0 where it has no such feature."""
    for k in range(x.shape[0]):
        x[k] = flat[gather[i, k]] if features[i, k] else 0.0


@njit(cache=True, error_model="numpy", inline="always")
def push(memory, i, value):
    """Newest first: shift agent i's memory row by one and put ``value`` in front."""
    for h in range(memory.shape[1] - 1, 0, -1):
        memory[i, h] = memory[i, h - 1]
    memory[i, 0] = value


@njit(cache=True, error_model="numpy", inline="always")
def plant_step(phi, gamma, state, u, nxt):
    """state <- Phi state + Gamma u (linalg.matvec: each product summed left to right, then added)."""
    ns = state.shape[0]
    for r1 in range(ns):
        acc = phi[r1, 0] * state[0]
        for k in range(1, ns):
            acc = acc + phi[r1, k] * state[k]
        acc_u = gamma[r1, 0] * u[0]
        for k in range(1, gamma.shape[1]):
            acc_u = acc_u + gamma[r1, k] * u[k]
        nxt[r1] = acc + acc_u
    for r1 in range(ns):
        state[r1] = nxt[r1]


@njit(cache=True, error_model="numpy")
def episode(noise, phi, gamma, init_state, obs_std, u_min, u_max, grid, centred, iters, gather, features, j, hist,
            mem_u, log_norm, alpha0, beta0, sqrt_lambda0, eta, goal_mean, goal_var, scale,
            out_u, out_y, out_z, out_surprise, out_efe):
    """One episode (engine order: read, score and update, act, step the plant), written into the out rows."""
    n_agents, d = gather.shape
    steps = out_u.shape[0]
    ns = init_state.shape[0]
    mean = np.zeros((n_agents, d))
    chol = np.zeros((n_agents, d, d))
    for i in range(n_agents):
        for k in range(d):
            chol[i, k, k] = sqrt_lambda0
    alpha = np.full(n_agents, alpha0)
    beta = np.full(n_agents, beta0)
    yhist = np.zeros((n_agents, hist))
    uhist = np.zeros((n_agents, mem_u))
    flat = np.zeros(n_agents * hist + n_agents * mem_u)
    x = np.zeros(d)
    z = np.zeros(d)
    gain = np.zeros(d)
    t = np.zeros(d + 1)
    suffix = np.zeros(d)
    new = np.zeros((d, d))
    f = np.zeros(d)
    g = np.zeros(d)
    ej = np.zeros(d)
    cand = np.zeros(8, np.int64)
    state = init_state.copy()
    nxt = np.zeros(ns)
    u = np.zeros(n_agents)
    y = np.zeros(n_agents)
    for i in range(n_agents):
        y[i] = state[i] + obs_std * noise[0, i]
    for step in range(steps):
        # x: the regressors of the memories before y_k enters them
        fill_memories(yhist, uhist, flat, False)
        ln = log_norm[step]
        for i in range(n_agents):
            regressor(flat, gather, features, i, x)
            ch = chol[i]
            forward(ch, x, z)
            r = dot(z, z)
            backward(ch, z, gain)
            loc = dot(mean[i], x)
            err = y[i] - loc
            denom = 1.0 + r
            nu = 2.0 * alpha[i]
            scale2 = beta[i] / alpha[i] * denom
            dev = y[i] - loc
            z2 = dev * dev / (nu * scale2)
            logpdf = ln - 0.5 * math.log(math.pi * nu * scale2) - 0.5 * (nu + 1.0) * math.log1p(z2)
            out_surprise[step, i] = -logpdf
            ratio = err / denom
            for k in range(d):
                mean[i, k] = mean[i, k] + gain[k] * ratio
            chol_rank1_update(ch, z, t, suffix, new)
            for r1 in range(d):
                for c1 in range(d):
                    ch[r1, c1] = new[r1, c1]
            alpha[i] = alpha[i] + 0.5
            beta[i] = beta[i] + 0.5 * err * err / denom
        # y_k enters the output memory; x0 has 0 in the current control's slot
        for i in range(n_agents):
            push(yhist, i, y[i])
        fill_memories(yhist, uhist, flat, True)
        for i in range(n_agents):
            regressor(flat, gather, features, i, x)
            index, best = act(chol[i], mean[i], alpha[i], beta[i], x, j, grid, u_min, u_max, centred, iters,
                              goal_mean[i], goal_var[i], eta, scale, f, g, ej, cand)
            u[i] = grid[index]
            out_efe[step, i] = best
        for i in range(n_agents):
            push(uhist, i, u[i])
            out_u[step, i] = u[i]
            out_y[step, i] = y[i]
        # the plant: s' = Phi s + Gamma clip(u) (linalg.matvec, each product summed left to right)
        for i in range(n_agents):
            u[i] = min(max(u[i], u_min), u_max)
        plant_step(phi, gamma, state, u, nxt)
        for i in range(n_agents):
            out_z[step, i] = state[i] + obs_std * 0.0
            y[i] = state[i] + obs_std * noise[step + 1, i]


@njit(parallel=True, cache=True, error_model="numpy")
def episodes(noise, phi, gamma, init_state, obs_std, u_min, u_max, grid, centred, iters, gather, features, j, hist,
             mem_u, log_norm, alpha0, beta0, sqrt_lambda0, eta, goal_mean, goal_var, scale,
             out_u, out_y, out_z, out_surprise, out_efe):
    """:func:`episode` for every row of ``noise`` (episodes, steps + 1, agents), in parallel over episodes."""
    for e in prange(noise.shape[0]):
        episode(noise[e], phi, gamma, init_state, obs_std, u_min, u_max, grid, centred, iters, gather, features, j,
                hist, mem_u, log_norm, alpha0, beta0, sqrt_lambda0, eta, goal_mean, goal_var, scale,
                out_u[e], out_y[e], out_z[e], out_surprise[e], out_efe[e])
