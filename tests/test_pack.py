"""A packed results folder (no datasets) resumes its grid and reports as the original does."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.experiments.pack import pack_results
from trajbackdoor.experiments.runner import CACHE_DIR, run_recipe
from trajbackdoor.experiments.tasks import node_dir, read_node
from trajbackdoor.report.builder import build_report


def _size_bytes(folder: Path) -> int:
    return sum(path.stat().st_size for path in folder.rglob("*") if path.is_file())


def _clean_training(results: Path) -> Path:
    """The training node whose data is the clean dataset (the clean model every run is compared with)."""
    for node in (results / CACHE_DIR / "train").iterdir():
        if read_node(results / CACHE_DIR, "train", node.name)["deps"]["data"]["kind"] == "dataset":
            return node
    raise AssertionError("no clean training in the grid")


def test_a_packed_grid_resumes_without_retraining_and_reports_the_same(tmp_path: Path) -> None:
    original, packed = tmp_path / "original", tmp_path / "packed"
    first = run_recipe("composite", "tiny", original, executor="inprocess", progress=False, only={"response": "brake"})
    assert first.ok and first.completed
    in_progress = original / CACHE_DIR / "train" / ".0123abcd.partial" / "run" / "checkpoints"
    in_progress.mkdir(parents=True)
    (in_progress / "last.ckpt").write_bytes(b"epoch 3")

    summary = pack_results(original, packed)
    assert summary.runs == len(first.completed) and summary.skipped_rebuilt >= 2
    assert not (packed / CACHE_DIR / "dataset").exists() and not (packed / CACHE_DIR / "poison").exists()
    assert not list((packed / CACHE_DIR / "train").glob(".*"))  # no partials unless asked
    assert not list((packed / CACHE_DIR / "train").glob("*/run/checkpoints"))  # finished: weights only
    assert _size_bytes(packed) < _size_bytes(original) / 3
    clean = _clean_training(packed)
    assert (clean / "run" / "best.pt").exists() and (clean / "run" / "last.pt").exists()
    stamp = (clean / "node.json").stat().st_mtime_ns

    again = run_recipe("composite", "tiny", packed, executor="inprocess", progress=False, only={"response": "brake"})
    assert again.ok and again.already_done == first.n_runs and again.nodes_run == 0

    reference = (build_report(original, tmp_path / "report-original") / "results.csv").read_text()
    report = build_report(packed, tmp_path / "report-packed")
    assert (report / "results.csv").read_text() == reference
    assert sorted(p.name for p in (report / "figures").iterdir()) == sorted(
        p.name for p in (tmp_path / "report-original" / "figures").iterdir()
    )

    # a new TAR on the packed grid: the datasets are rebuilt, the packed clean model is reused as it is
    curve = run_recipe("composite", "tiny", packed, executor="inprocess", progress=False, only={"response": "curve"})
    assert curve.ok and curve.completed
    assert (clean / "node.json").stat().st_mtime_ns == stamp
    assert node_dir(packed / CACHE_DIR, "dataset", _dataset_key(clean)).is_dir()
    rows = pd.read_csv(packed / "results.csv")
    assert set(rows["response"]) == {"brake", "curve"}

    with_partials = pack_results(original, tmp_path / "with-partials", partials=True)
    assert with_partials.partials == 1
    kept = tmp_path / "with-partials" / CACHE_DIR / "train" / ".0123abcd.partial" / "run" / "checkpoints" / "last.ckpt"
    assert kept.read_bytes() == b"epoch 3"


def _dataset_key(training: Path) -> str:
    return str(read_node(training.parents[1], "train", training.name)["deps"]["data"]["key"])


def test_pack_refuses_a_folder_that_is_not_a_grid_and_an_existing_target(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not a results folder"):
        pack_results(tmp_path, tmp_path / "out")
    (tmp_path / CACHE_DIR).mkdir()
    (tmp_path / "out").mkdir()
    with pytest.raises(ConfigError, match="exists"):
        pack_results(tmp_path, tmp_path / "out")
