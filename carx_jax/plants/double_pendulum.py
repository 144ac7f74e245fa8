"""A double pendulum of two uniform rods, with the acrobot and the pendubot as variants.

Two uniform rods (masses m1, m2, lengths l1, l2) hang from a fixed pivot, link 2
from the free end of link 1. The state is ``(theta1, theta2, w1, w2)``: absolute
angles from the downward vertical and their rates. The shoulder motor applies u1
between the ground and link 1, the elbow motor u2 between link 1 and link 2;
viscous friction d1 acts at the shoulder (on w1), d2 at the elbow (on w2 - w1).
With c = cos(theta1 - theta2), s = sin(theta1 - theta2) and

    Ja = (m1/3 + m2) l1^2,  Jb = m2 l2^2 / 3,  Jx = m2 l1 l2 / 2,
    mu1 = (m1/2 + m2) g l1,  mu2 = m2 g l2 / 2,

Lagrange's equations are M(theta) dw = r:

    [Ja,   Jx c] [dw1]   [ -Jx s w2^2 - mu1 sin(theta1) - d1 w1 + d2 (w2 - w1) + u1 - u2 ]
    [Jx c, Jb  ] [dw2] = [  Jx s w1^2 - mu2 sin(theta2) - d2 (w2 - w1) + u2             ]

solved in closed form (Cramer's rule; det M = Ja Jb - Jx^2 c^2 >= (Ja Jb) / 4 > 0
for rods, since Jx^2 = (9/4) m2 / (m1 + 3 m2) Ja Jb <= (3/4) Ja Jb). The total energy

    E = Ja w1^2 / 2 + Jx c w1 w2 + Jb w2^2 / 2 - mu1 cos(theta1) - mu2 cos(theta2)

obeys dE/dt = -d1 w1^2 - d2 (w2 - w1)^2 + u1 w1 + u2 (w2 - w1) (:func:`energy`).

Integrator: classical fourth-order Runge-Kutta, ``substeps`` steps of ``dt`` per
agent step with the control held (the only one: ``integrator = rk4``), in a
``lax.fori_loop`` over the static ``substeps`` (faster to run and to compile
than the loop unrolled, measured: :func:`step`). Float64 sines and cosines come
from :func:`sincos`, a vectorisable polynomial, not from XLA's scalar libm calls.

Motors: ``actuated`` says which exist. The plant always has two inputs (torque 1,
torque 2); each is clipped to ``[u_min, u_max]`` (a number for both inputs, or
one per input), then the process noise ``sqrt(process_noise_var) w`` is added
(torques held over the agent step, like the mass-spring-damper's forces), and an
input without a motor is then set to exactly 0.0, whatever the controller sent
(a ``jnp.where`` on the static mask, so no noise reaches it either). ``w`` always
has two entries when there is process noise (``disturbances = 2``, the passive
one unused): the noise of a motor is then the same draw on the full plant and on
its acrobot or pendubot, whatever the mask. The acrobot (``plant=acrobot``) has
only the elbow motor, the pendubot (``plant=pendubot``) only the shoulder motor;
an output without a motor has a passive agent (``drives`` None).

Outputs: both angles plus Gaussian noise of variance ``obs_noise_var``,
unwrapped (no modulo 2 pi). The plant is nonlinear: it has no ``linear_model()``,
so the known-model conditions (lqg, mpc) refuse it.

How the defaults were chosen (the task: hold the offset pose theta = (0.5, 0.5)
rad, ``experiment=double_pendulum``):

* rods of 1 kg and 1 m: the small-swing period of one such rod about its end is
  2 pi sqrt(2 l / 3 g) = 1.64 s; the double pendulum's two normal modes, from
  the linearised M^-1 diag(mu1, mu2), have periods 2.34 s and 0.87 s;
* an agent step of ``dt * substeps = 0.01 * 10 = 0.1`` s, short against the
  faster mode (9 agent steps per period), and RK4 substeps of 0.01 s, whose
  error over 10 s of half-radian swings is below 1e-6 rad (1e-7 to 8e-7 against
  DOP853, tests/test_double_pendulum.py);
* friction 0.1 N m s/rad at both joints: lightly damped, like the paper's
  mass-spring-damper (damping ratio 0.05): the slow mode's amplitude halves in
  40 s, the fast mode's in 0.9 s (eigenvalues of the linearised plant);
* torque limits +-15 N m on both inputs (one grid for the agents): the static
  torques that hold (0.5, 0.5) are u2 = mu2 sin(0.5) = 2.35 N m and
  u1 = u2 + mu1 sin(0.5) = 9.41 N m, so u1 has a margin of 1.6x and u2 of 6x; the
  limit of both is set by the shoulder, which carries both links;
* observation noise variance 1e-4 rad^2 (0.01 rad, 0.6 degrees), no process
  noise; the episode starts hanging at rest.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import checks, plants
from carx_jax.types import Array

NAME = "double_pendulum"
ACROBOT, PENDUBOT = "acrobot", "pendubot"
INTEGRATORS = ("rk4",)


def _limit(name: str, value: Any) -> tuple[float, float]:
    """A torque limit as a pair (one per input) from a number or a list of two numbers."""
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
    if number(value):
        pair = (float(value), float(value))
    elif isinstance(value, Sequence) and not isinstance(value, str) and len(value) == 2 and all(map(number, value)):
        pair = (float(value[0]), float(value[1]))
    else:
        raise checks.ConfigError(name, list(value) if isinstance(value, (tuple, list)) else value,
                                 "must be a number (both inputs) or a list of 2 numbers (one per input)")
    for i, v in enumerate(pair):
        checks.finite(f"{name}[{i}]" if not number(value) else name, v)
    return pair


@dataclasses.dataclass(frozen=True)
class DoublePendulumConfig:
    """The plant section (``plant.*``) of a double pendulum of two uniform rods (see the module docstring).

    Every per-link list has two entries (link 1, link 2); ``u_min``/``u_max`` are a number for both
    inputs or a list of two; ``actuated`` says which of the two motors exist.
    """

    name: str = NAME
    integrator: str = "rk4"
    mass: tuple[float, ...] = (1.0, 1.0)
    length: tuple[float, ...] = (1.0, 1.0)
    friction: tuple[float, ...] = (0.1, 0.1)
    gravity: float = 9.81
    init_position: tuple[float, ...] = (0.0, 0.0)
    init_velocity: tuple[float, ...] = (0.0, 0.0)
    dt: float = 0.01
    substeps: int = 10
    u_min: Any = -15.0
    u_max: Any = 15.0
    obs_noise_var: float = 1e-4
    process_noise_var: float = 0.0
    actuated: tuple[bool, ...] = (True, True)

    def __post_init__(self):
        own = type(self).__dataclass_fields__["name"].default
        checks.choice("plant.name", self.name, (own,))
        checks.choice("plant.integrator", self.integrator, INTEGRATORS)
        for key, what in (("mass", "link (2)"), ("length", "link (2)"), ("friction", "joint (2: shoulder, elbow)"),
                          ("init_position", "angle (2)"), ("init_velocity", "angle (2)"),
                          ("actuated", "input (2: shoulder torque, elbow torque)")):
            checks.length(f"plant.{key}", getattr(self, key), 2, what)
        checks.each("plant.mass", self.mass, checks.positive)
        checks.each("plant.length", self.length, checks.positive)
        checks.each("plant.friction", self.friction, checks.nonneg)
        checks.positive("plant.gravity", self.gravity)
        checks.each("plant.init_position", self.init_position, checks.finite)
        checks.each("plant.init_velocity", self.init_velocity, checks.finite)
        for i, a in enumerate(self.actuated):
            if not isinstance(a, (bool, np.bool_)):
                raise checks.ConfigError(f"plant.actuated[{i}]", a, "must be true or false")
        if not any(self.actuated):
            raise checks.ConfigError("plant.actuated", list(self.actuated),
                                     "must have at least one motor (true): [true, true], [false, true] (acrobot) "
                                     "or [true, false] (pendubot)")
        checks.positive("plant.dt", self.dt)
        checks.int_at_least("plant.substeps", self.substeps, 1)
        lo, hi = _limit("plant.u_min", self.u_min), _limit("plant.u_max", self.u_max)
        for i in range(2):
            if not lo[i] < hi[i]:
                field = "plant.u_min" if isinstance(self.u_min, (int, float)) else f"plant.u_min[{i}]"
                raise checks.ConfigError(field, lo[i], f"must be < plant.u_max ({hi[i]}) for torque {i + 1}")
        object.__setattr__(self, "u_min", self.u_min if isinstance(self.u_min, (int, float)) else lo)
        object.__setattr__(self, "u_max", self.u_max if isinstance(self.u_max, (int, float)) else hi)
        object.__setattr__(self, "actuated", tuple(bool(a) for a in self.actuated))
        checks.nonneg("plant.obs_noise_var", self.obs_noise_var)
        checks.nonneg("plant.process_noise_var", self.process_noise_var)

    @property
    def step_seconds(self) -> float:
        """Simulated time of one agent step (dt * substeps)."""
        return self.dt * self.substeps

    @property
    def limits(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """(u_min, u_max), one pair each (per input)."""
        return _limit("plant.u_min", self.u_min), _limit("plant.u_max", self.u_max)

    def static(self) -> tuple:
        """Everything about this plant that decides the compiled code."""
        return (NAME, self.integrator, self.substeps, self.actuated, self.process_noise_var > 0)

    def signals(self) -> plants.Signals:
        lo, hi = self.limits
        return plants.Signals(
            outputs=("angle 1", "angle 2"),
            inputs=("torque 1", "torque 2"),
            drives=tuple(i if a else None for i, a in enumerate(self.actuated)),
            u_min=lo,
            u_max=hi,
            step_seconds=self.step_seconds,
            disturbances=2 if self.process_noise_var > 0 else 0,
        )


@dataclasses.dataclass(frozen=True)
class AcrobotConfig(DoublePendulumConfig):
    """The acrobot: the double pendulum with the elbow motor only (``plant=acrobot``)."""

    name: str = ACROBOT
    actuated: tuple[bool, ...] = (False, True)


@dataclasses.dataclass(frozen=True)
class PendubotConfig(DoublePendulumConfig):
    """The pendubot: the double pendulum with the shoulder motor only (``plant=pendubot``)."""

    name: str = PENDUBOT
    actuated: tuple[bool, ...] = (True, False)


class DoublePendulumParams(NamedTuple):
    """Physical constants (traced, so a sweep can vmap over them); host NumPy when built."""

    mass: Array  # (2,)
    length: Array  # (2,)
    friction: Array  # (2,) shoulder, elbow
    gravity: Array  # ()
    dt: Array  # ()
    u_min: Array  # (2,)
    u_max: Array  # (2,)
    obs_noise_std: Array  # ()
    process_noise_std: Array  # ()
    init_state: Array  # (4,) theta1, theta2, w1, w2


class DoublePendulumConstants(NamedTuple):
    """The coefficients of the equations of motion (module docstring), computed once per episode."""

    ja: Array
    jb: Array
    jx: Array
    mu1: Array
    mu2: Array
    d1: Array
    d2: Array
    dt: Array
    u_min: Array  # (2,)
    u_max: Array  # (2,)
    w_std: Array  # ()


def prepare(params: DoublePendulumParams) -> DoublePendulumConstants:
    """The inertia and gravity coefficients from the masses and lengths (hoisted out of the time loop)."""
    m1, m2 = params.mass[0], params.mass[1]
    l1, l2 = params.length[0], params.length[1]
    g = params.gravity
    return DoublePendulumConstants(
        ja=(m1 / 3.0 + m2) * l1 * l1,
        jb=m2 * l2 * l2 / 3.0,
        jx=m2 * l1 * l2 / 2.0,
        mu1=(m1 / 2.0 + m2) * g * l1,
        mu2=m2 * g * l2 / 2.0,
        d1=params.friction[0],
        d2=params.friction[1],
        dt=params.dt,
        u_min=params.u_min,
        u_max=params.u_max,
        w_std=params.process_noise_std,
    )


# fdlibm's split of pi/2 (33 + 33 + 33 bits: n * _PIO2_1 and n * _PIO2_2 are exact for |n| < 2^20)
_PIO2_1, _PIO2_2, _PIO2_3 = 1.57079632673412561417e+00, 6.07710050630396597660e-11, 2.02226624871116645580e-21
# fdlibm's minimax kernels on [-pi/4, pi/4] (__kernel_sin, __kernel_cos)
_S = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
      2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_C = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
      -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)


def sincos(x: Array) -> tuple[Array, Array]:
    """(sin x, cos x) in float64 from additions, multiplications and floor, within 2 ulp of libm's for
    |x| < 2^19 pi/2 (about 8e5 rad; checked in tests/test_double_pendulum.py).

    XLA on a CPU computes a float64 ``sin`` or ``cos`` by a scalar libm call: four of them per right-hand
    side took 93% of the plant's time under vmap over episodes. This is fdlibm's algorithm (Cody-Waite
    reduction by pi/2 in three parts, the minimax kernels, the quadrant), written in array operations so
    that XLA vectorises it, and one reduction serves both. Other dtypes use ``jnp.sin``/``jnp.cos``
    (XLA's float32 ones are already vectorised)."""
    if x.dtype != jnp.float64:
        return jnp.sin(x), jnp.cos(x)
    n = jnp.floor(x * (2.0 / math.pi) + 0.5)  # the nearest multiple of pi/2 (floor vectorises, round did not)
    r = ((x - n * _PIO2_1) - n * _PIO2_2) - n * _PIO2_3
    z = r * r
    sin_r = r + (r * z) * (_S[0] + z * (_S[1] + z * (_S[2] + z * (_S[3] + z * (_S[4] + z * _S[5])))))
    hz = 0.5 * z
    w = 1.0 - hz
    cos_poly = _C[0] + z * (_C[1] + z * (_C[2] + z * (_C[3] + z * (_C[4] + z * _C[5]))))
    cos_r = w + (((1.0 - w) - hz) + (z * z) * cos_poly)
    q = n - 4.0 * jnp.floor(n * 0.25)  # the quadrant, 0..3, in floats (integer ops ran twice as slowly)
    odd = (q == 1.0) | (q == 3.0)
    sin_x = jnp.where(odd, cos_r, sin_r)
    cos_x = jnp.where(odd, sin_r, cos_r)
    sin_x = jnp.where(q >= 2.0, -sin_x, sin_x)
    cos_x = jnp.where((q == 1.0) | (q == 2.0), -cos_x, cos_x)
    return sin_x, cos_x


def derivative(k: DoublePendulumConstants, x: tuple[Array, ...], u: Array) -> tuple[Array, ...]:
    """d/dt (theta1, theta2, w1, w2) under the torques ``u`` (already clipped and masked), by Cramer's rule;
    cos and sin of theta1 - theta2 from those of the angles (one :func:`sincos` per angle).

    The state is a tuple of four arrays here, not one (4,) array: stacked, XLA fused each RK4 stage into
    the next and recomputed the polynomials per component (2.6 s against 0.7 s, see :func:`step`; 0.3 s
    with the present :func:`sincos`)."""
    th1, th2, w1, w2 = x
    s1, c1 = sincos(th1)
    s2, c2 = sincos(th2)
    c, s = c1 * c2 + s1 * s2, s1 * c2 - c1 * s2
    rel = w2 - w1
    r1 = -k.jx * s * w2 * w2 - k.mu1 * s1 - k.d1 * w1 + k.d2 * rel + u[0] - u[1]
    r2 = k.jx * s * w1 * w1 - k.mu2 * s2 - k.d2 * rel + u[1]
    jxc = k.jx * c
    det = k.ja * k.jb - jxc * jxc
    return w1, w2, (k.jb * r1 - jxc * r2) / det, (k.ja * r2 - jxc * r1) / det


def _axpy(x: tuple[Array, ...], a, y: tuple[Array, ...]) -> tuple[Array, ...]:
    return tuple(xi + a * yi for xi, yi in zip(x, y))


def rk4_substep(k: DoublePendulumConstants, x: tuple[Array, ...], u: Array) -> tuple[Array, ...]:
    """One classical RK4 step of length ``k.dt`` with ``u`` held (state as a tuple, see :func:`derivative`)."""
    h = k.dt
    k1 = derivative(k, x, u)
    k2 = derivative(k, _axpy(x, 0.5 * h, k1), u)
    k3 = derivative(k, _axpy(x, 0.5 * h, k2), u)
    k4 = derivative(k, _axpy(x, h, k3), u)
    return tuple(xi + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4))


