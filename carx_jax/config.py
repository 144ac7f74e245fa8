"""Experiment configuration as frozen dataclasses of plain values.

The YAML files under ``configs/`` (shipped as ``carx_jax.configs``) and these
dataclasses hold the same defaults: ``ExperimentConfig()`` is the paper's
experiment without touching Hydra, and :func:`load_config` composes the YAML
through Hydra's compose API exactly as the CLI does.

Every value is checked when a dataclass is built (also through
``dataclasses.replace``); a bad value raises :class:`ConfigError` naming the
field, the value and what is allowed, before anything is compiled.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

INTEGRATORS = ("verlet", "exact", "legacy")
EFE_FORMS = ("paper", "legacy")
GRID_SEARCHES = ("full", "stationary")
PLANTS = ("msd_chain",)
DTYPES = ("float64", "float32")
CONDITIONS = ("coupled", "uncoupled")
FIGURE_FORMATS = ("png", "pdf", "svg")


class ConfigError(ValueError):
    """A configuration value is invalid. The message names field, value and what is allowed."""

    def __init__(self, field_name: str, value: Any, allowed: str):
        self.field = field_name
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field_name} = {value!r}: {allowed}")


# --------------------------------------------------------------------------- checks


def _finite(name: str, v: float) -> None:
    if not math.isfinite(v):
        raise ConfigError(name, v, "must be a finite number")


def _positive(name: str, v: float) -> None:
    _finite(name, v)
    if not v > 0:
        raise ConfigError(name, v, "must be > 0")


def _nonneg(name: str, v: float) -> None:
    _finite(name, v)
    if not v >= 0:
        raise ConfigError(name, v, "must be >= 0")


def _int_at_least(name: str, v: int, lo: int) -> None:
    if v < lo:
        raise ConfigError(name, v, f"must be an integer >= {lo}")


def _int_between(name: str, v: int, lo: int, hi: int) -> None:
    if not lo <= v <= hi:
        raise ConfigError(name, v, f"must be an integer >= {lo} and <= {hi}")


#: Seeds and episode ids are uint32 on the device (``fold_in(key(seed), id)``).
UINT32_MAX = 2**32 - 1


def _choice(name: str, v: str, allowed: Sequence[str]) -> None:
    if v not in allowed:
        raise ConfigError(name, v, f"must be one of {', '.join(allowed)}")


def _each(name: str, values: Sequence[float], check) -> None:
    if len(values) == 0:
        raise ConfigError(name, list(values), "must be a non-empty list")
    for i, v in enumerate(values):
        check(f"{name}[{i}]", v)


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class PlantConfig:
    """The plant: a chain of masses, springs and dampers (paper eq. of motion).

    Mass i hangs from mass i-1 (mass 0 is the wall) through spring ``stiffness[i]``
    and damper ``damping[i]``; agent i pushes mass i and reads its position.
    """

    name: str = "msd_chain"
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

    def __post_init__(self):
        _choice("plant.name", self.name, PLANTS)
        _choice("plant.integrator", self.integrator, INTEGRATORS)
        _each("plant.mass", self.mass, _positive)
        n = len(self.mass)
        for key in ("damping", "stiffness", "init_position", "init_velocity"):
            values = getattr(self, key)
            if len(values) != n:
                raise ConfigError(
                    f"plant.{key}", list(values), f"must have one entry per mass ({n}, like plant.mass)"
                )
        _each("plant.damping", self.damping, _finite)
        _each("plant.stiffness", self.stiffness, _finite)
        _each("plant.init_position", self.init_position, _finite)
        _each("plant.init_velocity", self.init_velocity, _finite)
        _positive("plant.dt", self.dt)
        _int_at_least("plant.substeps", self.substeps, 1)
        _finite("plant.u_min", self.u_min)
        _finite("plant.u_max", self.u_max)
        if not self.u_min < self.u_max:
            raise ConfigError("plant.u_min", self.u_min, f"must be < plant.u_max ({self.u_max})")
        _nonneg("plant.obs_noise_var", self.obs_noise_var)

    @property
    def n_masses(self) -> int:
        return len(self.mass)

    @property
    def step_seconds(self) -> float:
        """Simulated time of one agent step (dt * substeps)."""
        return self.dt * self.substeps


@dataclass(frozen=True)
class EFETerms:
    """Which terms of the expected free energy (paper's final EFE equation) are on."""

    goal: bool = True
    variance: bool = True
    info_gain: bool = True
    control_prior: bool = True

    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self) if getattr(self, f.name))


