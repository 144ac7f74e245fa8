"""Chain of masses joined by springs and dampers (the paper's double MSD for n = 2).

Equation of motion (paper, eq. of motion in Sec. 4.1), mass i attached to mass
i-1 (mass 0 is the wall) by spring k_i and damper c_i:

    M zdd = -C zd - K z + u + w,   K = tridiag(-k_{i+1}, k_i + k_{i+1}, -k_{i+1}),

and C likewise from c. State order is ``[z_1..z_n, v_1..v_n]``; agent i pushes
mass i (input i) and reads its position (output i) plus Gaussian noise; ``w``
is an optional process noise: zero-mean Gaussian forces of variance
``process_noise_var`` on each mass, held over an agent step. ``actuated``
(default: every mass) says which masses have a motor; a mass without one has a
passive agent (it reads and predicts its position and never acts), and its
force input is exactly 0 whatever a controller sends (the process noise still
pushes it: it is a disturbance, not the motor).

The plant is linear, so every integrator here is an affine map per substep,
``s' = A s + B u``, and ``substeps`` of them with the control held compose into
one affine map per agent step, ``s' = Phi s + Gamma u`` (:func:`discretize`,
once per episode; :func:`step` applies it). :func:`substep` is the same update
written out as formulas, for tests.

Integrators (``integrator``, chosen once in the factory):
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

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import expm

from carx_jax import checks, linalg, plants
from carx_jax.types import Array

NAME = "msd_chain"
INTEGRATORS = ("verlet", "exact", "legacy")


@dataclasses.dataclass(frozen=True)
class MSDConfig:
    """The plant section (``plant.*``): a chain of masses, springs and dampers.

    Mass i hangs from mass i-1 (mass 0 is the wall) through spring ``stiffness[i]``
    and damper ``damping[i]``; agent i pushes mass i and reads its position.
    """

    name: str = NAME
    integrator: str = "verlet"
    mass: tuple[float, ...] = (1.0, 1.0)
    damping: tuple[float, ...] = (0.1, 0.1)
    stiffness: tuple[float, ...] = (1.0, 1.0)
    init_position: tuple[float, ...] = (0.0, 0.0)
    init_velocity: tuple[float, ...] = (0.0, 0.0)
    dt: float = 0.01
    substeps: int = 120
    u_min: float = -1.0
    u_max: float = 1.0
    obs_noise_var: float = 1e-5
    process_noise_var: float = 0.0
    actuated: tuple[bool, ...] = ()  # per mass: has a motor; empty: every mass

    def __post_init__(self):
        checks.choice("plant.name", self.name, (NAME,))
        checks.choice("plant.integrator", self.integrator, INTEGRATORS)
        checks.each("plant.mass", self.mass, checks.positive)
        n = len(self.mass)
        for key in ("damping", "stiffness", "init_position", "init_velocity"):
            checks.length(f"plant.{key}", getattr(self, key), n, f"mass ({n}, like plant.mass)")
        checks.each("plant.damping", self.damping, checks.finite)
        checks.each("plant.stiffness", self.stiffness, checks.finite)
        checks.each("plant.init_position", self.init_position, checks.finite)
        checks.each("plant.init_velocity", self.init_velocity, checks.finite)
        checks.positive("plant.dt", self.dt)
        checks.int_at_least("plant.substeps", self.substeps, 1)
        checks.finite("plant.u_min", self.u_min)
        checks.finite("plant.u_max", self.u_max)
        if not self.u_min < self.u_max:
            raise checks.ConfigError("plant.u_min", self.u_min, f"must be < plant.u_max ({self.u_max})")
        checks.nonneg("plant.obs_noise_var", self.obs_noise_var)
        checks.nonneg("plant.process_noise_var", self.process_noise_var)
        if self.actuated:
            checks.length("plant.actuated", self.actuated, n, f"mass ({n}, like plant.mass), or [] for every mass")
            if not any(self.actuated):
                raise checks.ConfigError("plant.actuated", list(self.actuated), "must give at least one mass a motor")

    @property
    def motors(self) -> tuple[bool, ...]:
        """Per mass: whether it has a motor."""
        return tuple(bool(a) for a in self.actuated) if self.actuated else (True,) * self.n_masses

    @property
    def n_masses(self) -> int:
        return len(self.mass)

    @property
    def step_seconds(self) -> float:
        """Simulated time of one agent step (dt * substeps)."""
        return self.dt * self.substeps

    def static(self) -> tuple:
        """Everything about this plant that decides the compiled code."""
        return (NAME, self.integrator, self.substeps, self.n_masses, self.process_noise_var > 0,
                self.motors if not all(self.motors) else None)

    def linear_model(self) -> plants.LinearModel:
        """The exact map over one agent step (host NumPy), for known-model controllers."""
        return linear_model(self)

    def signals(self) -> plants.Signals:
        n = self.n_masses
        return plants.Signals(
            outputs=tuple(f"mass {i + 1}" for i in range(n)),
            inputs=tuple(f"force {i + 1}" for i in range(n)),
            drives=tuple(i if m else None for i, m in enumerate(self.motors)),
            u_min=(float(self.u_min),) * n,
            u_max=(float(self.u_max),) * n,
            step_seconds=self.step_seconds,
            disturbances=n if self.process_noise_var > 0 else 0,
        )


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
    process_noise_std: Array | float = 0.0  # ()


class MSDStep(NamedTuple):
    """One agent step as an affine map of the state: s' = phi s + gamma (clip(u) + w_std w)."""

    phi: Array  # (2n, 2n)
    gamma: Array  # (2n, n)
    u_min: Array
    u_max: Array
    w_std: Array | float = 0.0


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


