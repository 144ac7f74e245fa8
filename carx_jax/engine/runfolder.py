"""Run folders: what a folder's numbers depend on, chunk files, and the one owner of a run's folders.

Every completed chunk is written atomically to ``chunks/chunk_<i>.npz`` (per
condition: its summaries, its kept trajectories and the per-step sums after
it); a run on the same folder loads the complete chunks and continues, and ends
with the same numbers as an uninterrupted run. ``mc_config.json`` records the
config entries that decide the numbers (:func:`fingerprint`); a folder holding
another config is refused. Each chunk file also records a digest of the engine's
code (:func:`engine_source`) and the jax and jaxlib versions: chunks computed by other
code (the package edited or upgraded since) or other versions are refused too,
rather than mixed with new ones. :func:`session`
is the one place that takes a run's folders: the lock (a second process is
refused), the stop-at-safe-points signal handling, the config claim and the
cleanup of temporaries an interrupted run left.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import pathlib
from typing import Any

import numpy as np

from carx_jax import io
from carx_jax.config import ExperimentConfig, to_dict

log = logging.getLogger("carx_jax.montecarlo")

RunFolderError = io.RunFolderError  # the run folder cannot be used: mismatch, unreadable, busy, unwritable

# Config entries that do not change any number of a run (a resumed run may differ in them).
_NOT_IN_FINGERPRINT = {
    "output",
    ("mc", "progress"),
    ("mc", "log_every_s"),
    ("mc", "shard"),
    ("mc", "compile_cache"),
    ("mc", "vectorize_sweep"),
}
# ...and, beyond those, the ones that do not change any result file (summary.json holds the rest).
_EXECUTION_ONLY = _NOT_IN_FINGERPRINT | {("mc", "chunk_size")}


def _without(cfg: ExperimentConfig, keys) -> dict[str, Any]:
    data = to_dict(cfg)
    for key in keys:
        if isinstance(key, tuple):
            data[key[0]].pop(key[1], None)
        else:
            data.pop(key, None)
    return data


def fingerprint(cfg: ExperimentConfig) -> dict[str, Any]:
    """The part of a config that decides a run's numbers and its chunk files, and the
    engine version that computed them (chunks of another version are not mixed in)."""
    import carx_jax

    data = _without(cfg, _NOT_IN_FINGERPRINT)
    # the chunk files hold chunks of this many episodes: ``auto`` is recorded as the size it chose, so
    # that a folder of explicit 1000-episode chunks resumes under ``auto`` choosing 1000, and none other
    data["mc"]["chunk_size"] = cfg.chunk_episodes
    return {**data, "engine_version": carx_jax.__version__}


@functools.cache
def engine_source() -> str:
    """SHA-256 of the ``carx_jax`` package's Python files (their paths and bytes, in path order).

    The engine version alone does not tell two checkouts apart: a chunk written before an edit of
    the code would be resumed after it under the same ``__version__``. Plugins loaded from outside
    the package are not covered (their config entries are).
    """
    import carx_jax

    root = pathlib.Path(carx_jax.__file__).parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


def engine_runtime() -> str:
    """The jax and jaxlib versions (XLA's code generation, hence round-off, changes between them).

    Read from the modules, without starting JAX's backend (:func:`engine_platform` starts it, and is
    asked only where a folder holds chunks)."""
    import jax
    import jaxlib

    return f"jax {jax.__version__}, jaxlib {jaxlib.__version__}"


def engine_platform() -> str:
    """The platform and kind of the device the engine runs on (``cpu (cpu)``, ``gpu (NVIDIA H100 80GB HBM3)``):
    XLA compiles other code for each, so the round-off differs. Starts JAX's backend.

    The CPU's model is not in it (a CPU's instruction set also changes XLA's code): a folder moved
    to a machine with another CPU is resumed (docs/reliability.md)."""
    import jax

    dev = jax.local_devices()[0]
    return f"{dev.platform} ({dev.device_kind})"


#: the chunk files' entries holding :func:`engine_source`, :func:`engine_runtime` and
#: :func:`engine_platform` (no ``/``: not a condition's entries)
SOURCE_KEY = "engine_source"
RUNTIME_KEY = "engine_runtime"
PLATFORM_KEY = "engine_platform"


def check_chunks_source(run_dir: pathlib.Path) -> None:
    """Refuse a folder whose chunk files were computed by other engine code, under other jax and
    jaxlib versions, or on another platform or device kind (nothing is written).

    An unreadable chunk is left to the run, which runs it again (:func:`load_chunk`). The device is
    looked up (and JAX's backend started) only where a chunk file is found, so a new folder is
    checked without starting it.
    """
    chunks = pathlib.Path(run_dir) / "chunks"
    now, runtime, platform = engine_source(), engine_runtime(), None
    advice = (f"refusing to mix its numbers with new ones. Delete {chunks} to run the folder afresh, or use a "
              "new folder (hydra.run.dir=...).")
    for path in sorted(chunks.glob("chunk_*.npz")) if chunks.is_dir() else []:
        try:
            with np.load(path) as data:
                have, ran, where = (str(data[k]) if k in data.files else None
                                    for k in (SOURCE_KEY, RUNTIME_KEY, PLATFORM_KEY))
        except (OSError, ValueError, EOFError):
            continue
        if have != now:
            what = f"engine code {have[:12]}" if have else "an engine that did not record its code"
            raise RunFolderError(f"{path} was computed by {what}, and the engine's code is now {now[:12]} "
                                 f"(carx_jax's files changed since); " + advice)
        if ran != runtime:
            raise RunFolderError(f"{path} was computed with {ran or 'unrecorded jax and jaxlib versions'}, and "
                                 f"this process has {runtime}; " + advice)
        platform = engine_platform() if platform is None else platform
        if where != platform:
            raise RunFolderError(f"{path} was computed on {where or 'an unrecorded device'}, and this process "
                                 f"runs on {platform}; " + advice)


def check(run_dir: pathlib.Path, cfg: ExperimentConfig) -> None:
    """Refuse a folder of another config or of chunks computed by other code, other jax versions or
    on another device (nothing is written)."""
    check_folder(run_dir, cfg)
    check_chunks_source(run_dir)


def result_config(cfg: ExperimentConfig) -> dict[str, Any]:
    """The config entries that decide a run's results (summary.json's ``config``).

    Chunk size, sharding, progress, caching and output choices are left out: they
    change how a run executes, never its numbers, so the same experiment gives the
    same summary.json bytes however it was run (they are in run_info.json).
    """
    return _without(cfg, _EXECUTION_ONLY)


def execution_config(cfg: ExperimentConfig) -> dict[str, Any]:
    """The entries :func:`result_config` leaves out."""
    full = to_dict(cfg)
    out: dict[str, Any] = {}
    for key in sorted(_EXECUTION_ONLY, key=str):
        if isinstance(key, tuple):
            out.setdefault(key[0], {})[key[1]] = full[key[0]][key[1]]
        else:
            out[key] = full[key]
    out["mc"]["chunk_size"] = cfg.chunk_episodes  # the episodes per chunk the run used
    if cfg.mc.chunk_size == "auto":
        out["mc"]["chunk_size_setting"] = "auto"
    return out


def diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    """``key (folder: a, now: b)`` for every leaf where two nested configs differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += diff_keys(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else k)
        return out
    return [] if a == b else [f"{prefix} (folder: {a!r}, now: {b!r})"]


