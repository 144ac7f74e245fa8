"""How big a chunk is: capped at the episodes to run, and checked against the memory there is.

A chunk is never larger than the episodes it runs (rounded up to the batch
multiple). Before anything compiles, :func:`check_fits` estimates what a chunk
needs on the device (the scan's stacked per-step records, the per-step sums'
inputs, the noise, the carried state) and on the host (its per-episode results),
and refuses a chunk that cannot fit, naming the estimate and the largest chunk
that would.
"""

from __future__ import annotations

import math
import os

import jax
import numpy as np

from carx_jax.episode import BATCH_MULTIPLE

GIB = 2.0**30
#: Share of the free memory a chunk may plan to use (the Python process, fragmentation).
USABLE = 0.7
#: Headroom on the counted buffers for XLA's own temporaries (measured against its memory analysis in tests).
HEADROOM = 1.25


def chunk_sizes(chunk_size: int, episodes: int, n_devices: int) -> tuple[int, int]:
    """(episodes per chunk, compiled batch): the chunk capped at ``episodes``, the batch that chunk
    rounded up to a multiple of 8 per device (the last chunk is padded to it)."""
    size = min(chunk_size, episodes)
    mult = BATCH_MULTIPLE * n_devices
    return size, -(-size // mult) * mult


def _nbytes(tree) -> int:
    return sum(int(np.prod(a.shape)) * np.dtype(a.dtype).itemsize for a in jax.tree.leaves(tree))


def per_episode_bytes(sig, groups, steps: int, dtype: str) -> tuple[int, int]:
    """(device, host) bytes one episode of a chunk needs, all conditions together (``sig``: the
    plant's signals)."""
    item = np.dtype(dtype).itemsize
    device = (steps + 1) * sig.n_outputs * (8 + item) + steps * sig.disturbances * (8 + item)  # the noise
    host = 0
    for g in groups:
        ctrl, state = g.controller, g.state
        record = 3 * sig.n_outputs + sig.n_inputs  # y, z, goal_nll; u
        record_bytes = record * item + _nbytes(g.info)
        summed = 2 * sig.n_outputs + sig.n_inputs + sum(int(np.prod(g.info[f].shape)) for f in ctrl.summary_fields)
        lane = (steps * record_bytes  # the scan's stacked records
                + steps * summed * 8  # the per-step fields (float64; the fold squares them)
                + 3 * _nbytes(state) + (steps + 1) * sig.n_outputs * item)  # carried state, the lanes' noise
        device += g.size * lane
        host += g.size * (16 * sig.n_outputs + 8 * sig.n_inputs) * 8  # summaries and tallies
    return int(HEADROOM * device), host


def available_bytes() -> tuple[float, float, str]:
    """(device bytes, host bytes, device name) free for a chunk (a CPU's devices share the host's)."""
    host = _host_available()
    dev = jax.local_devices()[0]
    stats = None
    try:
        stats = dev.memory_stats()
    except Exception:  # noqa: BLE001 - not every backend reports memory
        stats = None
    if stats and stats.get("bytes_limit"):
        free = float(stats["bytes_limit"] - stats.get("bytes_in_use", 0)) * jax.local_device_count()
        return free, host, f"{dev.device_kind} x {jax.local_device_count()}"
    return host, host, f"host memory ({dev.platform})"


def _host_available() -> float:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        return math.inf


def check_fits(batch: int, jobs: int, sig, groups, steps: int, dtype: str, chunk_size: int,
               available: tuple[float, float, str] | None = None, n_devices: int = 1) -> tuple[float, float]:
    """The (device, host) bytes a chunk of ``batch`` episodes needs (x ``jobs`` sweep values);
    ValueError naming the estimate and the largest chunk that fits when it does not fit."""
    dev_one, host_one = per_episode_bytes(sig, groups, steps, dtype)
    scale = max(jobs, 1)
    need_dev, need_host = batch * dev_one * scale, batch * host_one * scale
    free_dev, free_host, where = available if available is not None else available_bytes()
    limit_dev, limit_host = USABLE * free_dev, USABLE * free_host
    if need_dev > limit_dev or need_host > limit_host:
        per = max(dev_one * scale / max(limit_dev, 1.0), host_one * scale / max(limit_host, 1.0))
        mult = BATCH_MULTIPLE * n_devices
        largest = int(1.0 / per) // mult * mult if per > 0 else 0
        head = (f"mc.chunk_size = {chunk_size}: a chunk of {batch} episodes{f' x {jobs} sweep values' if jobs else ''} "
                f"needs about {need_dev / GIB:.3g} GiB on the device and {need_host / GIB:.3g} GiB on the host, more "
                f"than {USABLE:.0%} of the {free_dev / GIB:.3g} GiB free ({where})")
        if largest < mult:
            raise ValueError(f"{head}; not even the smallest chunk ({mult} episodes) fits: use fewer steps, "
                             "conditions or sweep values, or a machine with more memory")
        raise ValueError(f"{head}; the largest chunk that fits is about {largest} episodes (mc.chunk_size={largest})")
    return need_dev, need_host


__all__ = ["GIB", "USABLE", "available_bytes", "check_fits", "chunk_sizes", "per_episode_bytes"]
