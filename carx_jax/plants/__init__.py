"""Plants: one self-contained module each, found by name in a registry.

A plant module holds its config dataclass (schema, defaults and checks, and the
methods ``signals()`` and ``static()``, which need no arrays; a linear plant also
has ``linear_model()``, its exact map over an agent step for known-model
controllers, :class:`LinearModel`), its
traced params, its dynamics and its signals, and registers itself with
:func:`register`. Nothing outside the module names its fields. The contract
(:class:`Plant`, built by the module's factory from its config):

* ``params``: a pytree of arrays, the numbers a sweep may vary (traced);
* ``prepare(params) -> constants``: work hoisted out of the time loop (the
  mass-spring-damper's one affine map per agent step);
* ``init(params) -> state`` and ``step(constants, state, u, w) -> state``: one
  agent step with the controls ``u`` (inputs,) held, and ``w`` (disturbances,)
  standard-normal process noise, or None when the plant has none;
* ``observe(params, state, noise) -> y``: the outputs plus observation noise
  (``noise`` standard normal, outputs,); with zeros it gives the true outputs;
* ``signals``: the names of the outputs and inputs, which input each output's
  agent drives (or None: a passive agent, an output with no motor), the input
  limits and the seconds per agent step.

The integrator and every other static choice is made once, in the factory.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple


@dataclasses.dataclass(frozen=True)
class Signals:
    """A plant's outputs and inputs, known from its config alone (no arrays)."""

    outputs: tuple[str, ...]
    inputs: tuple[str, ...]
    drives: tuple[int | None, ...]  # per output: the input its agent acts on, or None
    u_min: tuple[float, ...]  # per input
    u_max: tuple[float, ...]
    step_seconds: float
    disturbances: int = 0  # length of w, the process noise of one agent step (0: none)

    def __post_init__(self):
        n, m = len(self.outputs), len(self.inputs)
        if len(self.drives) != n:
            raise ValueError(f"drives must have one entry per output ({n}), got {self.drives!r}")
        if len(self.u_min) != m or len(self.u_max) != m:
            raise ValueError(f"u_min and u_max must have one entry per input ({m})")
        for i, d in enumerate(self.drives):
            if d is not None and not 0 <= d < m:
                raise ValueError(f"drives[{i}] = {d!r}: must be an input index below {m}, or None")

    @property
    def n_outputs(self) -> int:
        return len(self.outputs)

    @property
    def n_inputs(self) -> int:
        return len(self.inputs)


class LinearModel(NamedTuple):
    """A linear plant's exact map over one agent step, for known-model controllers (host NumPy, float64).

    x' = phi x + gamma clip(u) + w_gamma w,  y = c x + sqrt(obs_noise_var) v,  x_0 = x0,
    with w and v standard normal; ``w_gamma`` is (states, 0) for a plant without process noise.
    """

    phi: object  # (states, states)
    gamma: object  # (states, inputs)
    c: object  # (outputs, states)
    x0: object  # (states,)
    w_gamma: object  # (states, disturbances)
    obs_noise_var: float


class Plant(NamedTuple):
    """A plant with its static settings bound (see the module docstring)."""

    name: str
    signals: Signals
    params: Any
    prepare: Callable[[Any], Any]
    init: Callable[[Any], Any]
    step: Callable[[Any, Any, Any, Any], Any]
    observe: Callable[[Any, Any, Any], Any]
    static: Any  # hashable: everything that decides the compiled code


class Entry(NamedTuple):
    config: type  # the config dataclass; its ``name`` field's default is the registry name
    build: Callable[[Any, Any], Plant]  # (config, dtype) -> Plant
    preset: str  # the option of the Hydra group ``plant`` holding its defaults (``plant=<preset>``)


REGISTRY: dict[str, Entry] = {}
#: Modules that register the plants shipped with carx-jax (imported on first use).
BUILTIN = ("carx_jax.plants.msd", "carx_jax.plants.double_pendulum")


def register(name: str, config: type, build: Callable[[Any, Any], Plant], preset: str | None = None) -> None:
    """Make a plant available as ``plant=<preset>`` (default: its name) on the command line, with the
    defaults of its config dataclass; call it at the end of the plant's module."""
    REGISTRY[name] = Entry(config, build, preset or name)


def _load_builtins() -> None:
    from carx_jax.plugins import load_modules

    load_modules(BUILTIN)


def names() -> tuple[str, ...]:
    _load_builtins()
    return tuple(REGISTRY)


def entry(name: str) -> Entry:
    """The registry entry of ``name``; ValueError naming the known plants otherwise."""
    _load_builtins()
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"plant.name = {name!r}: must be one of {', '.join(REGISTRY)}") from None


def build(cfg, dtype) -> Plant:
    """The plant of a plant config (``cfg.name`` picks the module), params in ``dtype``."""
    return entry(cfg.name).build(cfg, dtype)


__all__ = ["BUILTIN", "Entry", "LinearModel", "Plant", "REGISTRY", "Signals", "build", "entry", "names", "register"]
