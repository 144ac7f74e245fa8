"""Which overrides of a sweep job count as swept keys, and their typed values.

A job's swept keys are the keys of its ``.hydra/overrides.yaml`` (``+``/``++``
stripped; ``hydra.*``, ``mc.*``, ``sweep`` and deletions ``~key`` ignored). The
value of a key is the one at its dotted path in the composed ``.hydra/config.yaml``
Hydra writes beside it, with its YAML type (the float ``1e-05`` stays that float, a
list stays a list). Where config.yaml is absent or lacks the key (a config group
such as ``experiment=...``, whose choice is not a value of the composed config),
the override's text is read as YAML (``yaml.safe_load``), and where that fails it
is kept as the string.
"""

from __future__ import annotations

import datetime
import json
import math
import pathlib
import re
from collections.abc import Mapping
from typing import Any

import yaml

__all__ = ["config_value", "is_number", "override_value", "parse_override", "read_config",
           "read_overrides", "swept_value", "text"]

#: The roots of the override keys that are not swept values.
IGNORED_ROOTS = frozenset({"sweep", "hydra", "mc"})

# Hydra and OmegaConf read "1e-05" as a float (YAML 1.2); PyYAML's YAML 1.1 rules want a dot.
_EXPONENT_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")
_HYDRA_SPECIAL_FLOATS = {"inf": math.inf, "+inf": math.inf, "-inf": -math.inf, "nan": math.nan}


class _Absent:
    def __repr__(self) -> str:
        return "ABSENT"


#: What :func:`config_value` returns for a key the config does not have (None is a value: YAML null).
ABSENT = _Absent()


def parse_override(text: str) -> tuple[str, str] | None:
    """``(key, value text)`` of a kept override, or None for the ignored ones.

    ``+``/``++`` prefixes are dropped (so ``+a=1`` and ``a=1`` are the same key);
    ``sweep`` (the preset selector), ``hydra.*``, ``mc.*`` and deletions (``~key``)
    are ignored.
    """
    text = text.strip()
    if text.startswith("~"):
        return None
    key, sep, value = text.partition("=")
    if not sep:
        return None
    key = key.strip().lstrip("+")
    root = re.split(r"[./@]", key, maxsplit=1)[0]
    if not key or root in IGNORED_ROOTS:
        return None
    return key, value.strip()


def read_overrides(path: pathlib.Path) -> list[str]:
    """The override strings of an ``overrides.yaml`` (a YAML list; empty file: none).

    Raises:
        OSError, yaml.YAMLError: the file cannot be read.
        ValueError: it is not a YAML list.
    """
    data = yaml.safe_load(path.read_text(encoding="utf-8"))
    if data is None:
        return []
    if not isinstance(data, list):
        raise ValueError(f"not a YAML list (got {type(data).__name__})")
    return [str(x) for x in data]


def read_config(path: pathlib.Path) -> Any:
    """A composed ``config.yaml`` as an OmegaConf node (interpolations left to :func:`config_value`).

    Raises:
        Exception: whatever OmegaConf raises for an unreadable file.
    """
    from omegaconf import OmegaConf  # hydra-core's dependency; imported only when needed

    return OmegaConf.load(path)


def config_value(config: Any, key: str) -> Any:
    """The value at the dotted path ``key`` of an OmegaConf ``config`` as plain Python
    (lists and mappings converted), or :data:`ABSENT` when the config has no such key,
    the key is not a path (``group@package``) or an interpolation there cannot be resolved
    without Hydra (``${hydra:...}``)."""
    if config is None:
        return ABSENT
    from omegaconf import OmegaConf

    try:
        node = OmegaConf.select(config, key, default=ABSENT)
        if OmegaConf.is_config(node):
            return OmegaConf.to_container(node, resolve=True)
    except Exception:  # noqa: BLE001 - an unusable key or interpolation: fall back to the override
        return ABSENT
    return node


def override_value(text: str) -> Any:
    """An override's value text read with YAML typing; the string itself where YAML fails.

    ``1e-05`` (no dot) and ``inf``/``nan`` are floats, as Hydra reads them; YAML
    timestamps stay strings (Hydra has no dates).
    """
    if _EXPONENT_FLOAT.fullmatch(text):
        return float(text)
    if text.lower() in _HYDRA_SPECIAL_FLOATS:
        return _HYDRA_SPECIAL_FLOATS[text.lower()]
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if isinstance(value, (datetime.date, datetime.datetime)):
        return text
    return value


def swept_value(config: Any, key: str, text: str) -> Any:
    """The typed value of the swept ``key`` (override value ``text``) in the job's composed ``config``.

    A config group choice (``agent=arx_efe``) composes a whole mapping at ``agent``;
    there the override's own value (the choice's name) is the swept value.
    """
    value = config_value(config, key)
    written = override_value(text)
    if value is ABSENT or (isinstance(value, Mapping) and not isinstance(written, Mapping)):
        return written
    return value


def is_number(value: Any) -> bool:
    """A finite int or float (a bool is not a number here)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def text(value: Any) -> str:
    """A typed value as plain text: floats with ``repr`` precision, lists and mappings as JSON,
    booleans and null as YAML writes them (``true``, ``null``)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple, Mapping)):
        return json.dumps(_plain(value))
    return str(value)


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value if isinstance(value, (int, float, str, bool)) or value is None else str(value)
