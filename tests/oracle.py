"""Plain-NumPy, loop-style reference ("oracle") for one ARX-EFE episode.

This module is deliberately written independently of the JAX engine, directly
from the maths (paper Sections 3-4 plus the engine's documented conventions),
so that tests can compare the engine against it.  It favours explicitness over
speed: Python loops over steps, agents and substeps; explicit regressor
vectors; the paper's update equations as written (explicit inverses/solves).

Only numpy and the standard library are used.

Public functions
----------------
oracle_plant_step(state, u, *, mass, damping, stiffness, dt, substeps,
                  u_min, u_max, integrator) -> new_state
oracle_episode(noise, *, mass, damping, stiffness, dt, substeps, u_min, u_max,
               obs_noise_var, integrator, coupled, efe_form, memory_y,
               memory_u, memory_other_y, alpha0, beta0, lambda0, eta,
               goal_mean, goal_var, n_grid,
               terms=("goal", "variance", "info_gain", "control_prior")) -> dict
"""

import math

import numpy as np

ALL_TERMS = ("goal", "variance", "info_gain", "control_prior")


# ---------------------------------------------------------------------------
# Plant: chain of n masses, spring/damper i joins mass i to mass i-1 (0 = wall)
# ---------------------------------------------------------------------------

def chain_matrix(coeffs):
    """Tridiagonal chain matrix for spring (or damper) coefficients k_1..k_n.

    K[i,i] = k_i + k_{i+1} (k_{n+1} = 0),  K[i,i+1] = K[i+1,i] = -k_{i+1}.
    For n = 2:  K = [[k1 + k2, -k2], [-k2, k2]].
    """
    k = np.asarray(coeffs, dtype=np.float64)
    n = k.shape[0]
    K = np.zeros((n, n))
    for i in range(n):
        K[i, i] = k[i] + (k[i + 1] if i + 1 < n else 0.0)
        if i + 1 < n:
            K[i, i + 1] = -k[i + 1]
            K[i + 1, i] = -k[i + 1]
    return K


def _plant_matrices(mass, damping, stiffness):
    m = np.asarray(mass, dtype=np.float64)
    Minv = np.diag(1.0 / m)
    C = chain_matrix(damping)
    K = chain_matrix(stiffness)
    return m, Minv, C, K


def _accel(z, v, u, Minv, C, K):
    """a(z, v, u) = M^{-1} (-C v - K z + u)."""
    return Minv @ (-C @ v - K @ z + u)


def expm(A):
    """Matrix exponential by scaling and squaring with a Taylor series.

    Scale A by 2^-s so that ||A 2^-s||_1 <= 1/2, sum the Taylor series until
    the terms stop changing the sum (at most 60 terms; with norm <= 1/2 the
    truncation error after ~20 terms is far below 1e-16), then square s times.
    """
    A = np.asarray(A, dtype=np.float64)
    n = A.shape[0]
    norm = np.max(np.sum(np.abs(A), axis=0)) if n else 0.0
    s = 0
    if norm > 0.5:
        s = int(math.ceil(math.log2(norm / 0.5)))
    As = A / (2.0 ** s)
    E = np.eye(n)
    term = np.eye(n)
    for j in range(1, 60):
        term = term @ As / j
        E_new = E + term
        if np.array_equal(E_new, E):
            break
        E = E_new
    for _ in range(s):
        E = E @ E
    return E


def zoh_matrices(mass, damping, stiffness, dt):
    """Exact zero-order-hold discretisation over one substep of length dt.

    A = [[0, I], [-M^-1 K, -M^-1 C]],  B = [[0], [M^-1]].
    expm([[A, B], [0, 0]] dt) = [[Phi, Gamma], [0, I]] with Phi = expm(A dt)
    and Gamma = int_0^dt expm(A s) ds B, so  x' = Phi x + Gamma u.
    """
    _, Minv, C, K = _plant_matrices(mass, damping, stiffness)
    n = Minv.shape[0]
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -Minv @ K
    A[n:, n:] = -Minv @ C
    B = np.zeros((2 * n, n))
    B[n:, :] = Minv
    aug = np.zeros((3 * n, 3 * n))
    aug[:2 * n, :2 * n] = A
    aug[:2 * n, 2 * n:] = B
    E = expm(aug * dt)
    return E[:2 * n, :2 * n], E[:2 * n, 2 * n:]