def check_folder(run_dir: pathlib.Path, cfg: ExperimentConfig) -> None:
    """Refuse a folder that holds a run of another config (nothing is written)."""
    path = pathlib.Path(run_dir) / "mc_config.json"
    if not path.exists():
        return
    try:
        have = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise RunFolderError(f"{path} is unreadable ({err}); use a new folder") from None
    diff = diff_keys(have, fingerprint(cfg))
    if diff:
        raise RunFolderError(
            f"{run_dir} holds a run with another config; refusing to mix results. Differs in: "
            + "; ".join(diff)
            + ". Use a new folder (hydra.run.dir=...) or the folder's settings."
        )


def claim_folder(run_dir: pathlib.Path, cfg: ExperimentConfig) -> None:
    """Record the config in a new run folder, or check it against the recorded one."""
    run_dir = pathlib.Path(run_dir)
    check_folder(run_dir, cfg)
    if not (run_dir / "mc_config.json").exists():
        io.write_json(run_dir / "mc_config.json", fingerprint(cfg))


def chunk_path(run_dir: pathlib.Path, index: int) -> pathlib.Path:
    return pathlib.Path(run_dir) / "chunks" / f"chunk_{index:06d}.npz"


def load_chunk(path: pathlib.Path) -> dict[str, np.ndarray] | None:
    """A saved chunk's arrays, or None (and a warning) when the file is unreadable."""
    try:
        with np.load(path) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, KeyError):
        log.warning("chunk file %s is unreadable; it will be run again", path)
        return None


def completed_chunks(run_dir, n_chunks: int) -> int:
    """How many chunks, in order from the first, the folder holds."""
    if run_dir is None:
        return 0
    done = 0
    while done < n_chunks and chunk_path(run_dir, done).exists():
        done += 1
    return done


@contextlib.contextmanager
def session(folders):
    """Own a run's folders for the block: lock each (a second process is refused) and stop at
    safe points on SIGINT/SIGTERM. Taken once, by the entry point (a nested block of the same
    process is part of the outer one)."""
    with contextlib.ExitStack() as stack:
        for d in folders:
            if d is not None:
                stack.enter_context(io.folder_lock(d))
        stack.enter_context(io.stop_at_safe_points())
        yield


def prepare(run_dir, cfg: ExperimentConfig) -> None:
    """Claim a held folder for ``cfg`` and remove the temporaries an interrupted run left. The caller
    has run :func:`check` on it (``montecarlo`` checks every folder of a run before claiming any)."""
    run_dir = pathlib.Path(run_dir)
    claim_folder(run_dir, cfg)
    stale = io.remove_stale_temporaries(run_dir) + io.remove_stale_temporaries(run_dir / "chunks")
    if stale:
        log.info("removed %d partial file(s) an interrupted run left in %s", stale, run_dir)


__all__ = ["PLATFORM_KEY", "RUNTIME_KEY", "SOURCE_KEY", "RunFolderError", "check", "check_chunks_source",
           "check_folder", "chunk_path", "claim_folder", "completed_chunks", "diff_keys", "engine_platform",
           "engine_runtime", "engine_source", "execution_config", "fingerprint", "load_chunk", "prepare",
           "result_config", "session"]
