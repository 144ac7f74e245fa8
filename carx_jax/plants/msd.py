"""Chain of masses joined by springs and dampers (the paper's double MSD for n = 2).

Equation of motion (paper, eq. of motion in Sec. 4.1), mass i attached to mass
i-1 (mass 0 is the wall) by spring k_i and damper c_i:

    M zdd = -C zd - K z + u,   K = tridiag(-k_{i+1}, k_i + k_{i+1}, -k_{i+1}),

and C likewise from c. State order is ``[z_1..z_n, v_1..v_n]``; the agents read
the positions plus Gaussian noise.

The plant is linear, so every integrator here is an affine map per substep,
``s' = A s + B u``, and ``substeps`` of them with the control held compose into
one affine map per agent step, ``s' = Phi s + Gamma u``. :func:`discretize`
computes (Phi, Gamma) once per episode; :func:`step` applies it.
:func:`substep` is the same update written out as formulas, for tests and for
plants that cannot be composed.

Integrators (``integrator``):
  * ``verlet``: velocity (Stormer-)Verlet, z' = z + dt v + dt^2/2 a, v' = v +
    dt/2 (a + a'). Damping makes a' depend on v'; the implicit equation is linear
    and solved exactly, so the scheme is second order.
  * ``exact``: zero-order hold, ``expm([[A, B], [0, 0]] dt)``; the exact solution
    for a control held over the substep (the oracle for the other two).
  * ``legacy``: the authors' published code: an Euler step from the old state
    plus ``dt * [dt/2 u/m, u/m]``, so the control enters the velocity twice and
    the static displacement under a constant control is doubled. Only for
    reproducing the published figures.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import expm

from carx_jax import linalg
from carx_jax.types import Array


class MSDParams(NamedTuple):
    """Physical constants (traced, so a sweep can vmap over them)."""

    mass: Array  # (n,)
    damping: Array  # (n,)
    stiffness: Array  # (n,)
    dt: Array  # ()
    u_min: Array  # ()
    u_max: Array  # ()
    obs_noise_std: Array  # ()
    init_state: Array  # (2n,)


class MSDStep(NamedTuple):
    """One agent step as an affine map of the state: s' = phi s + gamma clip(u)."""

    phi: Array  # (2n, 2n)
    gamma: Array  # (2n, n)
    u_min: Array
    u_max: Array


def chain_matrix(coef: Array) -> Array:
    """Tridiagonal chain matrix: diag k_i + k_{i+1}, off-diagonals -k_{i+1}."""
    n = coef.shape[0]
    nxt = jnp.concatenate([coef[1:], jnp.zeros((1,), coef.dtype)])
    off = -coef[1:]
    mat = jnp.diag(coef + nxt)
    if n > 1:
        mat = mat + jnp.diag(off, 1) + jnp.diag(off, -1)
    return mat


def accel(params: MSDParams, z: Array, v: Array, u: Array) -> Array:
    """a(z, v, u) = M^-1 (-C v - K z + u)."""
    c = chain_matrix(params.damping)
    k = chain_matrix(params.stiffness)
    return (-c @ v - k @ z + u) / params.mass


def continuous(params: MSDParams) -> tuple[Array, Array]:
    """(A, B) of the continuous-time system s_dot = A s + B u."""
    n = params.mass.shape[0]
    minv = 1.0 / params.mass
    c = chain_matrix(params.damping)
    k = chain_matrix(params.stiffness)
    eye, zero = jnp.eye(n, dtype=params.mass.dtype), jnp.zeros((n, n), params.mass.dtype)
    a = jnp.block([[zero, eye], [-minv[:, None] * k, -minv[:, None] * c]])
    b = jnp.concatenate([zero, jnp.diag(minv)], axis=0)
    return a, b


def substep(params: MSDParams, state: Array, u: Array, integrator: str) -> Array:
    """One substep of length dt with control u (already clamped), written as formulas."""
    n = params.mass.shape[0]
    z, v = state[:n], state[n:]
    dt = params.dt
    a0 = accel(params, z, v, u)
    if integrator == "verlet":
        z1 = z + dt * v + 0.5 * dt**2 * a0
        # v1 = v + dt/2 (a0 + M^-1(-C v1 - K z1 + u))  <=>  (I + dt/2 M^-1 C) v1 = rhs
        c = chain_matrix(params.damping)
        k = chain_matrix(params.stiffness)
        lhs = jnp.eye(n, dtype=state.dtype) + 0.5 * dt * c / params.mass[:, None]
        rhs = v + 0.5 * dt * (a0 + (-k @ z1 + u) / params.mass)
        v1 = jnp.linalg.solve(lhs, rhs)
        return jnp.concatenate([z1, v1])
    if integrator == "legacy":
        return state + dt * jnp.concatenate([v, a0]) + dt * jnp.concatenate([0.5 * dt * u, u]) / jnp.tile(
            params.mass, 2
        )
    if integrator == "exact":
        a, b = continuous(params)
        phi, gamma = _zoh(a, b, dt)
        return phi @ state + gamma @ u
    raise ValueError(f"plant.integrator = {integrator!r}: must be one of verlet, exact, legacy")