def _zoh(a: Array, b: Array, dt: Array) -> tuple[Array, Array]:
    """Zero-order-hold discretisation via the augmented matrix exponential."""
    ns, nu = b.shape
    aug = jnp.zeros((ns + nu, ns + nu), a.dtype).at[:ns, :ns].set(a).at[:ns, ns:].set(b)
    e = expm(aug * dt)
    return e[:ns, :ns], e[:ns, ns:]


# --------------------------------------------------------------------------- integrators


def _verlet_substep(params: MSDParams, state: Array, u: Array) -> Array:
    n = params.mass.shape[0]
    z, v = state[:n], state[n:]
    dt = params.dt
    a0 = accel(params, z, v, u)
    z1 = z + dt * v + 0.5 * dt**2 * a0
    # v1 = v + dt/2 (a0 + M^-1(-C v1 - K z1 + u))  <=>  (I + dt/2 M^-1 C) v1 = rhs
    c = chain_matrix(params.damping)
    k = chain_matrix(params.stiffness)
    lhs = jnp.eye(n, dtype=state.dtype) + 0.5 * dt * c / params.mass[:, None]
    rhs = v + 0.5 * dt * (a0 + (-k @ z1 + u) / params.mass)
    v1 = jnp.linalg.solve(lhs, rhs)
    return jnp.concatenate([z1, v1])


def _legacy_substep(params: MSDParams, state: Array, u: Array) -> Array:
    n = params.mass.shape[0]
    z, v = state[:n], state[n:]
    dt = params.dt
    a0 = accel(params, z, v, u)
    return state + dt * jnp.concatenate([v, a0]) + dt * jnp.concatenate([0.5 * dt * u, u]) / jnp.tile(params.mass, 2)


def _exact_substep(params: MSDParams, state: Array, u: Array) -> Array:
    phi, gamma = _zoh(*continuous(params), params.dt)
    return phi @ state + gamma @ u


def _composed_by_linearity(substep: Callable) -> Callable[[MSDParams, int], tuple[Array, Array]]:
    """``substeps`` substeps with the control held, as one affine map (Phi, Gamma).

    The substep's (A_d, B_d) are read off its formulas by linearity; with the
    augmented matrix G = [[A_d, B_d], [0, I]], G^N = [[A_d^N, sum_i A_d^i B_d], [0, I]].
    """

    def composed(params: MSDParams, substeps: int) -> tuple[Array, Array]:
        n = params.mass.shape[0]
        zero_u = jnp.zeros((n,), params.mass.dtype)
        eye_s = jnp.eye(2 * n, dtype=params.mass.dtype)
        a_d = jax.vmap(lambda s: substep(params, s, zero_u), out_axes=1)(eye_s)
        zero_s = jnp.zeros((2 * n,), params.mass.dtype)
        b_d = jax.vmap(lambda e: substep(params, zero_s, e), out_axes=1)(jnp.eye(n, dtype=params.mass.dtype))
        g = jnp.block([[a_d, b_d], [jnp.zeros((n, 2 * n), a_d.dtype), jnp.eye(n, dtype=a_d.dtype)]])
        gn = jnp.linalg.matrix_power(g, substeps)
        return gn[: 2 * n, : 2 * n], gn[: 2 * n, 2 * n :]

    return composed