def oracle_plant_step(state, u, *, mass, damping, stiffness, dt, substeps,
                      u_min, u_max, integrator, actuated=None):
    """Advance the plant by one agent step (`substeps` substeps of length dt).

    state = [z_1..z_n, v_1..v_n];  u (length n) is clamped to [u_min, u_max]
    and held constant (zero-order hold) over all substeps.

    integrator:
      "verlet": z' = z + dt v + dt^2/2 a(z, v, u)
                v' = v + dt/2 (a(z, v, u) + a(z', v', u))
                The v' equation is linear in v':
                (I + dt/2 M^-1 C) v' = v + dt/2 (a(z,v,u) + M^-1(-K z' + u)),
                solved exactly with np.linalg.solve every substep.
      "exact":  [z;v]' = Phi [z;v] + Gamma u  (ZOH, see zoh_matrices).
      "legacy": state += dt [v; a(z,v,u)] + dt [dt/2 u/m; u/m]
                (the published code: control enters the velocity twice).
    """
    m, Minv, C, K = _plant_matrices(mass, damping, stiffness)
    n = m.shape[0]
    x = np.array(state, dtype=np.float64).copy()
    u = np.clip(np.asarray(u, dtype=np.float64), u_min, u_max)
    if actuated is not None:  # a mass without a motor gets no force at all
        u = np.array([ui if a else 0.0 for ui, a in zip(u, actuated)])

    if integrator == "verlet":
        lhs = np.eye(n) + 0.5 * dt * (Minv @ C)
        for _ in range(substeps):
            z, v = x[:n], x[n:]
            a0 = _accel(z, v, u, Minv, C, K)
            z_new = z + dt * v + 0.5 * dt * dt * a0
            rhs = v + 0.5 * dt * (a0 + Minv @ (-K @ z_new + u))
            v_new = np.linalg.solve(lhs, rhs)
            x = np.concatenate([z_new, v_new])
    elif integrator == "exact":
        Phi, Gamma = zoh_matrices(mass, damping, stiffness, dt)
        for _ in range(substeps):
            x = Phi @ x + Gamma @ u
    elif integrator == "legacy":
        for _ in range(substeps):
            z, v = x[:n], x[n:]
            a0 = _accel(z, v, u, Minv, C, K)
            x = (x + dt * np.concatenate([v, a0])
                 + dt * np.concatenate([0.5 * dt * u / m, u / m]))
    else:
        raise ValueError(f"unknown integrator {integrator!r}")
    return x


# ---------------------------------------------------------------------------
# Agent: Normal-Gamma Bayesian ARX model
# ---------------------------------------------------------------------------

def student_t_logpdf(y, dof, loc, scale2):
    """log St(y; nu, loc, s^2) =
    lgamma((nu+1)/2) - lgamma(nu/2) - 1/2 log(nu pi s^2)
    - (nu+1)/2 log(1 + (y - loc)^2 / (nu s^2))."""
    nu = dof
    return (math.lgamma(0.5 * (nu + 1.0)) - math.lgamma(0.5 * nu)
            - 0.5 * math.log(nu * math.pi * scale2)
            - 0.5 * (nu + 1.0) * math.log1p((y - loc) ** 2 / (nu * scale2)))


def normal_logpdf(y, mean, var):
    """log N(y; m, v) = -1/2 log(2 pi v) - (y - m)^2 / (2 v)."""
    return -0.5 * math.log(2.0 * math.pi * var) - (y - mean) ** 2 / (2.0 * var)


