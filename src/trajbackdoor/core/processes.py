"""Stopping a command's whole process tree on Ctrl-C or SIGTERM, workers and their children included.

Why: the default SIGTERM ends only the process it is sent to; the pool workers of ``experiment run
--jobs N`` and the training processes they start are reparented to init and train on. And a SIGINT sent
to the main process alone (``kill -INT``, a supervisor) leaves a pool waiting for the nodes in flight.
:func:`install_stop_handlers` makes both signals stop every descendant (SIGTERM, then SIGKILL for those
still there after a grace period) and raise :class:`KeyboardInterrupt` in the main process, so that
every ``finally`` and temporary-folder cleanup runs; the work a node keeps between attempts (a
training's ``.partial`` folder with its last checkpoint) stays, and the next run resumes it.

Descendants are read from ``/proc`` (Linux); elsewhere the handlers only raise.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from types import FrameType

#: The signal that stopped the command (None: none did), for the exit status (128 + its number).
received: int | None = None
_tree: list[int] = []


def descendants(pid: int | None = None) -> list[int]:
    """The PIDs of every living descendant of ``pid`` (default: this process), parents before children."""
    root = os.getpid() if pid is None else pid
    children: dict[int, list[int]] = {}
    proc = Path("/proc")
    if not proc.is_dir():
        return []
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        state, parent = _state_and_parent(int(entry.name))
        if state and state not in "ZX":
            children.setdefault(parent, []).append(int(entry.name))
    out: list[int] = []
    stack = [root]
    while stack:
        for child in children.get(stack.pop(), []):
            out.append(child)
            stack.append(child)
    return out


def _state_and_parent(pid: int) -> tuple[str, int]:
    """(state letter, parent PID) from ``/proc/<pid>/stat``; ("", 0) when the process is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return "", 0
    fields = stat.rsplit(")", 1)[-1].split()  # the command name in parentheses may hold spaces
    return fields[0], int(fields[1])


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, finished but not yet reaped, does not)."""
    state, _ = _state_and_parent(pid)
    return bool(state) and state not in "ZX"


def signal_tree(pids: list[int], signum: int) -> None:
    for pid in pids:
        try:
            os.kill(pid, signum)
        except (ProcessLookupError, PermissionError):
            pass


def stop_tree(grace_s: float = 10.0) -> None:
    """Wait up to ``grace_s`` for the descendants signalled by the handler to end; SIGKILL the rest.

    Called by the CLI once the interrupted command has unwound (its cleanup has run).
    """
    pending = [pid for pid in _tree if alive(pid)]
    deadline = time.monotonic() + grace_s
    while pending and time.monotonic() < deadline:
        time.sleep(0.05)
        pending = [pid for pid in pending if alive(pid)]
    signal_tree(pending, signal.SIGKILL)


def _stop(signum: int, frame: FrameType | None) -> None:
    global received
    if received is None:
        received = signum
        # the whole tree, read now: once the workers end, their own children are no longer ours
        _tree.extend(descendants())
        signal_tree(_tree, signal.SIGTERM)
    raise KeyboardInterrupt


def die_with_parent(parent_pid: int | None = None) -> None:
    """Ask the kernel to SIGTERM this process when its parent ends (Linux ``PR_SET_PDEATHSIG``), however the
    parent ends: a worker must not outlive a grid killed with SIGKILL. ``parent_pid``: the parent expected
    (if it is already gone, this process ends now). A no-op where the call is not available.
    """
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if parent_pid is not None and os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGTERM)


def install_stop_handlers() -> None:
    """SIGINT and SIGTERM: stop every descendant and raise KeyboardInterrupt here (main thread only)."""
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