def _zoh(a: Array, b: Array, dt: Array) -> tuple[Array, Array]:
    """Zero-order-hold discretisation via the augmented matrix exponential."""
    ns, nu = b.shape
    aug = jnp.zeros((ns + nu, ns + nu), a.dtype).at[:ns, :ns].set(a).at[:ns, ns:].set(b)
    e = expm(aug * dt)
    return e[:ns, :ns], e[:ns, ns:]


def substep_map(params: MSDParams, integrator: str) -> tuple[Array, Array]:
    """(A_d, B_d) with substep(s, u) = A_d s + B_d u, read off the formulas by linearity."""
    n = params.mass.shape[0]
    if integrator == "exact":
        return _zoh(*continuous(params), params.dt)
    zero_u = jnp.zeros((n,), params.mass.dtype)
    eye_s = jnp.eye(2 * n, dtype=params.mass.dtype)
    a_d = jax.vmap(lambda s: substep(params, s, zero_u, integrator), out_axes=1)(eye_s)
    zero_s = jnp.zeros((2 * n,), params.mass.dtype)
    b_d = jax.vmap(lambda e: substep(params, zero_s, e, integrator), out_axes=1)(jnp.eye(n, dtype=params.mass.dtype))
    return a_d, b_d


def discretize(params: MSDParams, *, integrator: str, substeps: int) -> MSDStep:
    """Compose ``substeps`` substeps with the control held into one affine map.

    With the augmented matrix G = [[A_d, B_d], [0, I]], G^N = [[A_d^N, sum_i A_d^i B_d], [0, I]].
    For ``exact`` the composition is the same ZOH over N dt, computed directly.
    """
    n = params.mass.shape[0]
    if integrator == "exact":
        phi, gamma = _zoh(*continuous(params), params.dt * substeps)
    else:
        a_d, b_d = substep_map(params, integrator)
        dtype = a_d.dtype
        g = jnp.block([[a_d, b_d], [jnp.zeros((n, 2 * n), dtype), jnp.eye(n, dtype=dtype)]])
        gn = jnp.linalg.matrix_power(g, substeps)
        phi, gamma = gn[: 2 * n, : 2 * n], gn[: 2 * n, 2 * n :]
    return MSDStep(phi=phi, gamma=gamma, u_min=params.u_min, u_max=params.u_max)


def init(params: MSDParams) -> Array:
    return params.init_state


def step(step_params: MSDStep, state: Array, u: Array) -> Array:
    """One agent step: the control is clamped to [u_min, u_max] and held over all substeps."""
    u = jnp.clip(u, step_params.u_min, step_params.u_max)
    return linalg.matvec(step_params.phi, state) + linalg.matvec(step_params.gamma, u)


def step_loop(params: MSDParams, state: Array, u: Array, *, integrator: str, substeps: int) -> Array:
    """The same agent step as an explicit loop of substeps (reference for :func:`step`)."""
    u = jnp.clip(u, params.u_min, params.u_max)
    return jax.lax.fori_loop(0, substeps, lambda _, s: substep(params, s, u, integrator), state)


def positions(state: Array) -> Array:
    return state[: state.shape[0] // 2]


def observe(params: MSDParams, state: Array, noise: Array) -> Array:
    """y = positions + sqrt(obs_noise_var) * noise."""
    return positions(state) + params.obs_noise_std * noise


def make_params(cfg, dtype) -> MSDParams:
    """MSDParams from a :class:`carx_jax.config.PlantConfig`."""
    arr = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return MSDParams(
        mass=arr(cfg.mass),
        damping=arr(cfg.damping),
        stiffness=arr(cfg.stiffness),
        dt=arr(cfg.dt),
        u_min=arr(cfg.u_min),
        u_max=arr(cfg.u_max),
        obs_noise_std=arr(cfg.obs_noise_var) ** 0.5,
        init_state=arr(tuple(cfg.init_position) + tuple(cfg.init_velocity)),
    )
