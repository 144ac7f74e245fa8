"""An independent double pendulum in plain NumPy/SciPy (written from the equations, not the engine).

Two uniform rods from the downward vertical, state (theta1, theta2, w1, w2), shoulder torque u1
(ground to link 1), elbow torque u2 (link 1 to link 2), friction d1 on w1 and d2 on w2 - w1:

    [Ja,   Jx c] [dw1]   [ -Jx s w2^2 - mu1 sin(theta1) - d1 w1 + d2 (w2 - w1) + u1 - u2 ]
    [Jx c, Jb  ] [dw2] = [  Jx s w1^2 - mu2 sin(theta2) - d2 (w2 - w1) + u2             ]

with c, s the cosine and sine of theta1 - theta2, Ja = (m1/3 + m2) l1^2, Jb = m2 l2^2 / 3,
Jx = m2 l1 l2 / 2, mu1 = (m1/2 + m2) g l1, mu2 = m2 g l2 / 2. Nothing here imports carx_jax.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.integrate import solve_ivp


class Rods(NamedTuple):
    ja: float
    jb: float
    jx: float
    mu1: float
    mu2: float
    d1: float
    d2: float


def rods(mass=(1.0, 1.0), length=(1.0, 1.0), friction=(0.1, 0.1), gravity=9.81) -> Rods:
    (m1, m2), (l1, l2), (d1, d2), g = mass, length, friction, gravity
    return Rods(ja=(m1 / 3 + m2) * l1**2, jb=m2 * l2**2 / 3, jx=m2 * l1 * l2 / 2,
                mu1=(m1 / 2 + m2) * g * l1, mu2=m2 * g * l2 / 2, d1=d1, d2=d2)


def rhs(p: Rods, s, u) -> np.ndarray:
    """ds/dt, by solving the 2 x 2 mass-matrix system with numpy.linalg.solve."""
    th1, th2, w1, w2 = s
    c, sn = np.cos(th1 - th2), np.sin(th1 - th2)
    m = np.array([[p.ja, p.jx * c], [p.jx * c, p.jb]])
    f = np.array([-p.jx * sn * w2**2 - p.mu1 * np.sin(th1) - p.d1 * w1 + p.d2 * (w2 - w1) + u[0] - u[1],
                  p.jx * sn * w1**2 - p.mu2 * np.sin(th2) - p.d2 * (w2 - w1) + u[1]])
    dw = np.linalg.solve(m, f)
    return np.array([w1, w2, dw[0], dw[1]])


def energy(p: Rods, s) -> float:
    th1, th2, w1, w2 = s
    return (0.5 * p.ja * w1**2 + p.jx * np.cos(th1 - th2) * w1 * w2 + 0.5 * p.jb * w2**2
            - p.mu1 * np.cos(th1) - p.mu2 * np.cos(th2))


def solve(p: Rods, s0, torques, step_seconds: float, rtol=1e-12, atol=1e-12) -> np.ndarray:
    """The state after each agent step (len(torques), 4) with torques[k] held over step k, by DOP853
    restarted at every step (the torque jumps there)."""
    s = np.asarray(s0, float)
    out = []
    for u in np.asarray(torques, float):
        sol = solve_ivp(lambda t, x, u=u: rhs(p, x, u), (0.0, step_seconds), s, method="DOP853",
                        rtol=rtol, atol=atol)
        s = sol.y[:, -1]
        out.append(s)
    return np.array(out)


def rk4(p: Rods, s0, torques, dt: float, substeps: int) -> np.ndarray:
    """The state after each agent step by classical RK4, ``substeps`` steps of ``dt`` per torque held."""
    s = np.asarray(s0, float)
    out = []
    for u in np.asarray(torques, float):
        for _ in range(substeps):
            k1 = rhs(p, s, u)
            k2 = rhs(p, s + dt / 2 * k1, u)
            k3 = rhs(p, s + dt / 2 * k2, u)
            k4 = rhs(p, s + dt * k3, u)
            s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(s)
    return np.array(out)


def applied(u, u_min, u_max, actuated) -> np.ndarray:
    """The torques the links feel: clipped to the limits, zero without a motor."""
    return np.where(np.asarray(actuated), np.clip(np.asarray(u, float), u_min, u_max), 0.0)