@dataclass(frozen=True)
class AgentConfig:
    """ARX-EFE agents (one per mass); ``coupled=True`` is CARX-EFE."""

    coupled: bool = True
    efe_form: str = "paper"
    memory_y: int = 2
    memory_u: int = 2
    memory_other_y: int = 2
    alpha0: float = 2.0
    beta0: float = 3.0
    lambda0: float = 1.0
    eta: float = 1e-3
    goal_mean: tuple[float, ...] = (1.0, 2.0)
    goal_var: tuple[float, ...] = (1.0, 1.0)
    n_grid: int = 999
    grid_search: str = "stationary"
    efe_terms: EFETerms = field(default_factory=EFETerms)

    def __post_init__(self):
        _choice("agent.efe_form", self.efe_form, EFE_FORMS)
        _int_at_least("agent.memory_y", self.memory_y, 0)
        # The current control must be a regressor, or the EFE could not depend on it.
        _int_at_least("agent.memory_u", self.memory_u, 1)
        _int_at_least("agent.memory_other_y", self.memory_other_y, 0)
        _positive("agent.alpha0", self.alpha0)
        if not self.alpha0 > 1:
            # beta/(alpha-1) is the predictive variance scale; it needs alpha > 1.
            raise ConfigError("agent.alpha0", self.alpha0, "must be > 1 (the EFE uses beta/(alpha-1))")
        _positive("agent.beta0", self.beta0)
        _positive("agent.lambda0", self.lambda0)
        _nonneg("agent.eta", self.eta)
        _each("agent.goal_mean", self.goal_mean, _finite)
        _each("agent.goal_var", self.goal_var, _positive)
        _int_at_least("agent.n_grid", self.n_grid, 2)
        _choice("agent.grid_search", self.grid_search, GRID_SEARCHES)
        if not self.efe_terms.names():
            raise ConfigError(
                "agent.efe_terms",
                dataclasses.asdict(self.efe_terms),
                "must turn on at least one term (with none, every control has the same EFE and the agent always "
                "takes u_min)",
            )


PROGRESS = ("auto", "bar", "log", "off")


@dataclass(frozen=True)
class MCConfig:
    """How the episodes are run: chunks, memory, progress, sweeps, devices."""

    chunk_size: int = 1000
    keep_trajectories: int = 16
    progress: str = "auto"
    log_every_s: float = 10.0
    vectorize_sweep: bool = False
    shard: bool = True
    compile_cache: str = "auto"

    def __post_init__(self):
        _int_at_least("mc.chunk_size", self.chunk_size, 1)
        if not self.compile_cache.strip():
            raise ConfigError("mc.compile_cache", self.compile_cache, "must be auto, off, or a folder path")
        _int_at_least("mc.keep_trajectories", self.keep_trajectories, 0)
        _choice("mc.progress", self.progress, PROGRESS)
        _positive("mc.log_every_s", self.log_every_s)


@dataclass(frozen=True)
class StatsConfig:
    """Statistics settings."""

    settle_tol: float = 0.1

    def __post_init__(self):
        _positive("stats.settle_tol", self.settle_tol)


