"""Plants by name. A plant is ``init(params) -> state``, ``discretize(params) ->
step_params`` (work hoisted out of the time loop), ``step(step_params, state, u)
-> state`` and ``observe(params, state, noise) -> y``, plus ``make_params(cfg,
dtype)`` turning its config section into traced constants."""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

from carx_jax.plants import msd


class Plant(NamedTuple):
    name: str
    make_params: Callable[[Any, Any], Any]
    init: Callable[[Any], Any]
    discretize: Callable[[Any], Any]
    step: Callable[[Any, Any, Any], Any]
    observe: Callable[[Any, Any, Any], Any]


def _msd_chain(cfg) -> Plant:
    return Plant(
        name="msd_chain",
        make_params=msd.make_params,
        init=msd.init,
        discretize=functools.partial(msd.discretize, integrator=cfg.integrator, substeps=cfg.substeps),
        step=msd.step,
        observe=msd.observe,
    )


REGISTRY: dict[str, Callable[[Any], Plant]] = {"msd_chain": _msd_chain}


def get_plant(cfg) -> Plant:
    """The plant named by ``cfg.name`` with its static settings bound."""
    try:
        factory = REGISTRY[cfg.name]
    except KeyError:
        raise ValueError(f"plant.name = {cfg.name!r}: must be one of {', '.join(REGISTRY)}") from None
    return factory(cfg)


__all__ = ["Plant", "REGISTRY", "get_plant", "msd"]
