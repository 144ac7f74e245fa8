"""Result files, always written to a temporary name in the target folder and renamed
into place, so an interrupted or failed write never leaves a truncated file behind
and never clobbers an earlier complete one."""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import signal
import socket
import tempfile
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np


class RunFolderError(RuntimeError):
    """The run folder cannot be used (a config mismatch, another process, or a failed write)."""


class WriteError(RunFolderError):
    """A result file could not be written; the file it would have replaced is untouched."""


def _make_folder(folder: pathlib.Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise WriteError(f"cannot create the folder {folder}: {err.strerror or err}") from None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ""):
    """Yield a temporary path beside ``path``; on success it replaces ``path``.

    Any OSError (unwritable folder, full disk) becomes :class:`WriteError` naming
    the file; the temporary is removed and an existing ``path`` is left as it was.
    """
    path = pathlib.Path(path)
    _make_folder(path.parent)
    with deferred_signals():  # SIGINT/SIGTERM wait until the file is in place or removed
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix + ".tmp", dir=path.parent)
            os.close(fd)
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; results are ordinary files
        except OSError as err:
            raise WriteError(f"cannot write {path}: {err.strerror or err}") from None
        try:
            yield pathlib.Path(tmp)
            os.replace(tmp, path)
        except OSError as err:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise WriteError(f"cannot write {path}: {err.strerror or err}; an earlier {path.name} is untouched") from None
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise


SIGNALS = (signal.SIGINT, signal.SIGTERM)  # the ones a run answers by stopping cleanly


@contextlib.contextmanager
def _handling(signums, handler):
    """Install ``handler`` for ``signums`` in the block, then put the previous ones back.

    Yields the previous handlers, or None off the main thread (where Python runs no
    signal handlers and none can be installed): there the block runs unchanged.
    """
    if threading.current_thread() is not threading.main_thread():
        yield None
        return
    previous = {s: signal.signal(s, handler) for s in signums}
    try:
        yield previous
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


@contextlib.contextmanager
def deferred_signals(signums=SIGNALS):
    """Hold SIGINT and SIGTERM back for the block; deliver them (to the previous handlers) after it.

    A KeyboardInterrupt raised between two statements of a file write could leave
    a temporary behind; with this, an interrupted run stops between files.
    """
    caught: list[int] = []
    try:
        with _handling(signums, lambda signum, frame: caught.append(signum)) as previous:
            yield
    finally:
        for s in dict.fromkeys(caught):  # each signal once, in arrival order
            handler = previous[s]
            if callable(handler):
                handler(s, None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(s)


class _StopRequest:
    """Which signal asked the :func:`stop_at_safe_points` block to stop (None: none yet)."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def handler(self, signum, frame) -> None:
        if self.signum is not None:  # asked twice: stop now (and the request is delivered)
            self.signum = None
            raise KeyboardInterrupt(f"signal {signum}")
        self.signum = signum
        os.write(2, _STOPPING)  # takes no lock, unlike logging (the handler may run inside a log call)


_STOPPING = b"carx-jax: stopping after the chunk in progress (signal it again to stop at once)\n"
_stop: _StopRequest | None = None  # the active stop_at_safe_points block's request


@contextlib.contextmanager
def stop_at_safe_points(signums=SIGNALS):
    """SIGINT and SIGTERM ask the block to stop; :func:`check_stop` stops it, as KeyboardInterrupt.

    Raising from a signal handler lands wherever the main thread is, C code
    included, where a KeyboardInterrupt can surface as a SystemError (seen in
    NumPy's dtype lookup). Here the first signal only records itself (and says so
    on stderr); the long-running loops call :func:`check_stop` between chunks.
    A second signal raises at once. A stop asked for after the last check is
    raised when the block ends. A nested block is part of the outer one (it
    neither installs handlers nor raises at its end). Main thread only: elsewhere
    a no-op.
    """
    global _stop
    if _stop is not None:
        yield
        return
    request = _StopRequest()
    with _handling(signums, request.handler) as previous:
        if previous is None:  # not the main thread
            yield
            return
        _stop = request
        try:
            yield
            check_stop()
        finally:
            _stop = None


def check_stop() -> None:
    """Raise KeyboardInterrupt if a signal asked the enclosing :func:`stop_at_safe_points` to stop.

    The request is delivered once: a caller that catches the KeyboardInterrupt and goes on
    is not stopped again by the same signal.
    """
    if _stop is not None and _stop.signum is not None:
        signum, _stop.signum = _stop.signum, None
        raise KeyboardInterrupt(f"signal {signum}")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_json(path: str | os.PathLike, data: Any) -> pathlib.Path:
    """JSON with sorted keys and a trailing newline (stable bytes for the same data)."""
    text = json.dumps(data, indent=2, sort_keys=True, allow_nan=False) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return pathlib.Path(path)


def write_npz(path: str | os.PathLike, arrays: Mapping[str, Any]) -> pathlib.Path:
    """Uncompressed .npz of named arrays (np.load reads it back)."""
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()})
    return pathlib.Path(path)


class FolderBusyError(RunFolderError):
    """Another process holds the run folder's lock."""


LOCK_NAME = ".carx-jax.lock"
_held: dict[str, tuple[int, int]] = {}  # folder -> (fd, depth) held by this process


@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike):
    """Hold ``folder``'s lock file exclusively for the block (re-entrant in one process).

    An advisory ``flock`` on ``<folder>/.carx-jax.lock``: a second process asking for
    it is refused at once with :class:`FolderBusyError`, naming the holder. The
    kernel drops the lock when its holder exits in any way (even ``kill -9``), so a
    crashed run never leaves the folder locked. Where ``flock`` does not exist
    (Windows) the block runs unlocked.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    folder = pathlib.Path(folder)
    key = str(folder.resolve())
    if key in _held:
        fd, depth = _held[key]
        _held[key] = (fd, depth + 1)
        try:
            yield
        finally:
            fd, depth = _held[key]
            _held[key] = (fd, depth - 1)
        return
    _make_folder(folder)
    path = folder / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as err:
        raise WriteError(f"cannot create the lock file {path}: {err.strerror or err}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = _holder(fd)
        os.close(fd)
        raise FolderBusyError(
            f"{folder} is in use by another carx-jax run ({holder}); wait for it to finish or use another folder"
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}, since {time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode(), 0)
    _held[key] = (fd, 1)
    try:
        yield
    finally:
        fd, depth = _held.pop(key)
        os.close(fd)  # releases the lock


def _holder(fd: int) -> str:
    """The lock file's text: who holds it, as :func:`folder_lock` wrote it."""
    return os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown"


def folder_holder(folder: str | os.PathLike) -> str | None:
    """Who holds ``folder``'s lock (the lock file's text), or None when nobody does."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return None
    path = pathlib.Path(folder) / LOCK_NAME
    if str(pathlib.Path(folder).resolve()) in _held or not path.is_file():
        return None
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return _holder(fd)
    finally:
        os.close(fd)
    return None


def remove_stale_temporaries(folder: str | os.PathLike) -> int:
    """Delete the temporary files an interrupted :func:`atomic_path` left in ``folder``
    (call only while holding its :func:`folder_lock`); returns how many."""
    count = 0
    for tmp in pathlib.Path(folder).glob(".*.tmp"):
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
            count += 1
    return count
