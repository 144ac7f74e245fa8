"""Hydra's side of the config: defaults registered from the dataclasses, composition, clear errors.

The dataclasses of :mod:`carx_jax.config`, of each plant and of each controller
are the one source of the defaults: :func:`register_defaults` stores them in
Hydra's ConfigStore (``carx_base``, the ``plant`` group with one option per
registered plant, ``agent/arx_efe``), and ``configs/config.yaml`` only lists
them. The nodes are untyped on purpose: type conversion and checks are ours
(:func:`carx_jax.config.from_dict`), whose messages name the field, the value
and what is allowed.
"""

from __future__ import annotations

import dataclasses
import os
import typing
from collections.abc import Mapping, Sequence
from typing import Any

from carx_jax import plants
from carx_jax.checks import ConfigError
from carx_jax.conditions import config_dir
from carx_jax.config import AgentConfig, ExperimentConfig, check, from_dict, to_dict

#: Config groups that live in the ConfigStore rather than in folders of configs/.
STORED_GROUPS = ("plant", "agent")


def register_resolvers() -> None:
    """OmegaConf resolvers the shipped configs use: ``carx_div`` (a / b, for sweeps at a fixed step
    time) and ``carx_steps`` (round(a / b), a step count for a fixed duration)."""
    from omegaconf import OmegaConf

    if not OmegaConf.has_resolver("carx_div"):
        OmegaConf.register_new_resolver("carx_div", lambda a, b: float(a) / float(b))
    if not OmegaConf.has_resolver("carx_steps"):
        OmegaConf.register_new_resolver("carx_steps", lambda a, b: int(round(float(a) / float(b))))


def base_node() -> dict[str, Any]:
    """The top-level defaults (everything but the plant and agent groups), as plain data."""
    data = to_dict(ExperimentConfig())
    data.pop("plant"), data.pop("agent")
    default = next(f for f in dataclasses.fields(ExperimentConfig) if f.name == "conditions").default
    data["conditions"] = list(default)  # the preset names, as a user writes them
    return data


def register_defaults() -> None:
    """Store the dataclass defaults in Hydra's ConfigStore (idempotent)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="carx_base", node=base_node())
    for name in plants.names():
        entry = plants.entry(name)
        cs.store(group="plant", name=entry.preset, node=to_dict(entry.config()))
    cs.store(group="agent", name="arx_efe", node=to_dict(AgentConfig()))


def load_config(overrides: Sequence[str] = ()) -> ExperimentConfig:
    """Compose the experiment config exactly as the CLI does, as frozen, checked dataclasses.

    Args:
      overrides: Hydra override strings, e.g. ``["conditions=[coupled,zero]", "steps=30",
        "experiment=published_code"]`` (``hydra.*`` overrides are accepted too).

    Raises:
      ConfigError: an override or value is invalid (names field, value, what is allowed).
    """
    from omegaconf import OmegaConf

    composed = compose_config(overrides)
    return from_omegaconf(OmegaConf.to_container(composed, resolve=True))


def from_omegaconf(container: Mapping[str, Any]) -> ExperimentConfig:
    """The checked dataclass config of a composed (resolved) Hydra config, minus ``hydra``."""
    data = {k: v for k, v in container.items() if k not in ("hydra", "experiment")}
    return check(from_dict(ExperimentConfig, data))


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
    register_defaults()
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
    return "/" in key or key in STORED_GROUPS or os.path.isdir(os.path.join(config_dir(), key))


def _unknown_key_hint(key: str) -> str:
    """``unknown key; allowed keys [in SECTION]: ...`` for a dotted key that is not in the config."""
    cls, section = ExperimentConfig, []
    for part in key.split(".")[:-1]:
        fields = {f.name: f for f in dataclasses.fields(cls)}
        tp = typing.get_type_hints(cls).get(part) if part in fields else None
        if part == "plant" and cls is ExperimentConfig:
            tp = type(ExperimentConfig().plant)
        if not (tp is not None and dataclasses.is_dataclass(tp)):
            break
        cls, section = tp, [*section, part]
    names = ", ".join(f.name for f in dataclasses.fields(cls))
    where = f" in {'.'.join(section)}" if section else ""
    return f"unknown key; allowed keys{where}: {names}"


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())


__all__ = ["base_node", "compose_config", "from_omegaconf", "load_config", "register_defaults", "register_resolvers"]