def applied_torque(k: DoublePendulumConstants, u: Array, w: Array | None, actuated: tuple[bool, ...]) -> Array:
    """The torques the links feel: ``u`` clipped, plus the process noise, and 0.0 where there is no motor."""
    u = jnp.clip(u, k.u_min, k.u_max)
    if w is not None:
        u = u + k.w_std * w
    return jnp.where(np.asarray(actuated), u, jnp.zeros_like(u))


def step(k: DoublePendulumConstants, state: Array, u: Array, w: Array | None = None, *,
         substeps: int, actuated: tuple[bool, ...] = (True, True)) -> Array:
    """One agent step: ``substeps`` RK4 steps of ``dt`` with :func:`applied_torque` held.

    The substeps run in ``lax.fori_loop``. Measured on a CPU (2000 episodes under vmap, 200 agent steps
    of 10 substeps, the first version of :func:`sincos`): the loop ran in 0.7 s and compiled in 1.8 s;
    unrolled in Python it ran in 1.4 s and compiled in 8-9 s (XLA fuses across the unrolled substeps and
    recomputes). With XLA's libm sin and cos the loop ran in 1.6 s; with the present :func:`sincos`, 0.3 s."""
    torque = applied_torque(k, u, w, actuated)
    x = jax.lax.fori_loop(0, substeps, lambda _, x: rk4_substep(k, x, torque),
                          (state[0], state[1], state[2], state[3]))
    return jnp.stack(x)


