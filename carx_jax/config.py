"""Experiment configuration as frozen dataclasses of plain values: the one source of the defaults.

``ExperimentConfig()`` is the paper's experiment without touching Hydra;
:func:`carx_jax.compose.load_config` composes the same defaults (registered with
Hydra's ConfigStore from these dataclasses) with presets and overrides, exactly
as the CLI does. The plant section is the config dataclass of the plant named by
``plant.name`` (each plant module holds its own); the ``agent`` section holds
the ARX-EFE agents' settings and the task's goal prior, which scores every
condition.

Every value is checked when a dataclass is built (also through
``dataclasses.replace``), and :func:`check` checks what needs the plant and the
controllers together (lengths per output, per input...): a bad value raises
:class:`ConfigError` naming the field, the value and what is allowed, before
anything is compiled.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from carx_jax import checks, conditions, controllers, plants
from carx_jax.checks import UINT32_MAX, ConfigError
from carx_jax.conditions import ConditionConfig
from carx_jax.controllers.arx_efe import AgentConfig, EFETerms
from carx_jax.controllers.lqg import LQGConfig
from carx_jax.controllers.mpc import MPCConfig
from carx_jax.plants.msd import MSDConfig

PlantConfig = MSDConfig  # the default plant's section (kept under its old name)
DTYPES = ("float64", "float32")
FIGURE_FORMATS = ("png", "pdf", "svg")
PROGRESS = ("auto", "bar", "log", "off")


@dataclass(frozen=True)
class MCConfig:
    """How the episodes are run: chunks, memory, progress, sweeps, devices."""

    chunk_size: int | str = "auto"
    keep_trajectories: int = 16
    progress: str = "auto"
    log_every_s: float = 10.0
    vectorize_sweep: bool = False
    shard: bool = True
    compile_cache: str = "auto"

    def __post_init__(self):
        if isinstance(self.chunk_size, str):
            if self.chunk_size != "auto":
                raise ConfigError("mc.chunk_size", self.chunk_size, "must be auto or an integer >= 1")
        else:
            checks.int_at_least("mc.chunk_size", self.chunk_size, 1)
        if not self.compile_cache.strip():
            raise ConfigError("mc.compile_cache", self.compile_cache, "must be auto, off, or a folder path")
        checks.int_at_least("mc.keep_trajectories", self.keep_trajectories, 0)
        checks.choice("mc.progress", self.progress, PROGRESS)
        checks.positive("mc.log_every_s", self.log_every_s)


@dataclass(frozen=True)
class StatsConfig:
    """Statistics settings; ``reference`` (default: the first condition) is paired against every other."""

    settle_tol: float = 0.1
    reference: str | None = None

    def __post_init__(self):
        checks.positive("stats.settle_tol", self.settle_tol)


@dataclass(frozen=True)
class OutputConfig:
    """What the CLI writes besides ``summary.json``."""

    figures: bool = True
    figure_episode: int = 0
    figure_format: str = "png"
    trajectories: bool = True
    episode_stats: bool = True

    def __post_init__(self):
        checks.int_at_least("output.figure_episode", self.figure_episode, 0)
        checks.choice("output.figure_format", self.figure_format, FIGURE_FORMATS)


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment: the plant, its conditions (named controller presets), horizon and Monte Carlo size.

    ``conditions`` takes preset names (``configs/condition/<name>.yaml``), paths of such
    files, or :class:`ConditionConfig` objects; they are resolved when the config is built.
    """

    seed: int = 0
    episodes: int = 10000
    steps: int = 90
    dtype: str = "float64"
    conditions: tuple[Any, ...] = ("coupled", "uncoupled")
    plant: Any = field(default_factory=MSDConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    lqg: LQGConfig = field(default_factory=LQGConfig)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    mc: MCConfig = field(default_factory=MCConfig)
    stats: StatsConfig = field(default_factory=StatsConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    def __post_init__(self):
        checks.int_between("seed", self.seed, 0, UINT32_MAX)
        # episode ids 0 .. episodes-1 must fit in uint32
        checks.int_between("episodes", self.episodes, 1, UINT32_MAX + 1)
        checks.int_at_least("steps", self.steps, 1)
        checks.choice("dtype", self.dtype, DTYPES)
        object.__setattr__(self, "conditions", conditions.resolve_all(self.conditions))
        names = [c.name for c in self.conditions]
        ref = self.stats.reference
        if ref is not None and ref not in names:
            raise ConfigError("stats.reference", ref, f"must be one of the conditions: {', '.join(names)}")
        n = self.n_agents
        for key in ("goal_mean", "goal_var"):
            checks.length(f"agent.{key}", getattr(self.agent, key), n, f"agent ({n}, one per plant output)")
        if self.output.figures and self.output.figure_episode >= min(self.episodes, self.mc.keep_trajectories):
            raise ConfigError(
                "output.figure_episode",
                self.output.figure_episode,
                f"must be < episodes ({self.episodes}) and < mc.keep_trajectories ({self.mc.keep_trajectories}),"
                " or set output.figures=false",
            )

    @property
    def signals(self) -> plants.Signals:
        return self.plant.signals()

    @property
    def n_agents(self) -> int:
        """One agent per plant output."""
        return self.signals.n_outputs

    @property
    def condition_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.conditions)

    @property
    def chunk_episodes(self) -> int:
        """Episodes per chunk: ``mc.chunk_size``, or with ``auto`` the smallest chunk size the conditions'
        controllers declare (:func:`carx_jax.controllers.chunk_size`). A run of fewer episodes runs
        them in one chunk."""
        size = self.mc.chunk_size
        if size == "auto":
            size = min(controllers.chunk_size(c.controller, self.settings(c)) for c in self.conditions)
        return size

    @property
    def reference(self) -> str:
        return self.stats.reference if self.stats.reference is not None else self.conditions[0].name

    def condition(self, name: str | ConditionConfig) -> ConditionConfig:
        """The condition of that name (a ConditionConfig is taken by its name)."""
        name = name.name if isinstance(name, ConditionConfig) else name
        for c in self.conditions:
            if c.name == name:
                return c
        raise ConfigError("condition", name, f"must be one of {', '.join(self.condition_names)}")

    def settings(self, name: str | ConditionConfig) -> Any:
        """The effective settings of a condition's controller: its base section plus the preset's values."""
        return conditions.settings_of(self.condition(name), self._section)

    def _section(self, section: str) -> Any:
        return getattr(self, section)

    def context(self, name: str | None = None) -> controllers.Context:
        return controllers.Context(signals=self.signals, goal_mean=tuple(self.agent.goal_mean),
                                   goal_var=tuple(self.agent.goal_var), steps=self.steps, dtype=self.dtype,
                                   where="condition" if name is None else f"condition {name}", plant=self.plant)

    def with_condition(self, name: str | ConditionConfig) -> ExperimentConfig:
        """This config with only the named condition and, for a controller with a base section (``agent``
        for ARX-EFE, ``lqg``), that section set to the condition's settings."""
        cond = self.condition(name)
        section = controllers.entry(cond.controller).section
        own = {section: self.settings(name)} if section in {f.name for f in dataclasses.fields(self)} else {}
        stats = dataclasses.replace(self.stats, reference=None)
        return dataclasses.replace(self, conditions=(cond,), stats=stats, **own)


def check(cfg: ExperimentConfig) -> ExperimentConfig:
    """Everything :class:`ExperimentConfig` cannot check alone: every condition's controller is
    built for this plant (host-side, nothing compiled), so settings that do not fit the plant's
    inputs and outputs fail here. Returns ``cfg``."""
    for c in cfg.conditions:
        controllers.build(c.controller, cfg.settings(c.name), cfg.context(c.name))
    return cfg


# --------------------------------------------------------------------------- from plain data


def _convert(name: str, tp: Any, value: Any) -> Any:
    """Convert ``value`` to the annotated type ``tp`` or raise ConfigError."""
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, prefix=name)
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        reasons = []
        for arg in args:  # the first type the value converts to (int before str: 5000 stays a number)
            try:
                return _convert(name, arg, value)
            except ConfigError as err:
                reasons.append(err.allowed.removeprefix("must be "))
        raise ConfigError(name, value, "must be " + " or ".join(reasons))
    if origin is tuple:
        (item_tp, _) = typing.get_args(tp)
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
            raise ConfigError(name, value, f"must be a list of {getattr(item_tp, '__name__', 'values')}")
        return tuple(_convert(f"{name}[{i}]", item_tp, v) for i, v in enumerate(value))
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(name, value, "must be true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(name, value, "must be an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(name, value, "must be a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(name, value, "must be a string")
        return value
    raise TypeError(f"unsupported config type {tp!r} for {name}")  # pragma: no cover


def from_dict(cls: type, data: Mapping[str, Any] | None, prefix: str = "") -> Any:
    """Build a config dataclass from nested plain data, rejecting unknown keys.

    Args:
      cls: the dataclass type (e.g. :class:`ExperimentConfig`).
      data: nested mapping of plain values (YAML/OmegaConf containers converted).
      prefix: dotted name of this section, used in error messages.
    """
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(prefix or "config", data, "must be a mapping of keys to values")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    dotted = (lambda k: f"{prefix}.{k}") if prefix else (lambda k: k)
    unknown = sorted(set(data) - set(names))
    if unknown:
        where = f" in {prefix}" if prefix else ""
        raise ConfigError(
            dotted(unknown[0]), data[unknown[0]], f"unknown key; allowed keys{where}: {', '.join(names)}"
        )
    kwargs = {}
    for k, v in data.items():
        if cls is ExperimentConfig and k == "plant":
            kwargs[k] = _plant_from_dict(v)
        elif cls is ExperimentConfig and k == "conditions":
            kwargs[k] = conditions.from_data(v)
        else:
            kwargs[k] = _convert(dotted(k), hints[k], v)
    return cls(**kwargs)


def _plant_from_dict(data: Any) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError("plant", data, "must be a mapping of keys to values")
    name = data.get("name", MSDConfig.name)
    if name not in plants.names():
        raise ConfigError("plant.name", name, f"must be one of {', '.join(plants.names())}")
    return from_dict(plants.entry(name).config, data, prefix="plant")


def to_dict(cfg: Any) -> dict[str, Any]:
    """Nested plain-data (JSON-ready) form of a config dataclass."""
    out = dataclasses.asdict(cfg)

    def lists(x):
        if isinstance(x, dict):
            return {k: lists(v) for k, v in x.items()}
        if isinstance(x, (tuple, list)):
            return [lists(v) for v in x]
        return x

    return lists(out)


__all__ = [
    "AgentConfig",
    "ConditionConfig",
    "ConfigError",
    "EFETerms",
    "ExperimentConfig",
    "LQGConfig",
    "MCConfig",
    "MPCConfig",
    "OutputConfig",
    "PlantConfig",
    "StatsConfig",
    "check",
    "from_dict",
    "to_dict",
]
