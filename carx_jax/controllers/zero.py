"""The ``zero`` controller: u = 0 on every input, always (the plant left to itself)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from carx_jax import controllers

NAME = "zero"


@dataclasses.dataclass(frozen=True)
class ZeroConfig:
    """No settings."""


def build(settings: ZeroConfig, ctx: controllers.Context) -> controllers.Controller:
    n_inputs, dtype = ctx.signals.n_inputs, jnp.dtype(ctx.dtype)

    def init(params, y0):
        return ()

    def step(params, state, y, key=None):
        return state, jnp.zeros((n_inputs,), dtype), controllers.NoInfo()

    return controllers.Controller(name=NAME, init=init, step=step, params=(), layout=(n_inputs, ctx.dtype), info={})


# chunk_size: 6.8x the paper agent in chunks of 1 000, 7.4-7.5x at 2 000 and 5 000 (2026-12-18, docs/benchmark.md)
controllers.register(NAME, ZeroConfig, build, chunk_size=5000)
