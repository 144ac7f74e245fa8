"""Conditions: named controller presets, written as YAML under ``configs/condition/``.

A preset names a registered controller and the settings that make it this
condition; a condition that differs from another only in settings is one more
YAML file, no Python::

    # configs/condition/uncoupled.yaml
    controller: arx_efe
    settings:
      coupled: false

A controller with a base section in the run's config (``arx_efe``: ``agent``)
takes the preset's settings over that section, so ``agent.eta=1e-2`` reaches
every ARX-EFE condition; the others take theirs over the controller's defaults.
``conditions`` lists preset names, paths of preset files, or inline mappings
``{name, controller, settings}``. A mapping may instead start from a preset,
``{name: pid, preset: pid_chain3}``: the preset (a name or a path) under another
name, its settings updated by the mapping's ``settings`` if any, so that one
table row keeps its name across plants whose tuned presets differ.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any, Callable

from carx_jax import controllers
from carx_jax.checks import ConfigError

PRESET_KEYS = ("name", "controller", "settings", "preset")


def config_dir() -> str:
    """Absolute path of the shipped YAML config folder (works for source and installed copies)."""
    from importlib import resources

    return str(resources.files("carx_jax.configs"))


def preset_dir() -> pathlib.Path:
    return pathlib.Path(config_dir()) / "condition"


def preset_names() -> tuple[str, ...]:
    """The shipped presets, sorted."""
    return tuple(sorted(p.stem for p in preset_dir().glob("*.yaml")))


@dataclasses.dataclass(frozen=True)
class ConditionConfig:
    """One condition: a name, a registered controller, and the preset's settings."""

    name: str
    controller: str
    settings: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or "/" in self.name or self.name != self.name.strip():
            raise ConfigError("condition name", self.name, "must be a non-empty name without '/' or spaces at the ends")
        controllers.entry(self.controller, where=f"controller (condition {self.name})")
        if not isinstance(self.settings, Mapping):
            raise ConfigError(f"settings (condition {self.name})", self.settings, "must be a mapping of keys to values")
        object.__setattr__(self, "settings", _plain(self.settings))


def _plain(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


@functools.lru_cache(maxsize=256)
def _read(path: str, mtime: float) -> Any:
    import yaml

    with open(path, encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def load_preset(path: str | os.PathLike, where: str, name: str | None = None) -> ConditionConfig:
    """The condition of a preset file (``name`` defaults to the file's stem)."""
    path = pathlib.Path(path)
    try:
        data = _read(str(path), path.stat().st_mtime)
    except OSError as err:
        raise ConfigError(where, str(path), f"cannot read the preset ({err.strerror or err})") from None
    except Exception as err:  # noqa: BLE001 - a YAML syntax error
        raise ConfigError(where, str(path), f"is not valid YAML ({' '.join(str(err).split())})") from None
    data = {} if data is None else data
    return from_mapping({"name": name or path.stem, **data} if isinstance(data, Mapping) else data,
                        f"{where} ({path.name})")


def from_mapping(data: Any, where: str) -> ConditionConfig:
    if not isinstance(data, Mapping):
        raise ConfigError(where, data, f"must be a preset name or a mapping with keys {', '.join(PRESET_KEYS)}")
    unknown = sorted(set(data) - set(PRESET_KEYS))
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}", data[unknown[0]],
                          f"unknown key; allowed keys in a condition: {', '.join(PRESET_KEYS)}")
    if "preset" in data:
        if "controller" in data:
            raise ConfigError(f"{where}.controller", data["controller"],
                              "must be left out when the condition starts from a preset (the preset names it)")
        if not isinstance(data["preset"], str):
            raise ConfigError(f"{where}.preset", data["preset"], "must be a preset name or the path of a .yaml preset")
        base = resolve(data["preset"], f"{where}.preset")
        settings = data.get("settings") or {}
        if not isinstance(settings, Mapping):
            raise ConfigError(f"{where}.settings", settings, "must be a mapping of the controller's settings")
        return ConditionConfig(name=data.get("name", base.name), controller=base.controller,
                               settings=_merge(dict(base.settings), settings))
    if "controller" not in data:
        raise ConfigError(where, dict(data), "needs a controller (one of " + ", ".join(controllers.names()) + ")")
    if "name" not in data:
        raise ConfigError(where, dict(data), "needs a name")
    return ConditionConfig(name=data["name"], controller=data["controller"], settings=data.get("settings") or {})


def resolve(item: Any, where: str) -> ConditionConfig:
    """A condition from a preset name, a preset file path, a mapping, or a ConditionConfig."""
    if isinstance(item, ConditionConfig):
        return item
    if isinstance(item, str):
        if item.endswith((".yaml", ".yml")):
            return load_preset(item, where)
        path = preset_dir() / f"{item}.yaml"
        if not path.is_file():
            raise ConfigError(where, item, f"must be one of {', '.join(preset_names())} (the presets in "
                              "configs/condition/), or the path of a .yaml preset")
        return load_preset(path, where)
    return from_mapping(item, where)


def resolve_all(items: Sequence[Any]) -> tuple[ConditionConfig, ...]:
    if isinstance(items, (str, bytes)) or not isinstance(items, Sequence) or len(items) == 0:
        raise ConfigError("conditions", items if not isinstance(items, tuple) else list(items),
                          "must name at least one condition, as a list")
    out = tuple(resolve(item, f"conditions[{i}]") for i, item in enumerate(items))
    names = [c.name for c in out]
    if len(set(names)) != len(names):
        raise ConfigError("conditions", names, "must not repeat a condition")
    return out


def from_data(value: Any) -> tuple[Any, ...]:
    """``conditions`` as composed (a list of names, paths or mappings), before resolution."""
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise ConfigError("conditions", value, "must be a list of condition presets, e.g. [coupled, uncoupled]")
    return tuple(value)


def _merge(base: dict, over: Mapping) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def settings_of(cond: ConditionConfig, section: Callable[[str], Any]) -> Any:
    """The controller settings of ``cond``: the preset's values over the base section (or the defaults)."""
    from carx_jax.config import from_dict, to_dict

    entry = controllers.entry(cond.controller)
    base = section(entry.section) if entry.section else entry.settings()
    if not cond.settings:
        return base
    try:
        return from_dict(entry.settings, _merge(to_dict(base), cond.settings), prefix=entry.section or "")
    except ConfigError as err:
        raise ConfigError(f"{err.field} (condition {cond.name})", err.value, err.allowed) from None


__all__ = [
    "ConditionConfig",
    "config_dir",
    "from_data",
    "load_preset",
    "preset_dir",
    "preset_names",
    "resolve",
    "resolve_all",
    "settings_of",
]