def _exact_composed(params: MSDParams, substeps: int) -> tuple[Array, Array]:
    return _zoh(*continuous(params), params.dt * substeps)  # the same ZOH over N dt, directly


class Integrator(NamedTuple):
    """An integrator: its substep as formulas, and ``substeps`` of them composed into (Phi, Gamma)."""

    name: str
    substep: Callable[[MSDParams, Array, Array], Array]
    composed: Callable[[MSDParams, int], tuple[Array, Array]]


SOLVERS = {
    "verlet": Integrator("verlet", _verlet_substep, _composed_by_linearity(_verlet_substep)),
    "exact": Integrator("exact", _exact_substep, _exact_composed),
    "legacy": Integrator("legacy", _legacy_substep, _composed_by_linearity(_legacy_substep)),
}


def _solver(integrator: str | Integrator) -> Integrator:
    if isinstance(integrator, Integrator):
        return integrator
    try:
        return SOLVERS[integrator]
    except KeyError:
        raise ValueError(f"plant.integrator = {integrator!r}: must be one of {', '.join(SOLVERS)}") from None


def substep(params: MSDParams, state: Array, u: Array, integrator: str | Integrator) -> Array:
    """One substep of length dt with control u (already clamped), written as formulas."""
    return _solver(integrator).substep(params, state, u)


def substep_map(params: MSDParams, integrator: str | Integrator) -> tuple[Array, Array]:
    """(A_d, B_d) with substep(s, u) = A_d s + B_d u."""
    return _solver(integrator).composed(params, 1)


def discretize(params: MSDParams, *, integrator: str | Integrator, substeps: int) -> MSDStep:
    """Compose ``substeps`` substeps with the control held into one affine map."""
    phi, gamma = _solver(integrator).composed(params, substeps)
    return MSDStep(phi=phi, gamma=gamma, u_min=params.u_min, u_max=params.u_max, w_std=params.process_noise_std)


# --------------------------------------------------------------------------- one agent step


def init(params: MSDParams) -> Array:
    return params.init_state


def step(step_params: MSDStep, state: Array, u: Array, w: Array | None = None) -> Array:
    """One agent step: the control is clamped to [u_min, u_max] and held over all substeps,
    plus the process-noise forces ``w_std w`` (not clamped) when ``w`` is given."""
    u = jnp.clip(u, step_params.u_min, step_params.u_max)
    if w is not None:
        u = u + step_params.w_std * w
    return linalg.matvec(step_params.phi, state) + linalg.matvec(step_params.gamma, u)


def step_loop(params: MSDParams, state: Array, u: Array, *, integrator: str | Integrator, substeps: int) -> Array:
    """The same agent step as an explicit loop of substeps (reference for :func:`step`)."""
    u = jnp.clip(u, params.u_min, params.u_max)
    one = _solver(integrator).substep
    return jax.lax.fori_loop(0, substeps, lambda _, s: one(params, s, u), state)


def positions(state: Array) -> Array:
    return state[: state.shape[0] // 2]


def observe(params: MSDParams, state: Array, noise: Array) -> Array:
    """y = positions + sqrt(obs_noise_var) * noise."""
    return positions(state) + params.obs_noise_std * noise


def make_params(cfg: MSDConfig, dtype) -> MSDParams:
    """MSDParams from the plant config."""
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
        process_noise_std=arr(cfg.process_noise_var) ** 0.5,
    )


# --------------------------------------------------------------------------- the same plant in NumPy (host)


def _np_chain(coef) -> np.ndarray:
    k = np.asarray(coef, float)
    n = len(k)
    m = np.diag(k + np.append(k[1:], 0.0))
    for i in range(n - 1):
        m[i, i + 1] = m[i + 1, i] = -k[i + 1]
    return m


