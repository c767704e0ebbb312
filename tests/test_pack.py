"""A packed results folder (no datasets) resumes its grid and reports as the original does."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pandas as pd
import pytest

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.experiments.pack import PACKED_FILE, pack_results, require_weights
from trajbackdoor.experiments.runner import CACHE_DIR, GridSummary, run_recipe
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


@pytest.fixture(scope="module")
def brake_grid(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, GridSummary]:
    """The tiny composite grid of the brake TAR (trained once for this module; the tests pack copies of it)."""
    original = tmp_path_factory.mktemp("grid") / "original"
    first = run_recipe("composite", "tiny", original, executor="inprocess", progress=False, only={"response": "brake"})
    assert first.ok and first.completed
    return original, first


@pytest.mark.slow
def test_a_packed_grid_resumes_without_retraining_and_reports_the_same(
    tmp_path: Path, brake_grid: tuple[Path, GridSummary]
) -> None:
    original, first = brake_grid
    packed = tmp_path / "packed"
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
    # by default what later grids read: the poisoned models' best weights (with a record of what was left
    # out), the clean model's best and last (every later grid's 0 % run evaluates it again)
    poisoned = sorted(t for t in (packed / CACHE_DIR / "train").iterdir() if t != clean)
    assert poisoned and all((t / "run" / "best.pt").exists() and not (t / "run" / "last.pt").exists() for t in poisoned)
    assert all('"run/last.pt"' in (t / PACKED_FILE).read_text() for t in poisoned)
    assert summary.dropped_weights == len(poisoned) and summary.dropped_bytes > 0
    assert (clean / "run" / "last.pt").exists() and not (clean / PACKED_FILE).exists()
    assert max(p.stat().st_size for p in packed.rglob("*") if p.is_file()) <= 1.5e6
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

    with_partials = pack_results(original, tmp_path / "with-partials", partials=True, weights=("best", "last"))
    assert with_partials.partials == 1 and with_partials.dropped_weights == 0
    kept = tmp_path / "with-partials" / CACHE_DIR / "train" / ".0123abcd.partial" / "run" / "checkpoints" / "last.ckpt"
    assert kept.read_bytes() == b"epoch 3"
    assert not list((tmp_path / "with-partials").rglob(PACKED_FILE))
    assert (_clean_training(tmp_path / "with-partials") / "run" / "last.pt").exists()


def _rerun_one_protocol(results: Path) -> tuple[str, str]:
    """Forget the protocol node of one poisoned run (and its record), as a later grid with a new evaluation would
    ask for one; returns the run's key and the removed record's text."""
    for record in sorted(results.glob("composite/*/result.json")):
        text = record.read_text()
        values = json.loads(text)
        if float(values["axes"]["ratio"]) == 0.0:
            continue
        kind, key = str(values["node"]).split("/")
        shutil.rmtree(results / CACHE_DIR / kind / key)
        record.unlink()
        return record.parent.name, text
    raise AssertionError("no poisoned run")


def test_a_protocol_on_a_training_packed_without_last_weights_is_a_clear_error(
    tmp_path: Path, brake_grid: tuple[Path, GridSummary]
) -> None:
    original, _ = brake_grid
    only = {"response": "brake"}
    best_only, both = tmp_path / "best-only", tmp_path / "both"
    pack_results(original, best_only)
    pack_results(original, both, weights=("best", "last"))

    key, _ = _rerun_one_protocol(best_only)
    again = run_recipe("composite", "tiny", best_only, executor="inprocess", progress=False, only=only)
    assert not again.ok and set(again.failed) == {key}
    assert "last.pt left out when this results folder was packed" in again.failed[key]
    assert "--weights best,last" in again.failed[key]
    assert not (best_only / "composite" / key / "result.json").exists()  # no result without its @last blocks

    key, before = _rerun_one_protocol(both)
    again = run_recipe("composite", "tiny", both, executor="inprocess", progress=False, only=only)
    assert again.ok and again.nodes_run >= 1
    after = json.loads((both / "composite" / key / "result.json").read_text())["result"]["blocks"]
    assert after == json.loads(before)["result"]["blocks"]  # the same numbers, @last blocks included
    assert any(name.endswith("@last") for name in after)


def test_the_size_guard_refuses_large_files_unless_lifted(tmp_path: Path) -> None:
    results = tmp_path / "results"
    checkpoint = results / CACHE_DIR / "train" / ".0123abcd.partial" / "run" / "checkpoints" / "last.ckpt"
    checkpoint.parent.mkdir(parents=True)
    checkpoint.write_bytes(b"\0" * 2_000_000)  # a training in progress: weights and optimizer state
    assert pack_results(results, tmp_path / "no-partials").partials == 0  # left out by default: no refusal
    with pytest.raises(ConfigError, match=r"1 file\(s\) over the pack's limit of 1.5 MB: .*last\.ckpt \(2\.00 MB\)"):
        pack_results(results, tmp_path / "refused", partials=True)
    assert not (tmp_path / "refused").exists()  # refused before anything is written
    assert pack_results(results, tmp_path / "lifted", partials=True, max_file_mb=None).partials == 1
    assert pack_results(results, tmp_path / "larger", partials=True, max_file_mb=2.5).partials == 1
    # a finished training whose weights are over the limit (a larger model): refused, or left out when asked
    big = results / CACHE_DIR / "train" / "00ff00ff00ff00ff"
    (big / "run").mkdir(parents=True)
    (big / "node.json").write_text("{}")
    (big / "run" / "best.pt").write_bytes(b"\0" * 2_000_000)
    (big / "run" / "log.csv").write_text("epoch\n0\n")
    with pytest.raises(ConfigError, match=r"best\.pt \(2\.00 MB\).*--drop-large-weights"):
        pack_results(results, tmp_path / "refused-big")
    dropped = pack_results(results, tmp_path / "dropped-big", drop_large_weights=True)
    packed_big = tmp_path / "dropped-big" / CACHE_DIR / "train" / big.name
    assert dropped.dropped_weights == 1 and dropped.dropped_bytes == 2_000_000
    assert (packed_big / "run" / "log.csv").exists() and not (packed_big / "run" / "best.pt").exists()
    assert json.loads((packed_big / PACKED_FILE).read_text())["dropped"] == ["run/best.pt"]
    with pytest.raises(ConfigError, match=r"best\.pt left out when this results folder was packed"):
        require_weights(packed_big / "run", ("best",))
    with pytest.raises(ConfigError, match="unknown weights"):
        pack_results(results, tmp_path / "bad", weights=("final",))
    # a finished retraining defense: its retrained run (checkpoint, weights) is read by nothing later, left out
    defense = results / CACHE_DIR / "defense" / "0a0b0c0d0e0f0a0b"
    retrained = defense / "defense" / "retrained-run"
    (retrained / "checkpoints").mkdir(parents=True)
    (defense / "node.json").write_text("{}")
    (retrained / "checkpoints" / "last.ckpt").write_bytes(b"\0" * 3_000_000)
    (retrained / "best.pt").write_bytes(b"\0" * 1000)
    (defense / "defense" / "report.json").write_text("{}")
    packed = pack_results(results, tmp_path / "defense", drop_large_weights=True)
    packed_defense = tmp_path / "defense" / CACHE_DIR / "defense" / defense.name
    assert packed.dropped_model_files == 2
    assert (packed_defense / "defense" / "report.json").exists()
    assert not (packed_defense / "defense" / "retrained-run").exists()


def _file_bytes(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_an_update_adds_what_an_earlier_pack_lacks_and_keeps_what_it_has(
    tmp_path: Path, brake_grid: tuple[Path, GridSummary]
) -> None:
    """A grid packed between sittings: the second sitting's pack adds its new nodes to the first's and
    leaves the nodes the first had as they were; the result equals a pack made anew."""
    original, _ = brake_grid
    fresh = tmp_path / "fresh"
    pack_results(original, fresh)
    earlier = tmp_path / "earlier"
    shutil.copytree(fresh, earlier)
    # the first sitting's pack lacks a poisoned model and a protocol, and has an older table
    clean = _clean_training(earlier)
    poisoned = next(t for t in sorted((earlier / CACHE_DIR / "train").iterdir()) if t != clean)
    assert (poisoned / PACKED_FILE).exists()  # the update has to write its record of the weights left out
    shutil.rmtree(poisoned)
    shutil.rmtree(sorted((earlier / CACHE_DIR / "protocol").iterdir())[0])
    (earlier / "results.csv").write_text("the first sitting's table\n")
    # a node the pack has is not rewritten (a file only it holds survives), and a training in progress that
    # the first pack held is removed now that it is finished
    (clean / "only-in-the-pack").write_text("kept")
    os.utime(clean / "node.json", ns=(1_000_000_000, 1_000_000_000))  # a copy over it would change it
    stale_partial = clean.parent / f".{clean.name}.partial"
    stale_partial.mkdir()
    n_finished = sum(1 for _ in fresh.glob(f"{CACHE_DIR}/*/*/node.json"))

    summary = pack_results(original, earlier, update=True)

    assert summary.nodes == {"train": 1, "protocol": 1} and summary.kept_existing == n_finished - 2
    assert summary.dropped_weights == 1
    assert (clean / "only-in-the-pack").read_text() == "kept"
    assert (clean / "node.json").stat().st_mtime_ns == 1_000_000_000
    (clean / "only-in-the-pack").unlink()
    assert not stale_partial.exists() and not list(earlier.glob(".update-*"))
    assert _file_bytes(earlier) == _file_bytes(fresh)
    again = pack_results(original, earlier, update=True)  # nothing new: nothing written but the records
    assert again.nodes == {} and again.kept_existing == n_finished and _file_bytes(earlier) == _file_bytes(fresh)


def _dataset_key(training: Path) -> str:
    return str(read_node(training.parents[1], "train", training.name)["deps"]["data"]["key"])


def test_pack_refuses_a_folder_that_is_not_a_grid_and_an_existing_target(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not a results folder"):
        pack_results(tmp_path, tmp_path / "out")
    (tmp_path / CACHE_DIR).mkdir()
    (tmp_path / "out").mkdir()
    with pytest.raises(ConfigError, match="exists"):
        pack_results(tmp_path, tmp_path / "out")
    with pytest.raises(ConfigError, match="not a pack to update"):
        pack_results(tmp_path, tmp_path / "out", update=True)


def test_the_pack_command_guards_the_size_and_parses_the_weights(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from trajbackdoor.cli.app import main

    results = tmp_path / "results"
    checkpoint = results / CACHE_DIR / "train" / ".0123abcd.partial" / "run" / "checkpoints" / "last.ckpt"
    checkpoint.parent.mkdir(parents=True)
    checkpoint.write_bytes(b"\0" * 2_000_000)
    pack = ["experiment", "pack", str(results), "--partials"]
    with pytest.raises(SystemExit) as refused:
        main([*pack, "--out", str(tmp_path / "a")])
    assert refused.value.code == 2 and "over the pack's limit of 1.5 MB" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    main([*pack, "--out", str(tmp_path / "b"), "--no-size-limit", "--weights", "none"])
    assert "1 trainings in progress" in " ".join(capsys.readouterr().out.split())  # rich wraps lines
    assert (tmp_path / "b" / CACHE_DIR / "train" / ".0123abcd.partial").is_dir()
    with pytest.raises(SystemExit) as bad:
        main([*pack, "--out", str(tmp_path / "c"), "--no-size-limit", "--weights", "x"])
    assert bad.value.code == 2 and "unknown weights x" in capsys.readouterr().err


def test_a_training_packed_without_its_record_gets_it_from_its_data_node(
    tmp_path: Path, brake_grid: tuple[Path, GridSummary]
) -> None:
    """Trainings of grids run before runs recorded their data get ``attack.json`` while the datasets are still here."""
    from trajbackdoor.training.attack_record import ATTACK_FILE, training_attack_setting

    original, _ = brake_grid
    copy = tmp_path / "old-style"
    shutil.copytree(original, copy)
    trainings = sorted((copy / CACHE_DIR / "train").glob(f"*/run/{ATTACK_FILE}"))
    assert trainings  # the grid's own trainings recorded it at train time ...
    for record in trainings:
        record.unlink()  # ... runs of older grids did not
    summary = pack_results(copy, tmp_path / "packed")
    assert summary.recorded_attacks == len(trainings)
    packed_runs = sorted((tmp_path / "packed" / CACHE_DIR / "train").glob("*/run"))
    settings = [training_attack_setting(run) for run in packed_runs]
    poisoned = [s for s in settings if s is not None]
    assert poisoned and all((s.trigger, s.response) == ("composite", "brake") for s in poisoned)
    assert len(settings) - len(poisoned) == 1  # the clean model: trained on clean data