@dataclass(frozen=True)
class OutputConfig:
    """What the CLI writes besides ``summary.json``."""

    figures: bool = True
    figure_episode: int = 0
    figure_format: str = "png"
    trajectories: bool = True
    episode_stats: bool = True

    def __post_init__(self):
        _int_at_least("output.figure_episode", self.figure_episode, 0)
        _choice("output.figure_format", self.figure_format, FIGURE_FORMATS)


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment: plant, agents, horizon and Monte Carlo size."""

    seed: int = 0
    episodes: int = 10000
    steps: int = 90
    dtype: str = "float64"
    conditions: tuple[str, ...] = CONDITIONS
    plant: PlantConfig = field(default_factory=PlantConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    mc: MCConfig = field(default_factory=MCConfig)
    stats: StatsConfig = field(default_factory=StatsConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    def __post_init__(self):
        _int_between("seed", self.seed, 0, UINT32_MAX)
        # episode ids 0 .. episodes-1 must fit in uint32
        _int_between("episodes", self.episodes, 1, UINT32_MAX + 1)
        _int_at_least("steps", self.steps, 1)
        _choice("dtype", self.dtype, DTYPES)
        if len(self.conditions) == 0:
            raise ConfigError("conditions", list(self.conditions), "must name at least one condition")
        for i, c in enumerate(self.conditions):
            _choice(f"conditions[{i}]", c, CONDITIONS)
        if len(set(self.conditions)) != len(self.conditions):
            raise ConfigError("conditions", list(self.conditions), "must not repeat a condition")
        n = self.plant.n_masses
        for key in ("goal_mean", "goal_var"):
            values = getattr(self.agent, key)
            if len(values) != n:
                raise ConfigError(
                    f"agent.{key}", list(values), f"must have one entry per agent ({n}, one per plant.mass)"
                )
        if self.output.figures and self.output.figure_episode >= min(self.episodes, self.mc.keep_trajectories):
            raise ConfigError(
                "output.figure_episode",
                self.output.figure_episode,
                f"must be < episodes ({self.episodes}) and < mc.keep_trajectories ({self.mc.keep_trajectories}),"
                " or set output.figures=false",
            )

    @property
    def n_agents(self) -> int:
        return self.plant.n_masses

    def with_condition(self, condition: str) -> ExperimentConfig:
        """This config with ``agent.coupled`` set for a named condition."""
        _choice("condition", condition, CONDITIONS)
        return dataclasses.replace(
            self, agent=dataclasses.replace(self.agent, coupled=(condition == "coupled"))
        )


# --------------------------------------------------------------------------- from plain data


def _convert(name: str, tp: Any, value: Any) -> Any:
    """Convert ``value`` to the annotated type ``tp`` or raise ConfigError."""
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, prefix=name)
    origin = typing.get_origin(tp)
    if origin is tuple:
        (item_tp, _) = typing.get_args(tp)
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
            raise ConfigError(name, value, f"must be a list of {item_tp.__name__}")
        return tuple(_convert(f"{name}[{i}]", item_tp, v) for i, v in enumerate(value))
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
    kwargs = {k: _convert(dotted(k), hints[k], v) for k, v in data.items()}
    return cls(**kwargs)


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


# --------------------------------------------------------------------------- Hydra compose


def config_dir() -> str:
    """Absolute path of the shipped YAML config folder (works for source and installed copies)."""
    from importlib import resources

    return str(resources.files("carx_jax.configs"))


def register_resolvers() -> None:
    """OmegaConf resolvers the shipped configs use (``carx_div`` for sweeps at a fixed step time)."""
    from omegaconf import OmegaConf

    if not OmegaConf.has_resolver("carx_div"):
        OmegaConf.register_new_resolver("carx_div", lambda a, b: float(a) / float(b))


def load_config(overrides: Sequence[str] = ()) -> ExperimentConfig:
    """Compose the experiment config exactly as the CLI does, as frozen dataclasses.

    Args:
      overrides: Hydra override strings, e.g. ``["agent.coupled=false", "steps=30",
        "experiment=published_code"]`` (``hydra.*`` overrides are accepted too).

    Raises:
      ConfigError: an override or value is invalid (names field, value, what is allowed).
    """
    from omegaconf import OmegaConf

    composed = compose_config(overrides)
    return from_omegaconf(OmegaConf.to_container(composed, resolve=True))


def compose_config(overrides: Sequence[str] = (), *, with_hydra: bool = False):
    """The composed (unresolved) OmegaConf config for ``overrides``, as the CLI composes it.

    With ``with_hydra`` the ``hydra`` node is kept (run dir, sweeper params...).

    Raises:
      ConfigError: Hydra cannot compose the overrides; names the override that fails
        (an unknown key, a preset that does not exist, bad syntax) and what is allowed.
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    register_resolvers()
    if GlobalHydra.instance().is_initialized():  # e.g. called from inside a Hydra app
        GlobalHydra.instance().clear()
    overrides = list(overrides)
    with initialize_config_dir(config_dir=config_dir(), version_base=None):

        def attempt(ov):
            return compose(config_name="config", overrides=list(ov), return_hydra_config=with_hydra)

        try:
            return attempt(overrides)
        except (HydraException, OmegaConfBaseException) as err:
            raise _compose_error(overrides, err, attempt) from None


