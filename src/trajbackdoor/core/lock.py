"""One writer per folder: an OS file lock on ``<folder>/.lock``, held while a command writes there.

Why an OS lock (``fcntl.flock``) and not a PID file: the kernel releases it when the holding process
ends, however it ends (exit, crash, ``kill -9``), so a lock is never stale after a crash by
construction; the holder's PID is written into the file only to name it in the refusal. The lock file
is left in place on exit (removing it would let a process that opened it just before lock a file
nobody else can see). The descriptor is not inherited by child processes (PEP 446), so a worker that
outlives its parent does not keep the folder locked.
"""

from __future__ import annotations

import fcntl
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from trajbackdoor.core.errors import ConfigError

LOCK_FILE = ".lock"


@contextmanager
def folder_lock(folder: str | Path, what: str = "folder") -> Iterator[Path]:
    """Hold the lock of the existing ``folder`` for the block; refuse with :class:`ConfigError` if another
    process holds it (naming its PID). ``what`` names the folder in the message ("run directory", ...)."""
    folder = Path(folder)
    lock_file = folder / LOCK_FILE
    try:
        fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise ConfigError(f"{folder}: cannot create the lock file {lock_file.name} ({exc.strerror})") from exc
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(fd)
        os.close(fd)
        raise ConfigError(
            f"{folder}: {what} is in use by process {holder} (it holds {lock_file}); wait for it to finish, or stop it"
        ) from None
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield lock_file
    finally:
        os.close(fd)  # releases the lock


def _holder(fd: int) -> str:
    """The PID the holder wrote (it may be a moment from writing it: retried briefly)."""
    for _ in range(20):
        text = os.pread(fd, 32, 0).decode(errors="replace").strip()
        if text.isdigit():
            return text
        time.sleep(0.01)
    return "(unknown PID)"
