"""The ``constant`` controller: a fixed control per input, whatever is read.

On the paper's plant, ``u = (0, 1)`` holds the goal positions (1, 2) exactly in
the steady state (K z = u), which makes it the open-loop answer a model-based
agent should at least match.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from carx_jax import checks, controllers

NAME = "constant"


@dataclasses.dataclass(frozen=True)
class ConstantConfig:
    """``u``: one control per plant input, or one value for all of them."""

    u: tuple[float, ...] = (0.0,)

    def __post_init__(self):
        checks.each("u", self.u, checks.finite)


def build(settings: ConstantConfig, ctx: controllers.Context) -> controllers.Controller:
    sig = ctx.signals
    u = tuple(settings.u) * sig.n_inputs if len(settings.u) == 1 else tuple(settings.u)
    where = f"{ctx.where}.u"
    if len(u) != sig.n_inputs:
        raise checks.ConfigError(where, list(settings.u), f"must have one entry per plant input ({sig.n_inputs}: "
                                 f"{', '.join(sig.inputs)}) or a single value")
    for j, (v, lo, hi) in enumerate(zip(u, sig.u_min, sig.u_max)):
        if not lo <= v <= hi:
            raise checks.ConfigError(f"{where}[{j}]", v, f"must lie within the limits of {sig.inputs[j]}, [{lo}, {hi}]")

    def init(params, y0):
        return ()

    def step(params, state, y, key=None):
        return state, params, controllers.NoInfo()

    params = np.asarray(u, dtype=np.dtype(ctx.dtype))
    return controllers.Controller(name=NAME, init=init, step=step, params=params, layout=(sig.n_inputs, ctx.dtype),
                                  info={})


# chunk_size: 7.2x the paper agent in chunks of 1 000, 8.1x at 5 000 (2026-12-18, docs/benchmark.md)
controllers.register(NAME, ConstantConfig, build, chunk_size=5000)