def _compose_error(overrides: list[str], err: BaseException, attempt) -> ConfigError:
    """A ConfigError naming the first override that Hydra cannot compose, and why."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException, MissingConfigException
    from omegaconf.errors import OmegaConfBaseException

    parser = OverridesParser.create()
    parsed = []
    for text in overrides:
        try:
            parsed.append(parser.parse_overrides([text])[0])
        except HydraException as perr:
            return ConfigError(
                "override", text, f"is not a valid Hydra override ({_one_line(perr)}); write key=value, a list as [a,b]"
            )
    for i, o in enumerate(parsed):  # the first prefix that fails names the culprit
        try:
            attempt(overrides[: i + 1])
        except (HydraException, OmegaConfBaseException) as e:
            err, culprit = e, o
            break
    else:
        return ConfigError("overrides", overrides, f"Hydra could not compose them: {_one_line(err)}")
    key = culprit.key_or_group
    text = culprit.input_line.split("=", 1)[1] if "=" in culprit.input_line else None
    value = text if culprit.is_sweep_override() else culprit.value()
    if isinstance(err, MissingConfigException) and err.options:
        return ConfigError(key, value, f"must be one of {', '.join(err.options)} (the presets of '{key}')")
    message = _one_line(err)
    if "No match in the defaults list" in message and text is not None:
        return ConfigError(key, value, f"'{key}' is not in the defaults list; add it with +{key}={text}")
    if message.startswith("Could not override") and not _is_group(key):
        return ConfigError(key, value, _unknown_key_hint(key))
    if culprit.is_sweep_override():
        return ConfigError(key, value, "must be one value (a list is [a,b]); to sweep over values, run with -m")
    return ConfigError(key, value, f"Hydra could not compose it: {message}")


def _is_group(key: str) -> bool:
    import os

    return "/" in key or os.path.isdir(os.path.join(config_dir(), key))


def _unknown_key_hint(key: str) -> str:
    """``unknown key; allowed keys [in SECTION]: ...`` for a dotted key that is not in the config."""
    cls, section = ExperimentConfig, []
    for part in key.split(".")[:-1]:
        fields = {f.name: f for f in dataclasses.fields(cls)}
        tp = typing.get_type_hints(cls).get(part) if part in fields else None
        if not (tp is not None and dataclasses.is_dataclass(tp)):
            break
        cls, section = tp, [*section, part]
    names = ", ".join(f.name for f in dataclasses.fields(cls))
    where = f" in {'.'.join(section)}" if section else ""
    return f"unknown key; allowed keys{where}: {names}"


def from_omegaconf(container: Mapping[str, Any]) -> ExperimentConfig:
    """Build the dataclass config from a composed (resolved) Hydra config, minus ``hydra``."""
    data = {k: v for k, v in container.items() if k not in ("hydra", "experiment")}
    return from_dict(ExperimentConfig, data)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())


__all__ = [
    "AgentConfig",
    "ConfigError",
    "EFETerms",
    "ExperimentConfig",
    "MCConfig",
    "OutputConfig",
    "StatsConfig",
    "PlantConfig",
    "compose_config",
    "config_dir",
    "from_dict",
    "from_omegaconf",
    "load_config",
    "to_dict",
]