def control_grid(n_grid, u_min, u_max):
    """u_i = c + h (2i - (n-1)) / (n-1), i = 0..n-1, c = mid, h = half-width.

    The integer numerator makes grid[i] and grid[n-1-i] exact mirror images
    about c (exact negatives when c = 0), which the tie-breaking relies on.
    """
    c = 0.5 * (u_min + u_max)
    h = 0.5 * (u_max - u_min)
    if n_grid == 1:
        return np.array([c])
    i = np.arange(n_grid)
    return c + h * (2 * i - (n_grid - 1)).astype(np.float64) / (n_grid - 1)


def seen_agents(i, n, coupled, coupling="full"):
    """The other agents whose memories agent i keeps, in increasing order: every other agent
    (coupling "full"), agents i - 1 and i + 1 ("neighbours"), or none (uncoupled)."""
    if not coupled or coupling == "none":
        return []
    if coupling == "neighbours":
        return [j for j in (i - 1, i + 1) if 0 <= j < n]
    return [j for j in range(n) if j != i]


def _regressor(i, y_lags, u_lags, coupled, memory_y, memory_u,
               memory_other_y, *, coupling="full", other_u=None,
               memory_other_u=0, active=None):
    """Regressor for agent i, holding only the slots it uses.

    y_lags: (L, n) readings, row 0 most recent;  u_lags: own controls, entry 0
    most recent;  other_u: (n, >= memory_other_u) the other agents' control
    lags, row j for agent j.  Layout: [own y lags, seen agents' y lags in
    increasing agent order, own control lags (agents with a motor only), seen
    agents' control lags (those with a motor) in increasing agent order].
    """
    n = y_lags.shape[1]
    active = [True] * n if active is None else list(active)
    seen = seen_agents(i, n, coupled, coupling)
    parts = [y_lags[:memory_y, i]]
    for j in seen:
        parts.append(y_lags[:memory_other_y, j])
    if active[i]:
        parts.append(u_lags[:memory_u])
    if memory_other_u:
        for j in seen:
            if active[j]:
                parts.append(other_u[j, :memory_other_u])
    return np.concatenate(parts)


def efe_grid(X, u_grid, mu, Lam_inv, a, b, goal_m, goal_v, eta, efe_form,
             terms):
    """Expected free energy J(u) at every grid point.

    X: (n_grid, D) explicit regressors x(u).  m(u) = mu' x(u),
    q(u) = x(u)' Lambda^-1 x(u).
      paper:  (m-m*)^2/(2v*) + b/(a-1)(q+1)/(2v*) - 1/2 ln(q+1) + eta/2 u^2
      legacy: (m-m*)^2/v*    + b/(a-1)(q+1)/v*    -     ln(q+1) + eta/2 u^2
    The sums are written as elementwise products reduced along an axis (not
    BLAS matmuls) so every grid row is summed in the same order: this keeps
    J exactly symmetric when the control coefficients are exactly zero.
    """
    m = np.sum(X * mu[None, :], axis=1)
    q = np.sum(X[:, :, None] * Lam_inv[None, :, :] * X[:, None, :],
               axis=(1, 2))
    J = np.zeros(X.shape[0])
    if efe_form == "paper":
        scale, ig = 1.0 / (2.0 * goal_v), 0.5
    elif efe_form == "legacy":
        scale, ig = 1.0 / goal_v, 1.0
    else:
        raise ValueError(f"unknown efe_form {efe_form!r}")
    if "goal" in terms:
        J = J + (m - goal_m) ** 2 * scale
    if "variance" in terms:
        J = J + b / (a - 1.0) * (q + 1.0) * scale
    if "info_gain" in terms:
        J = J - ig * np.log(q + 1.0)
    if "control_prior" in terms:
        J = J + 0.5 * eta * u_grid ** 2
    return J


# ---------------------------------------------------------------------------
# Episode
# ---------------------------------------------------------------------------

