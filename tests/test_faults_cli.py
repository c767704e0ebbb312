"""Issue 28 through the ``trajbackdoor`` command in a subprocess: locks, signals, one-line refusals.

Real processes: two of them racing for a lock, real signals sent to a real process tree (and a check
that no process it started is left). The fault matrix is docs/fault-matrix.md.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from attack_data import tiny_sumo
from trajbackdoor.core.lock import LOCK_FILE
from trajbackdoor.core.processes import alive, descendants

EXE = Path(sys.executable).with_name("trajbackdoor")
#: a small, slow-enough training: the other process or the signal finds it running
LONG_TRAIN = [
    "--modes",
    "1",
    "--epochs",
    "500",
    "--limit-train",
    "16",
    "--limit-val",
    "8",
    "--learning-curve-samples",
    "0",
    "--no-progress",
]


def _run(args: list[str], timeout_s: float = 120, **kwargs: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(EXE), *args], capture_output=True, text=True, timeout=timeout_s, **kwargs)  # type: ignore[call-overload]


def _one_line_error(result: subprocess.CompletedProcess[str]) -> str:
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stderr
    return lines[0]


def _wait_for(condition: Callable[[], bool], process: subprocess.Popen[str], what: str, timeout_s: float = 90) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


@contextmanager
def _started(args: list[str]) -> Iterator[subprocess.Popen[str]]:
    process = subprocess.Popen(
        [str(EXE), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        yield process
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


def _checkpointed(run: Path) -> bool:
    return (run / "checkpoints" / "last.ckpt").exists()


def _epochs_done(run: Path) -> int:
    log = run / "log.csv"
    return max(0, len(log.read_text().splitlines()) - 1) if log.exists() else 0


# ------------------------------------------------------------------------------ locks


def test_second_writer_of_a_run_is_refused_naming_the_holder(tmp_path: Path) -> None:
    run = tmp_path / "run"
    with _started(["train", "--data", str(tiny_sumo()), "--out", str(run), *LONG_TRAIN]) as first:
        _wait_for(lambda: _checkpointed(run), first, "the first epoch")
        second = _run(["train", "--resume", "--out", str(run), "--epochs", "600"])
        line = _one_line_error(second)
        assert f"in use by process {first.pid}" in line and str(run) in line
        assert first.poll() is None  # the holder trains on
    # the holder is gone (killed, so by a crash): the lock went with it, nothing stale
    assert (run / LOCK_FILE).exists()
    resumed = _run(["train", "--resume", "--out", str(run), "--epochs", str(_epochs_done(run) + 1), "--no-progress"])
    assert resumed.returncode == 0, resumed.stderr


def test_second_experiment_run_on_one_folder_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "results"
    args = ["experiment", "run", "demo", "--scale", "tiny", "--out", str(out), "--executor", "inprocess"]
    with _started(args) as first:
        _wait_for(lambda: (out / LOCK_FILE).exists() and bool((out / LOCK_FILE).read_text().strip()), first, "lock")
        line = _one_line_error(_run(args))
        assert f"in use by process {first.pid}" in line and "results folder" in line
        assert ".partial" not in line


# ------------------------------------------------------------------------------ signals


def test_ctrl_c_during_train_exits_130_and_says_so(tmp_path: Path) -> None:
    run = tmp_path / "run"
    with _started(["train", "--data", str(tiny_sumo()), "--out", str(run), *LONG_TRAIN]) as process:
        _wait_for(lambda: _checkpointed(run), process, "the first epoch")
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    assert (run / "checkpoints" / "last.ckpt").exists()  # resumable


def _training_grandchild(pid: int) -> list[int]:
    """The node processes (``-m trajbackdoor.experiments.tasks``) under ``pid``."""
    found = []
    for child in descendants(pid):
        try:
            if b"trajbackdoor.experiments.tasks" in Path(f"/proc/{child}/cmdline").read_bytes():
                found.append(child)
        except OSError:
            pass
    return found


def test_sigterm_to_a_grid_stops_every_worker_and_leaves_resumable_state(tmp_path: Path) -> None:
    out = tmp_path / "results"
    args = ["experiment", "run", "demo", "--scale", "tiny", "--out", str(out), "--jobs", "2"]
    with _started(args) as process:
        partials = out / "_cache" / "train"
        started = lambda: bool(_training_grandchild(process.pid)) and any(partials.glob(".*.partial/run/config.yaml"))  # noqa: E731
        _wait_for(started, process, "a training node", timeout_s=180)
        tree = descendants(process.pid)
        assert len(tree) >= 3  # two pool workers and a training process (at least)
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=60)
        deadline = time.monotonic() + 15
        while any(alive(pid) for pid in tree) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = [pid for pid in tree if alive(pid)]
    assert not left, f"processes left running: {left}"
    assert process.returncode == 143, stderr
    assert "terminated" in stderr and "Traceback" not in stderr
    assert list((out / "_cache" / "train").glob(".*.partial"))  # the training resumes from there


def test_sigterm_during_train_exits_143_and_leaves_a_resumable_run(tmp_path: Path) -> None:
    run = tmp_path / "run"
    with _started(["train", "--data", str(tiny_sumo()), "--out", str(run), *LONG_TRAIN]) as process:
        _wait_for(lambda: _checkpointed(run), process, "the first epoch")
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=60)
    assert process.returncode == 143, stderr
    assert "terminated" in stderr and "Traceback" not in stderr
    resumed = _run(["train", "--resume", "--out", str(run), "--epochs", str(_epochs_done(run) + 1), "--no-progress"])
    assert resumed.returncode == 0, resumed.stderr