def numpy_substep(plant: MSDConfig):
    """One substep ``s -> s'`` with the control held, by ``plant``'s integrator, in plain NumPy (float64):
    for host-side models and the benchmark's NumPy loop."""
    n = len(plant.mass)
    minv = 1.0 / np.asarray(plant.mass, float)
    c, k, dt = _np_chain(plant.damping), _np_chain(plant.stiffness), plant.dt
    acc = lambda z, v, u: minv * (-c @ v - k @ z + u)  # noqa: E731
    if plant.integrator == "verlet":
        lhs = np.eye(n) + 0.5 * dt * minv[:, None] * c

        def verlet(s, u):
            z, v = s[:n], s[n:]
            a0 = acc(z, v, u)
            z1 = z + dt * v + 0.5 * dt * dt * a0
            return np.concatenate([z1, np.linalg.solve(lhs, v + 0.5 * dt * (a0 + minv * (-k @ z1 + u)))])

        return verlet
    if plant.integrator == "legacy":
        return lambda s, u: s + dt * np.concatenate([s[n:], acc(s[:n], s[n:], u)]) + dt * np.concatenate(
            [0.5 * dt * u * minv, u * minv])
    # exact: the zero-order hold of one substep, by the matrix exponential of the augmented system
    a = np.zeros((3 * n, 3 * n))
    a[:n, n:2 * n] = np.eye(n)
    a[n:2 * n, :n], a[n:2 * n, n:2 * n], a[n:2 * n, 2 * n:] = -minv[:, None] * k, -minv[:, None] * c, np.diag(minv)
    from scipy.linalg import expm

    e = expm(a * dt)
    return lambda s, u: e[:2 * n, :2 * n] @ s + e[:2 * n, 2 * n:] @ u


def linear_model(plant: MSDConfig) -> plants.LinearModel:
    """The exact map over one agent step in NumPy: the substep's (A_d, B_d) read off by linearity,
    ``substeps`` of them composed (the engine's :func:`discretize`, on the host)."""
    n = plant.n_masses
    sub = numpy_substep(plant)
    a_d = np.stack([sub(e, np.zeros(n)) for e in np.eye(2 * n)], axis=1)
    b_d = np.stack([sub(np.zeros(2 * n), e) for e in np.eye(n)], axis=1)
    g = np.block([[a_d, b_d], [np.zeros((n, 2 * n)), np.eye(n)]])
    gn = np.linalg.matrix_power(g, plant.substeps)
    phi, gamma = gn[:2 * n, :2 * n], gn[:2 * n, 2 * n:]
    w = gamma * np.sqrt(plant.process_noise_var) if plant.process_noise_var > 0 else np.zeros((2 * n, 0))
    gamma = gamma * np.asarray(plant.motors, float)  # an input without a motor moves nothing
    return plants.LinearModel(phi=phi, gamma=gamma, c=np.eye(n, 2 * n),
                              x0=np.asarray(plant.init_position + plant.init_velocity, float), w_gamma=w,
                              obs_noise_var=float(plant.obs_noise_var))


def build(cfg: MSDConfig, dtype) -> plants.Plant:
    """The plant of ``cfg``: the integrator and substep count bound once."""
    solver, substeps = _solver(cfg.integrator), cfg.substeps
    signals = cfg.signals()
    noisy = signals.disturbances > 0

    motors = None if all(cfg.motors) else np.asarray(cfg.motors)

    def step_fn(constants: MSDStep, state: Array, u: Array, w: Array | None) -> Array:
        if motors is not None:  # a mass without a motor gets no force from the controller, exactly
            u = jnp.where(motors, jnp.clip(u, constants.u_min, constants.u_max), jnp.zeros_like(u))
        return step(constants, state, u, w if noisy else None)

    return plants.Plant(
        name=NAME,
        signals=signals,
        params=make_params(cfg, dtype),
        prepare=lambda params: discretize(params, integrator=solver, substeps=substeps),
        init=init,
        step=step_fn,
        observe=observe,
        static=cfg.static(),
    )


plants.register(NAME, MSDConfig, build, preset="msd")
