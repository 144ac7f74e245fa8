"""Plants and controllers from outside carx-jax: the modules named in ``CARX_JAX_PLUGINS``.

``CARX_JAX_PLUGINS=mypackage.lag,mypackage.pid carx-jax plant=lag ...`` imports
those modules (each registers itself with :func:`carx_jax.plants.register` or
:func:`carx_jax.controllers.register`) before a registry is first read.
"""

from __future__ import annotations

import importlib
import os

ENV = "CARX_JAX_PLUGINS"
_loaded: set[str] = set()


def load_modules(builtin) -> None:
    """Import a registry's shipped modules (``builtin``), then the plugins: a registry's first read."""
    for module in builtin:
        importlib.import_module(module)
    load_plugins()


def load_plugins() -> None:
    """Import every module named in ``CARX_JAX_PLUGINS`` (once each); ImportError names the variable."""
    for name in (m.strip() for m in os.environ.get(ENV, "").split(",")):
        if name and name not in _loaded:
            try:
                importlib.import_module(name)
            except ImportError as err:
                raise ImportError(f"{ENV}: cannot import {name!r} ({err})") from err
            _loaded.add(name)


__all__ = ["ENV", "load_modules", "load_plugins"]
