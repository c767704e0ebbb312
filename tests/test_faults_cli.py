"""Issue 28 through the ``trajbackdoor`` command in a subprocess: locks, signals, one-line refusals.

Real processes: two of them racing for a lock, real signals sent to a real process tree (and a check
that no process it started is left). The fault matrix is docs/fault-matrix.md.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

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


@pytest.mark.slow  # a tiny grid up to its first training node (about a minute on 2 busy cores)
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


@pytest.mark.slow  # a tiny grid up to its first training node (about a minute on 2 busy cores)
def test_sigkill_to_a_grid_still_leaves_no_worker(tmp_path: Path) -> None:
    """SIGKILL cannot be caught: the workers and their training processes end with their parent by themselves."""
    out = tmp_path / "results"
    args = ["experiment", "run", "demo", "--scale", "tiny", "--out", str(out), "--jobs", "2"]
    with _started(args) as process:
        partials = out / "_cache" / "train"
        started = lambda: bool(_training_grandchild(process.pid)) and any(partials.glob(".*.partial/run/config.yaml"))  # noqa: E731
        _wait_for(started, process, "a training node", timeout_s=180)
        tree = descendants(process.pid)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
        deadline = time.monotonic() + 30
        while any(alive(pid) for pid in tree) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = [pid for pid in tree if alive(pid)]
        for pid in left:  # do not leave them to the machine
            os.kill(pid, signal.SIGKILL)
    assert not left, f"processes left running: {left}"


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


# ------------------------------------------------------------------------------ one line and status 2


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A one-epoch run of the tiny SUMO data, trained once for the module (copy it before changing it)."""
    run = tmp_path_factory.mktemp("faults") / "run"
    args = ["train", "--data", str(tiny_sumo()), "--out", str(run), "--modes", "1", "--epochs", "1"]
    result = _run([*args, "--limit-train", "16", "--limit-val", "8", "--learning-curve-samples", "0", "--no-progress"])
    assert result.returncode == 0, result.stderr
    return run


def _copy(run: Path, to: Path) -> Path:
    shutil.copytree(run, to)
    return to


def _files(folder: Path) -> dict[str, bytes]:
    """Every file's bytes but the lock file's (which holds the PID of the last process that locked the run)."""
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.name != LOCK_FILE)
    return {str(p.relative_to(folder)): p.read_bytes() for p in files}


@pytest.mark.parametrize(
    ("options", "named"),
    [
        (["--devices", "abc"], "'abc'"),
        (["--devices", "0"], "--devices 0"),
        (["--accelerator", "tpu"], "'tpu'"),
        (["--epochs", "0"], "epochs"),
    ],
    ids=["devices-abc", "devices-0", "accelerator-tpu", "epochs-0"],
)
def test_bad_train_options_are_one_line_and_make_no_run_folder(options: list[str], named: str, tmp_path: Path) -> None:
    run = tmp_path / "run"
    line = _one_line_error(_run(["train", "--data", str(tiny_sumo()), "--out", str(run), "--modes", "1", *options]))
    assert named in line
    assert not run.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", ["train", "experiment"])
def test_out_under_a_file_is_one_line(command: str, tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("x")
    out = tmp_path / "afile" / "sub"
    if command == "train":
        args = ["train", "--data", str(tiny_sumo()), "--out", str(out), "--modes", "1", "--epochs", "1"]
    else:
        args = ["experiment", "run", "demo", "--scale", "tiny", "--out", str(out), "--executor", "inprocess"]
    line = _one_line_error(_run(args))
    assert "is a file" in line or "Not a directory" in line
    assert (tmp_path / "afile").read_text() == "x"


def test_resume_from_a_truncated_checkpoint_is_one_line(trained_run: Path, tmp_path: Path) -> None:
    run = _copy(trained_run, tmp_path / "run")
    last = run / "checkpoints" / "last.ckpt"
    last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])
    before = _files(run)
    line = _one_line_error(_run(["train", "--resume", "--out", str(run), "--epochs", "2"]))
    assert str(last) in line and "truncated or corrupt" in line
    assert _files(run) == before  # nothing written


def test_resume_with_a_garbage_log_is_one_line(trained_run: Path, tmp_path: Path) -> None:
    run = _copy(trained_run, tmp_path / "run")
    (run / "log.csv").write_bytes(b"\x00\xff garbage\n\x01,2,3\n")
    before = _files(run)
    line = _one_line_error(_run(["train", "--resume", "--out", str(run), "--epochs", "2"]))
    assert "log.csv" in line and "not a training log" in line
    assert _files(run) == before


