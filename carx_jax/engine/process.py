"""The process around the engine: one XLA host device per core, and the persistent compilation cache."""

from __future__ import annotations

import logging
import os

import jax

log = logging.getLogger("carx_jax.montecarlo")


_FLAG = "--xla_force_host_platform_device_count"
_OURS = "CARX_JAX_HOST_DEVICES"  # set beside our flag: a child may recount for its own cores


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity: a SLURM job's allocation, a cpuset)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(os.cpu_count() or 1, 1)


def split_host_devices(environ=None) -> None:
    """One XLA host device per usable CPU core, unless ``XLA_FLAGS`` already sets a count.

    The Monte Carlo engine shards each chunk's episodes over all local devices
    (``mc.shard``); on a CPU this splits the work over the cores explicitly, which
    measured faster on 2 cores than XLA's own threading alone. Results do not
    depend on the device count, to the bit (tested). A count this function set is
    recounted in a child process (a sweep job that a scheduler started elsewhere
    inherits the submitting machine's environment); a count the user set is kept.
    Must run before JAX starts its backend; set
    ``XLA_FLAGS=--xla_force_host_platform_device_count=1`` to opt out.
    """
    environ = os.environ if environ is None else environ
    flags = environ.get("XLA_FLAGS", "")
    count = usable_cores()
    if _FLAG not in flags:
        environ["XLA_FLAGS"] = f"{flags} {_FLAG}={count}".strip()
    elif environ.get(_OURS) and f"{_FLAG}={environ[_OURS]}" in flags:
        flags = flags.replace(f"{_FLAG}={environ[_OURS]}", f"{_FLAG}={count}")
        environ["XLA_FLAGS"] = flags
    else:
        return
    environ[_OURS] = str(count)


def enable_compile_cache(setting: str) -> str | None:
    """Point JAX's persistent compilation cache at a folder (``mc.compile_cache``).

    A second run of the same shapes, in any process, then loads the compiled code
    instead of compiling it again. ``off`` leaves JAX alone.
    """
    if setting == "off":
        return None
    if setting == "auto":
        root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        setting = os.path.join(root, "carx-jax", "xla")
    try:
        os.makedirs(setting, exist_ok=True)
    except OSError as err:
        log.warning("compilation cache %s unusable (%s); compiling without it", setting, err)
        return None
    jax.config.update("jax_compilation_cache_dir", setting)
    return setting


def local_devices(shard: bool) -> int:
    return jax.local_device_count() if shard else 1


__all__ = ["enable_compile_cache", "local_devices", "split_host_devices"]
