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
from trajbackdoor.experiments.tasks import NodeSpec, execute_node, node_dir, node_done, partial_dir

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


@pytest.mark.slow
def test_a_killed_training_node_resumes_mid_run_to_the_same_weights(tmp_path: Path) -> None:
    tiny = get_scale("tiny")
    scale = replace(tiny, train={**tiny.train, "epochs": 4, "limit_train_samples": 1024})
    data, train = dataset_node(scale), train_node(scale, dataset_node(scale), 1)
    killed_cache, straight_cache = tmp_path / "killed", tmp_path / "straight"
    execute_node(data.spec(), str(killed_cache))
    shutil.copytree(node_dir(killed_cache, "dataset", data.key), node_dir(straight_cache, "dataset", data.key))

    spec = json.dumps(asdict(train.spec()))
    child = subprocess.Popen([sys.executable, "-c", CHILD, spec, str(killed_cache)], start_new_session=True)
    partial_run = partial_dir(node_dir(killed_cache, "train", train.key)) / "run"
    deadline = time.monotonic() + 300
    while _epochs_logged(partial_run) < 1:  # kill once an epoch is checkpointed, before the last
        assert child.poll() is None, "the training finished before it could be killed"
        assert time.monotonic() < deadline, "no epoch finished in time"
        time.sleep(0.05)
    child.send_signal(signal.SIGKILL)
    child.wait(timeout=30)
    killed_at = _epochs_logged(partial_run)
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