def init(params: DoublePendulumParams) -> Array:
    return params.init_state


def observe(params: DoublePendulumParams, state: Array, noise: Array) -> Array:
    """y = (theta1, theta2) + sqrt(obs_noise_var) * noise, unwrapped."""
    return state[:2] + params.obs_noise_std * noise


def energy(k: DoublePendulumConstants, state: Array) -> Array:
    """Total energy (kinetic plus potential, zero potential at the pivot height)."""
    th1, th2, w1, w2 = state[..., 0], state[..., 1], state[..., 2], state[..., 3]
    c = jnp.cos(th1 - th2)
    return (0.5 * k.ja * w1 * w1 + k.jx * c * w1 * w2 + 0.5 * k.jb * w2 * w2
            - k.mu1 * jnp.cos(th1) - k.mu2 * jnp.cos(th2))


def make_params(cfg: DoublePendulumConfig, dtype) -> DoublePendulumParams:
    """DoublePendulumParams from the plant config, as host NumPy arrays (building runs nothing on a device)."""
    arr = lambda v: np.asarray(v, dtype=np.dtype(dtype))  # noqa: E731
    lo, hi = cfg.limits
    return DoublePendulumParams(
        mass=arr(cfg.mass),
        length=arr(cfg.length),
        friction=arr(cfg.friction),
        gravity=arr(cfg.gravity),
        dt=arr(cfg.dt),
        u_min=arr(lo),
        u_max=arr(hi),
        obs_noise_std=arr(math.sqrt(cfg.obs_noise_var)),
        process_noise_std=arr(math.sqrt(cfg.process_noise_var)),
        init_state=arr(tuple(cfg.init_position) + tuple(cfg.init_velocity)),
    )


def build(cfg: DoublePendulumConfig, dtype) -> plants.Plant:
    """The plant of ``cfg``: the substep count and the motor mask bound once."""
    substeps, actuated = cfg.substeps, cfg.actuated
    signals = cfg.signals()
    noisy = signals.disturbances > 0

    def step_fn(constants: DoublePendulumConstants, state: Array, u: Array, w: Array | None) -> Array:
        return step(constants, state, u, w if noisy else None, substeps=substeps, actuated=actuated)

    return plants.Plant(
        name=cfg.name,
        signals=signals,
        params=make_params(cfg, dtype),
        prepare=prepare,
        init=init,
        step=step_fn,
        observe=observe,
        static=cfg.static(),
    )


plants.register(NAME, DoublePendulumConfig, build)
plants.register(ACROBOT, AcrobotConfig, build)
plants.register(PENDUBOT, PendubotConfig, build)
