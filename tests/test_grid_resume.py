"""A training killed inside the grid resumes from its last checkpoint and ends with the uninterrupted weights."""

from __future__ import annotations

import csv
import json
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import Future
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import pytest
import torch

from trajbackdoor.experiments.recipes import dataset_node, expand_recipe, filter_runs, get_scale, train_node
from trajbackdoor.experiments.registry import NODE_FILE
from trajbackdoor.experiments.runner import CACHE_DIR, run_grid
from trajbackdoor.experiments.status import grid_status
from trajbackdoor.experiments.tasks import NodeSpec, execute_node, node_dir, node_done, partial_dir, read_node

#: run one node in a child process (the grid's isolated training), from a spec given as JSON
CHILD = """
import json, sys
from trajbackdoor.experiments.tasks import NodeSpec, execute_node
raw = json.loads(sys.argv[1])
deps = {k: tuple(v) for k, v in raw["deps"].items()}
execute_node(NodeSpec(raw["kind"], raw["key"], raw["config"], deps), sys.argv[2])
"""


def _epochs_logged(run: Path) -> int:
    log = run / "log.csv"
    if not log.exists():
        return 0
    with log.open() as f:
        return sum(1 for _ in csv.DictReader(f))


def _kill_after_an_epoch(spec: NodeSpec, cache: Path, run: Path) -> int:
    """Run ``spec`` in a child process, SIGKILL it once ``run`` has checkpointed an epoch; the epochs it had."""
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, json.dumps(asdict(spec)), str(cache)], start_new_session=True
    )
    deadline = time.monotonic() + 300
    while _epochs_logged(run) < 1:  # kill once an epoch is checkpointed, before the last
        assert child.poll() is None, "the training finished before it could be killed"
        assert time.monotonic() < deadline, "no epoch finished in time"
        time.sleep(0.05)
    child.send_signal(signal.SIGKILL)
    child.wait(timeout=30)
    return _epochs_logged(run)


