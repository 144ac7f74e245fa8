"""Controllers: one module each, found by name in a registry.

A controller acts for the whole group of agents of a plant (all outputs at once)
and is built once, by its module's factory, from its settings and the
:class:`Context` of the run. It is a pair of pure functions, in the style of
optax's ``init``/``update`` and blackjax's ``init``/``step``:

* ``init(params, y0) -> state``: the state before the first step, given the first
  reading ``y0`` (outputs,);
* ``step(params, state, y, key) -> (state, u, info)``: read ``y`` (outputs,),
  return the next state, the controls ``u`` (inputs,) to hold until the next
  reading, and ``info``, a NamedTuple of the controller's own per-step diagnostics
  (each field an array per output, or any fixed shape), recorded by the engine.
  ``key`` is a fresh PRNG key per step and episode when ``uses_key`` is set, else None.

``params`` is a pytree of arrays: the numbers a sweep may vary. Everything that
decides the code (shapes, branches) is bound by the factory, and ``layout`` names
it: conditions whose controllers have the same name and layout run in one
compiled program, side by side, with their params stacked (the coupled and the
uncoupled ARX-EFE agents share one). ``summary_fields`` are the ``info`` fields
averaged per episode (``mean_<field>``) and per step (with 95% bands). A
factory may declare ``info``'s field shapes (saves tracing ``step`` once to learn
them; a test checks the declaration against the trace), and XLA compile options
for its program on a CPU (``compile_options``: how XLA generates the code, which
can move results at round-off, never what is computed).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

from carx_jax.plants import Signals


class Controller(NamedTuple):
    name: str
    init: Callable[[Any, Any], Any]
    step: Callable[[Any, Any, Any, Any], tuple[Any, Any, Any]]
    params: Any
    layout: Any  # hashable
    summary_fields: tuple[str, ...] = ()
    uses_key: bool = False
    info: dict | None = None  # optional: the info fields' shapes of one step (jax.ShapeDtypeStruct), else traced
    # XLA compile options of the time-scan program on a CPU, as (name, value) pairs: code generation only,
    # measured faster for this controller (ignored on other platforms, and dropped with a warning where
    # the installed XLA does not know one)
    compile_options: tuple[tuple[str, Any], ...] = ()


@dataclasses.dataclass(frozen=True)
class Context:
    """What a factory may use besides its own settings: the plant's signals, the goal, the run, and
    (for known-model controllers) the plant's config, whose ``linear_model()`` a linear plant has."""

    signals: Signals
    goal_mean: tuple[float, ...]
    goal_var: tuple[float, ...]
    steps: int
    dtype: str
    where: str = "condition"  # the config path of the settings, for error messages
    plant: Any = None  # the plant's config section

    def linear_model(self):
        """The plant's exact linear map over one agent step (:class:`carx_jax.plants.LinearModel`);
        ConfigError when the plant has none (a known-model controller needs a linear plant)."""
        from carx_jax.checks import ConfigError

        model = getattr(self.plant, "linear_model", None)
        if model is None:
            raise ConfigError(self.where, getattr(self.plant, "name", None),
                              "needs a linear plant (one with linear_model()): this controller is given the "
                              "plant's exact map")
        return model()


class Entry(NamedTuple):
    settings: type  # frozen dataclass of the controller's settings (schema, defaults, checks)
    factory: Callable[[Any, Context], Controller]
    section: str | None  # a top-level config section holding the base settings (``agent`` for arx_efe)
    chunk_size: int | Callable[[Any], int] | None = None  # episodes per chunk it runs fastest in (``mc.chunk_size: auto``)


#: Episodes per chunk under ``mc.chunk_size: auto`` for a controller that declares none (the paper
#: agent's best on a 2-core CPU: docs/benchmark.md).
DEFAULT_CHUNK = 1000


REGISTRY: dict[str, Entry] = {}
#: Modules that register the controllers shipped with carx-jax (imported on first use).
BUILTIN = ("carx_jax.controllers.arx_efe", "carx_jax.controllers.zero", "carx_jax.controllers.constant",
           "carx_jax.controllers.pid", "carx_jax.controllers.lqg", "carx_jax.controllers.mpc")


def register(name: str, settings: type, factory: Callable[[Any, Context], Controller],
             section: str | None = None, chunk_size: int | Callable[[Any], int] | None = None) -> None:
    """Make a controller available to condition presets as ``controller: <name>``.

    ``chunk_size``: the episodes per chunk this controller runs fastest in, which a run takes
    when ``mc.chunk_size`` is ``auto`` (the smallest over its conditions); None for
    :data:`DEFAULT_CHUNK`; or a function of the condition's settings that returns it (when the
    settings change what a step costs, as planning does for ``arx_efe``). A controller whose
    step is cheap runs faster in bigger chunks (the fixed cost of each kernel of the time loop
    is shared by more episodes); an expensive one gains nothing and needs more memory. The
    chunk size never changes a result.
    """
    if not (chunk_size is None or callable(chunk_size) or _valid_size(chunk_size)):
        raise ValueError(f"register({name!r}): chunk_size must be an integer >= 1, a function of the settings "
                         f"or None, not {chunk_size!r}")
    REGISTRY[name] = Entry(settings, factory, section, chunk_size)


def _valid_size(size) -> bool:
    return isinstance(size, int) and not isinstance(size, bool) and size >= 1


def _load_builtins() -> None:
    from carx_jax.plugins import load_modules

    load_modules(BUILTIN)


def names() -> tuple[str, ...]:
    """The registered controllers: the shipped ones in ``BUILTIN``'s order, then the others as registered
    (whatever module happened to be imported first, e.g. ``config`` importing ``lqg`` for its section)."""
    _load_builtins()

    def rank(name: str) -> int:
        module = getattr(REGISTRY[name].factory, "__module__", None)
        return BUILTIN.index(module) if module in BUILTIN else len(BUILTIN)

    return tuple(sorted(REGISTRY, key=rank))


def entry(name: str, where: str = "controller") -> Entry:
    """The registry entry of ``name``; ConfigError naming the known controllers otherwise."""
    from carx_jax.checks import ConfigError

    _load_builtins()
    if name not in REGISTRY:
        raise ConfigError(where, name, f"must be one of {', '.join(names())}")
    return REGISTRY[name]


def chunk_size(name: str, settings: Any = None) -> int:
    """The episodes per chunk controller ``name`` runs in under ``mc.chunk_size: auto``, with
    ``settings`` (default: its settings' defaults) where it declares a function of them."""
    found = entry(name)
    declared = found.chunk_size
    if callable(declared):
        size = declared(found.settings() if settings is None else settings)
        if not _valid_size(size):
            raise ValueError(f"controller {name!r}: its chunk_size function returned {size!r}, not an integer >= 1")
        return size
    return declared or DEFAULT_CHUNK


def build(name: str, settings: Any, context: Context) -> Controller:
    return entry(name).factory(settings, context)


class NoInfo(NamedTuple):
    """The ``info`` of a controller with no diagnostics of its own."""


__all__ = ["BUILTIN", "Context", "Controller", "DEFAULT_CHUNK", "Entry", "NoInfo", "REGISTRY", "build", "chunk_size",
           "entry", "names", "register"]