def oracle_episode(noise, *, mass, damping, stiffness, dt, substeps, u_min,
                   u_max, obs_noise_var, integrator, coupled, efe_form,
                   memory_y, memory_u, memory_other_y, alpha0, beta0, lambda0,
                   eta, goal_mean, goal_var, n_grid,
                   terms=("goal", "variance", "info_gain", "control_prior"),
                   coupling="full", memory_other_u=0, actuated=None):
    """Run one episode; return dict of (T, n_agents) float64 arrays.

    coupling: which other agents a coupled agent sees ("full": all,
    "neighbours": i - 1 and i + 1).  memory_other_u: lags of the seen agents'
    controls in the regressor; when scoring y_k they are u_{k-1}, u_{k-2}, ...;
    when choosing u_k the first is the other's u_{k-1} again (it is assumed to
    hold its last control), then u_{k-1}, u_{k-2}, ...  actuated: per agent,
    whether its mass has a motor; an agent without one is passive: no control
    slots of its own, u = 0 always, its prediction and J those of u = 0.

    noise: (T+1, n) standard normals; row 0 makes reading y_1 (from the zero
    initial state), row k makes y_{k+1} (after plant step k).

    Step k (all agents simultaneously, same readings):
      1. read y_k
      2. x = [own y_{k-1..}, (others' y_{k-1..}), own u_{k-1..}]
      3. surprise = -log St(y_k; 2a, mu'x, b/a (1 + x'Lambda^-1 x)),
         goal_nll = -log N(y_k; m*, v*)       (belief before the update)
      4. Normal-Gamma update with (x, y_k):
         Lambda_k = Lambda_{k-1} + x x'
         mu_k     = Lambda_k^-1 (x y + Lambda_{k-1} mu_{k-1})
         alpha_k  = alpha_{k-1} + 1/2
         beta_k   = beta_{k-1} + 1/2 (y^2 - mu_k'Lambda_k mu_k
                                      + mu_{k-1}'Lambda_{k-1} mu_{k-1})
      5. u_k = grid[argmin J(u)] with x(u) = [y_k.., (others' y_k..), u,
         u_{k-1}..]; pred_mean = mu'x(u_k),
         pred_var = b/(a-1) (x(u_k)'Lambda^-1 x(u_k) + 1)  (updated belief)
      then the plant runs with the (clamped) controls; z[k] = positions.
    """
    noise = np.asarray(noise, dtype=np.float64)
    T = noise.shape[0] - 1
    n = len(mass)
    assert noise.shape[1] == n
    terms = tuple(terms)
    for t in terms:
        if t not in ALL_TERMS:
            raise ValueError(f"unknown EFE term {t!r}")
    goal_mean = np.asarray(goal_mean, dtype=np.float64)
    goal_var = np.asarray(goal_var, dtype=np.float64)

    active = [True] * n if actuated is None or len(actuated) == 0 else [bool(a) for a in actuated]
    seen = [seen_agents(i, n, coupled, coupling) for i in range(n)]
    ou = memory_other_u if any(seen) else 0
    D = [memory_y + len(seen[i]) * memory_other_y + (memory_u if active[i] else 0)
         + ou * sum(active[j] for j in seen[i]) for i in range(n)]
    L = max(memory_y, memory_other_y if any(seen) else 0, 1)  # y lags kept
    u_grid = control_grid(n_grid, u_min, u_max)
    u_cols = [memory_y + len(seen[i]) * memory_other_y for i in range(n)]  # current-control slot
    sd = math.sqrt(obs_noise_var)
    reg = dict(coupling=coupling, memory_other_u=ou, active=active)

    # Per-agent beliefs (mu0 = 0, Lambda0 = lambda0 I).
    mus = [np.zeros(D[i]) for i in range(n)]
    Lams = [lambda0 * np.eye(D[i]) for i in range(n)]
    alphas = [float(alpha0)] * n
    betas = [float(beta0)] * n

    # Memories, row/entry 0 = most recent; all start at zero.
    y_lags = np.zeros((L, n))
    u_lags = np.zeros((n, max(memory_u, ou, 1)))

    plant_kw = dict(mass=mass, damping=damping, stiffness=stiffness, dt=dt,
                    substeps=substeps, u_min=u_min, u_max=u_max,
                    integrator=integrator, actuated=active)
    state = np.zeros(2 * n)

    out = {key: np.zeros((T, n)) for key in
           ("y", "u", "z", "pred_mean", "pred_var", "surprise", "goal_nll", "efe")}

    y = state[:n] + sd * noise[0]
    for k in range(T):  # 0-based row k is the paper's step k+1
        u_now = np.zeros(n)
        for i in range(n):
            mu, Lam, a, b = mus[i], Lams[i], alphas[i], betas[i]
            yi = float(y[i])

            # 2-3. Regressor from the past; surprise with the prior belief.
            x = _regressor(i, y_lags, u_lags[i], coupled, memory_y, memory_u,
                           memory_other_y, other_u=u_lags, **reg)
            q = float(x @ np.linalg.solve(Lam, x))
            loc = float(mu @ x)
            out["surprise"][k, i] = -student_t_logpdf(
                yi, 2.0 * a, loc, b / a * (1.0 + q))
            out["goal_nll"][k, i] = -normal_logpdf(
                yi, goal_mean[i], goal_var[i])

            # 4. Normal-Gamma update, the paper's equations as written.
            Lam_new = Lam + np.outer(x, x)
            mu_new = np.linalg.solve(Lam_new, x * yi + Lam @ mu)
            a_new = a + 0.5
            b_new = b + 0.5 * (yi * yi - mu_new @ Lam_new @ mu_new
                               + mu @ Lam @ mu)
            mus[i], Lams[i], alphas[i], betas[i] = mu_new, Lam_new, a_new, b_new

        # Shift the new readings into the y memory (after every agent used
        # the old one for its update regressor).
        y_lags = np.vstack([y[None, :], y_lags[:-1]])

        for i in range(n):
            mu, Lam, a, b = mus[i], Lams[i], alphas[i], betas[i]
            # 5. Control-time regressor: u takes the first control slot, the
            # older controls shift one place back.
            u_ctrl = np.concatenate([[0.0], u_lags[i][:-1]])
            # the others' controls when choosing: each holds its last one
            held = np.concatenate([u_lags[:, :1], u_lags[:, :-1]], axis=1)
            x0 = _regressor(i, y_lags, u_ctrl, coupled, memory_y, memory_u,
                            memory_other_y, other_u=held, **reg)
            Lam_inv = np.linalg.inv(Lam)
            if active[i]:
                X = np.repeat(x0[None, :], u_grid.shape[0], axis=0)
                X[:, u_cols[i]] = u_grid
                grid = u_grid
            else:  # passive: the one "candidate" is u = 0, which x0 already is
                X, grid = x0[None, :], np.zeros(1)
            J = efe_grid(X, grid, mu, Lam_inv, a, b, goal_mean[i],
                         goal_var[i], eta, efe_form, terms)
            j = int(np.argmin(J))  # first minimum: lowest index wins ties
            u_now[i] = grid[j]
            out["efe"][k, i] = J[j]
            xs = X[j]
            out["pred_mean"][k, i] = float(np.sum(xs * mu))
            out["pred_var"][k, i] = b / (a - 1.0) * (
                float(xs @ np.linalg.solve(Lam, xs)) + 1.0)

        for i in range(n):
            u_lags[i] = np.concatenate([[u_now[i]], u_lags[i][:-1]])

        out["y"][k] = y
        out["u"][k] = u_now
        state = oracle_plant_step(state, u_now, **plant_kw)
        out["z"][k] = state[:n]
        y = state[:n] + sd * noise[k + 1]

    return out


