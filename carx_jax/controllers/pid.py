"""The ``pid`` controller: one discrete PID per output on the position error, a model-free baseline.

Agent i reads output i and drives input ``drives[i]`` (an output without a motor gets no PID, and an
input no output drives gets 0). With e_k = m*_i - y_k (the
task's goal mean), dt the seconds of one agent step and the integral I_0 = 0,
one step is

    D_k = -(y_k - y_{k-1}) / dt            (derivative on the measurement; D_1 = 0)
    I'  = I_{k-1} + e_k dt                 (the integral if it integrates this step)
    v   = kp e_k + ki I' + kd D_k          (the unclipped output)
    I_k = I_{k-1}  if (v > u_max and e_k > 0) or (v < u_min and e_k < 0),  else I'
    u_k = clip(kp e_k + ki I_k + kd D_k, u_min, u_max)

The derivative acts on the measurement, not on the error, so a goal step gives
no derivative kick (the goal is constant here, so the two differ only at the
first step, which has no derivative). Anti-windup is by clamping (conditional
integration): the integrator holds while integrating would push an output that
is already past a limit further in the error's direction, and integrates again
as soon as the error turns or the output comes back inside. The gains are
non-negative, so "the direction of the error" is the direction the integral
pushes. There is no feed-forward term: with integral action the steady-state
control (which needs the plant) is found by the loop itself.

A PID has no predictive distribution, so it reports no surprise. Its ``info``
per step and output: the error e_k and the integral I_k after the step.
Tuned gains for the paper's plant are in ``configs/condition/pid.yaml``
(``python -m carx_jax.tune_pid``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import checks, controllers
from carx_jax.types import Array

NAME = "pid"
GAINS = ("kp", "ki", "kd")


@dataclasses.dataclass(frozen=True)
class PIDConfig:
    """Gains per output (or one value for all outputs), each >= 0: ``kp`` in input units per output
    unit, ``ki`` per output unit and second, ``kd`` per output unit per second."""

    kp: tuple[float, ...] = (1.0,)
    ki: tuple[float, ...] = (0.0,)
    kd: tuple[float, ...] = (0.0,)

    def __post_init__(self):
        for name in GAINS:
            checks.each(name, getattr(self, name), checks.nonneg)


class Params(NamedTuple):
    """Per output (agents,): the gains, the goal and the driven input's limits; ``dt`` ()."""

    kp: Array
    ki: Array
    kd: Array
    goal: Array
    lo: Array
    hi: Array
    dt: Array


class State(NamedTuple):
    integral: Array  # (agents,) I_{k-1}
    y_prev: Array  # (agents,) y_{k-1}; y_0 := y_1, so the first step has no derivative


class Info(NamedTuple):
    error: Array  # (agents,) e_k = m* - y_k
    integral: Array  # (agents,) I_k, after this step's (possibly held) integration


def per_output(name: str, values, n: int, where: str) -> tuple[float, ...]:
    """``values`` (one per output, or a single value for all) as one per output; ConfigError otherwise."""
    values = tuple(values)
    if len(values) == 1:
        return values * n
    if len(values) != n:
        raise checks.ConfigError(f"{where}.{name}", list(values),
                                 f"must have one entry per plant output ({n}) or a single value")
    return values


def _drives(ctx: controllers.Context) -> tuple[np.ndarray, np.ndarray]:
    """(outputs with a motor, the inputs they drive); an output without one gets no PID."""
    sig = ctx.signals
    acting = [i for i, d in enumerate(sig.drives) if d is not None]
    if not acting:
        raise checks.ConfigError(ctx.where, NAME, "the plant's outputs have no motor at all: nothing to control")
    driven = [sig.drives[i] for i in acting]
    if len(set(driven)) != len(driven):
        raise checks.ConfigError(ctx.where, NAME, f"needs a different input for every output (drives: "
                                 f"{list(sig.drives)})")
    return np.asarray(acting, dtype=np.int64), np.asarray(driven, dtype=np.int64)


def _per_output(n: int, acting: np.ndarray, values: np.ndarray, dtype) -> np.ndarray:
    out = np.zeros(n, dtype)
    out[acting] = values
    return out


def build(settings: PIDConfig, ctx: controllers.Context) -> controllers.Controller:
    """The PIDs of ``settings`` for the plant and goal of ``ctx`` (host NumPy params: nothing runs)."""
    sig = ctx.signals
    n = sig.n_outputs
    acting, drives = _drives(ctx)
    gains = {g: per_output(g, getattr(settings, g), n, ctx.where) for g in GAINS}
    dtype = np.dtype(ctx.dtype)
    params = Params(
        **{g: np.asarray(v, dtype) for g, v in gains.items()},
        goal=np.asarray(ctx.goal_mean, dtype),
        lo=_per_output(n, acting, np.asarray(sig.u_min, dtype)[drives], dtype),
        hi=_per_output(n, acting, np.asarray(sig.u_max, dtype)[drives], dtype),
        dt=np.asarray(sig.step_seconds, dtype),
    )
    n_inputs = sig.n_inputs
    passive = len(acting) < n  # outputs without a motor: their PID runs and is dropped

    def init(params: Params, y0: Array) -> State:
        return State(integral=jnp.zeros_like(y0), y_prev=y0)

    def step(params: Params, state: State, y: Array, key=None) -> tuple[State, Array, Info]:
        error = params.goal - y
        rest = params.kp * error - params.kd * (y - state.y_prev) / params.dt  # P + D
        integrated = state.integral + error * params.dt
        v = rest + params.ki * integrated
        hold = ((v > params.hi) & (error > 0)) | ((v < params.lo) & (error < 0))
        integral = jnp.where(hold, state.integral, integrated)
        per_agent = jnp.clip(rest + params.ki * integral, params.lo, params.hi)
        u = jnp.zeros((n_inputs,), per_agent.dtype).at[drives].set(per_agent[acting] if passive else per_agent)
        return State(integral=integral, y_prev=y), u, Info(error=error, integral=integral)

    field = jax.ShapeDtypeStruct((n,), jnp.dtype(dtype))
    return controllers.Controller(name=NAME, init=init, step=step, params=params,
                                  layout=(tuple(sig.drives), n_inputs, ctx.dtype),
                                  info={f: field for f in Info._fields})


# chunk_size: 7.5x the paper agent in chunks of 1 000, 7.9x at 2 000 and 5 000 (2026-12-18, docs/benchmark.md)
controllers.register(NAME, PIDConfig, build, chunk_size=5000)