def test_a_refused_checkpoint_gives_our_line_not_torchs_advice(trained_run: Path, tmp_path: Path) -> None:
    """A checkpoint holding a Python object other than tensors (it could run code when unpickled)."""
    import torch

    run = _copy(trained_run, tmp_path / "run")
    torch.save({"state": subprocess.CompletedProcess(["x"], 0)}, run / "checkpoints" / "last.ckpt")
    result = _run(["train", "--resume", "--out", str(run), "--epochs", "2"])
    line = _one_line_error(result)
    assert "refused" in line and "CompletedProcess" in line
    assert "weights_only=False" not in result.stderr


def test_plot_learning_curve_on_a_garbage_log_is_one_line(trained_run: Path, tmp_path: Path) -> None:
    run = _copy(trained_run, tmp_path / "run")
    (run / "log.csv").write_bytes(b"epoch,lc_trigger_minADE_1\n\xff\xfe\x00garbage\n")
    line = _one_line_error(_run(["plot", "learning-curve", str(run), "--out", str(tmp_path / "curve.png")]))
    assert "log.csv: not a training log" in line
    assert not (tmp_path / "curve.png").exists()


def _results_with_record(tmp_path: Path, text: str) -> Path:
    results = tmp_path / "results"
    (results / "demo" / "abc123").mkdir(parents=True)
    (results / "demo" / "abc123" / "result.json").write_text(text)
    return results


@pytest.mark.parametrize(
    "text", ['{"recipe": "demo", "run_k', '["a", "list"]', '{"recipe": "demo", "run_key": 3, "axes": {}, "result": {}}']
)
def test_report_on_a_corrupt_or_wrongly_typed_result_is_one_line(text: str, tmp_path: Path) -> None:
    results = _results_with_record(tmp_path, text)
    line = _one_line_error(_run(["report", str(results), "--out", str(tmp_path / "report")]))
    assert "result.json" in line
    assert not (tmp_path / "report").exists()


def test_experiment_run_on_a_corrupt_result_is_refused_before_any_work(tmp_path: Path) -> None:
    results = _results_with_record(tmp_path, "{not json")
    args = ["experiment", "run", "demo", "--scale", "tiny", "--out", str(results), "--executor", "inprocess"]
    line = _one_line_error(_run(args))
    assert "result.json" in line
    assert not list((results / "_cache").iterdir())  # no node was run


def test_poison_parameter_out_of_range_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "poisoned"
    args = ["poison", str(tiny_sumo()), "--trigger", "spatial-front", "--response", "brake", "--ratio", "0.1"]
    line = _one_line_error(_run([*args, "--out", str(out), "--trigger-param", "distance_m=1e9"]))
    assert "'distance_m'" in line and "1000000000" in line and "range" in line
    line = _one_line_error(_run([*args, "--out", str(out), "--response-param", "braking_time_s=0.01"]))
    assert "'braking_time_s'" in line
    assert not out.exists()


def test_plot_refuses_to_overwrite_unless_asked(tmp_path: Path) -> None:
    figure = tmp_path / "scene.png"
    figure.write_bytes(b"an earlier figure")
    args = ["plot", "scene", str(tiny_sumo()), "--index", "0", "--out", str(figure)]
    line = _one_line_error(_run(args))
    assert "--overwrite" in line and figure.read_bytes() == b"an earlier figure"
    assert _run([*args, "--overwrite"]).returncode == 0
    assert figure.read_bytes()[:4] == b"\x89PNG"


# ------------------------------------------------------------------------------ output that is not a terminal


def test_piped_tables_print_whole_with_defaults_as_values() -> None:
    plain = {name: value for name, value in os.environ.items() if name != "COLUMNS"}  # no width asked for
    result = _run(["list", "defenses"], env=plain)  # captured: not a terminal
    assert result.returncode == 0, result.stderr
    assert "…" not in result.stdout and "PydanticUndefined" not in result.stdout
    assert "activation-clustering" in result.stdout and "shares=[0, 0.25, 0.5, 0.75, 0.9]" in result.stdout


def test_piped_training_prints_a_line_per_epoch(tmp_path: Path) -> None:
    args = ["train", "--data", str(tiny_sumo()), "--out", str(tmp_path / "run"), "--modes", "1", "--epochs", "2"]
    result = _run([*args, "--limit-train", "16", "--limit-val", "8", "--learning-curve-samples", "0"])
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stdout.splitlines() if line.startswith("epoch ")]
    assert [line.split(":")[0] for line in lines] == ["epoch 1/2", "epoch 2/2"]
    assert "train loss" in lines[0] and "val minADE_5" in lines[0]