@pytest.mark.slow
def test_a_killed_training_node_resumes_mid_run_to_the_same_weights(tmp_path: Path) -> None:
    tiny = get_scale("tiny")
    scale = replace(tiny, train={**tiny.train, "epochs": 4, "limit_train_samples": 1024})
    data, train = dataset_node(scale), train_node(scale, dataset_node(scale), 1)
    killed_cache, straight_cache = tmp_path / "killed", tmp_path / "straight"
    execute_node(data.spec(), str(killed_cache))
    shutil.copytree(node_dir(killed_cache, "dataset", data.key), node_dir(straight_cache, "dataset", data.key))

    partial_run = partial_dir(node_dir(killed_cache, "train", train.key)) / "run"
    killed_at = _kill_after_an_epoch(train.spec(), killed_cache, partial_run)
    assert 1 <= killed_at < 4 and not node_done(killed_cache, "train", train.key)

    execute_node(train.spec(), str(killed_cache))  # the next attempt continues the kept run
    execute_node(train.spec(), str(straight_cache))
    resumed = node_dir(killed_cache, "train", train.key) / "run"
    straight = node_dir(straight_cache, "train", train.key) / "run"
    assert not partial_dir(node_dir(killed_cache, "train", train.key)).exists()
    assert _epochs_logged(resumed) == 4
    a = torch.load(resumed / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    b = torch.load(straight / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    with (resumed / "log.csv").open() as f, (straight / "log.csv").open() as g:
        assert [r["val_minADE_1"] for r in csv.DictReader(f)] == [r["val_minADE_1"] for r in csv.DictReader(g)]


@pytest.mark.slow
def test_a_killed_defense_control_resumes_its_retraining_to_the_same_weights(tmp_path: Path) -> None:
    """A retraining defense's control (a random removal, retrained: half an hour at the long scale) killed mid-
    training continues its kept run (``kinds.TRAINING_DIR``) and ends as an uninterrupted one: weights and row."""
    from trajbackdoor.defenses.leaderboard import CONTROL_SUFFIX
    from trajbackdoor.experiments.kinds import TRAINING_DIR

    tiny = get_scale("tiny")
    scale = replace(tiny, train={**tiny.train, "epochs": 2, "limit_train_samples": 1024})  # killed after epoch 1
    runs = expand_recipe("leaderboard", scale)
    control_run = next(r for r in runs if r.axes["defense"] == f"spectral{CONTROL_SUFFIX}")
    control = control_run.node
    killed_cache, straight_cache = tmp_path / "killed" / CACHE_DIR, tmp_path / "straight" / CACHE_DIR
    for node in control.walk():  # its inputs: the data, the backdoored model, the defense and its retraining
        if node.key != control.key:
            execute_node(node.spec(), str(killed_cache))
            shutil.copytree(node_dir(killed_cache, node.kind, node.key), node_dir(straight_cache, node.kind, node.key))

    partial = partial_dir(node_dir(killed_cache, "defense-control", control.key))
    killed_at = _kill_after_an_epoch(control.spec(), killed_cache, partial / TRAINING_DIR)
    assert killed_at == 1 and not node_done(killed_cache, "defense-control", control.key)
    # the status counts the control in progress, its retraining's epochs done (a control costs its defense's time)
    (status,) = [k for k in grid_status([control_run], tmp_path / "killed").kinds if k.kind == "defense-control"]
    defense_s = read_node(killed_cache, "defense", control.deps["defense"].key)["elapsed_s"]
    assert status.in_progress == 1 and status.left_s == pytest.approx((1 - killed_at / 2) * defense_s)

    resumed_record = execute_node(control.spec(), str(killed_cache))  # the next attempt continues the kept run
    straight_record = execute_node(control.spec(), str(straight_cache))
    assert not partial.exists()
    resumed = node_dir(killed_cache, "defense-control", control.key) / "control" / "retrained-run"
    straight = node_dir(straight_cache, "defense-control", control.key) / "control" / "retrained-run"
    assert _epochs_logged(resumed) == 2 and not (resumed.parent.parent / TRAINING_DIR).exists()
    a = torch.load(resumed / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    b = torch.load(straight / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    timing = {"seconds", "train_seconds"}
    row, expected = (r["result"]["blocks"]["leaderboard"] for r in (resumed_record, straight_record))
    assert {k: v for k, v in row.items() if k not in timing} == {k: v for k, v in expected.items() if k not in timing}


class _RecordingExecutor:
    """One slot; completes every node at once (an empty result filed in the cache, as a worker files
    its record) and records the order of submission.

    Only the runner's scheduling is under test here: what the nodes compute is tested above and in
    test_experiments.py.
    """

    slots = 1

    def __init__(self) -> None:
        self.submitted: list[tuple[str, str]] = []

    def submit(self, spec: NodeSpec, cache: str) -> Future[dict[str, Any]]:
        self.submitted.append((spec.kind, spec.key))
        record = {"kind": spec.kind, "key": spec.key, "config": spec.config, "result": {}, "code_version": "test"}
        final = node_dir(Path(cache), spec.kind, spec.key)
        final.mkdir(parents=True, exist_ok=True)
        (final / NODE_FILE).write_text(json.dumps(record))
        future: Future[dict[str, Any]] = Future()
        future.set_result(record)
        return future

    def close(self) -> None:
        pass


def test_a_resumed_grid_finishes_its_started_trainings_before_new_ones(tmp_path: Path) -> None:
    runs = filter_runs(expand_recipe("composite", "tiny"), {"response": "brake"})
    fresh = _RecordingExecutor()
    run_grid(runs, tmp_path / "fresh", fresh, progress=False)
    fresh_trainings = [key for kind, key in fresh.submitted if kind == "train"]
    assert len(fresh_trainings) >= 2
    last = fresh_trainings[-1]  # the training a grid with nothing started submits last

    # A grid killed while that training ran: its inputs (dataset, poisoned sets) done, its partial kept.
    cache = tmp_path / "killed" / CACHE_DIR
    for kind in ("dataset", "poison"):
        shutil.copytree(tmp_path / "fresh" / CACHE_DIR / kind, cache / kind)
    partial_dir(node_dir(cache, "train", last)).mkdir(parents=True)
    resumed = _RecordingExecutor()
    run_grid(runs, tmp_path / "killed", resumed, progress=False)
    resumed_trainings = [key for kind, key in resumed.submitted if kind == "train"]
    assert resumed_trainings[0] == last
    assert sorted(resumed_trainings) == sorted(fresh_trainings)
    assert not {kind for kind, _ in resumed.submitted} & {"dataset", "poison"}