# ---------------------------------------------------------------------------
# Self-check with the paper's settings
# ---------------------------------------------------------------------------

PAPER = dict(mass=(1.0, 1.0), damping=(0.1, 0.1), stiffness=(1.0, 1.0),
             dt=0.01, substeps=120, u_min=-1.0, u_max=1.0,
             obs_noise_var=1e-5, efe_form="paper", memory_y=2, memory_u=2,
             memory_other_y=2, alpha0=2.0, beta0=3.0, lambda0=1.0, eta=1e-3,
             goal_mean=(1.0, 2.0), goal_var=(1.0, 1.0), n_grid=999)

if __name__ == "__main__":
    import time

    plant = {k: PAPER[k] for k in ("mass", "damping", "stiffness")}
    # Static displacement check under a long constant control.
    u_const = np.array([0.0, 0.5])
    print("K^-1 u =", np.linalg.solve(chain_matrix(plant["stiffness"]),
                                      u_const))
    for integ in ("exact", "verlet", "legacy"):
        s = np.zeros(4)
        s = oracle_plant_step(s, u_const, **plant, dt=0.01, substeps=200000,
                              u_min=-1.0, u_max=1.0, integrator=integ)
        print(f"  {integ:6s} after 2000 s: z = {s[:2]}, v = {s[2:]}")

    noise = np.random.default_rng(0).standard_normal((91, 2))
    for integ in ("verlet", "exact", "legacy"):
        for coupled in (False, True):
            t0 = time.perf_counter()
            r = oracle_episode(noise, integrator=integ, coupled=coupled,
                               **PAPER)
            dt_run = time.perf_counter() - t0
            nz = np.nonzero(r["u"] != 0.0)
            first = ("none" if nz[0].size == 0 else
                     f"step {nz[0][0]} agent {nz[1][0]} u={r['u'][nz[0][0], nz[1][0]]:+.6f}")
            print(f"{integ:6s} coupled={coupled!s:5s} z_T={r['z'][-1]} "
                  f"mean surprise={r['surprise'].mean(axis=0)} "
                  f"u_1={r['u'][0]} first nonzero: {first} "
                  f"({dt_run:.3f} s)")


def kwargs_from_config(cfg):
    """oracle_episode's keyword arguments from an object shaped like carx_jax's ExperimentConfig.

    Only attributes are read (cfg.plant.*, cfg.agent.*), so this module still imports
    nothing of the engine.
    """
    p, a = cfg.plant, cfg.agent
    return dict(
        mass=p.mass, damping=p.damping, stiffness=p.stiffness, dt=p.dt, substeps=p.substeps,
        u_min=p.u_min, u_max=p.u_max, obs_noise_var=p.obs_noise_var, integrator=p.integrator,
        coupled=a.coupled, efe_form=a.efe_form, memory_y=a.memory_y, memory_u=a.memory_u,
        memory_other_y=a.memory_other_y, alpha0=a.alpha0, beta0=a.beta0, lambda0=a.lambda0, eta=a.eta,
        goal_mean=a.goal_mean, goal_var=a.goal_var, n_grid=a.n_grid, terms=a.efe_terms.names(),
        coupling=getattr(a, "coupling", "full"), memory_other_u=getattr(a, "memory_other_u", 0),
        actuated=getattr(p, "actuated", None) or None,
    )


def batch_posterior(x, y, mu0, lam0, alpha0, beta0):
    """Closed-form Normal-Gamma posterior of all n rows at once (the textbook formulas).

    Returns (mu, Lambda, alpha, beta) with Lambda = Lambda0 + X'X,
    mu = Lambda^-1 (Lambda0 mu0 + X'y), alpha = alpha0 + n/2 and
    beta = beta0 + (y'y + mu0'Lambda0 mu0 - mu'Lambda mu)/2.
    """
    lam = lam0 + x.T @ x
    mu = np.linalg.solve(lam, lam0 @ mu0 + x.T @ y)
    alpha = alpha0 + 0.5 * len(y)
    beta = beta0 + 0.5 * (y @ y + mu0 @ lam0 @ mu0 - mu @ lam @ mu)
    return mu, lam, alpha, beta
