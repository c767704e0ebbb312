"""A trained run moved to another machine: evaluated from its own record with a clean dataset alone (issue 28)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml

from defense_data import defense_setup, single_thread
from trajbackdoor.cli.app import main

__all__ = ["defense_setup", "single_thread"]  # fixtures


def moved_copy(run: Path, where: Path, keep_record: bool = True) -> Path:
    """A copy of ``run`` whose config names a training-data path that does not exist here."""
    moved = where / "moved-run"
    shutil.copytree(run, moved)
    config = yaml.safe_load((moved / "config.yaml").read_text())
    config["data"] = "/nonexistent/machine-that-trained-it/dataset"
    (moved / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    if not keep_record:
        (moved / "attack.json").unlink()
    return moved


def evaluate(*args: str) -> int:
    try:
        main(["evaluate", *args])
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


def test_a_moved_run_is_evaluated_with_the_clean_data_alone(
    defense_setup: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = moved_copy(defense_setup["autobot_run"], tmp_path)
    assert (run / "attack.json").exists()  # recorded at train time
    out = tmp_path / "eval"
    code = evaluate(str(run), "--data", str(defense_setup["clean"]), "--protocol", "backdoor", "--limit", "40",
                    "--out", str(out))  # fmt: skip
    assert code == 0, capsys.readouterr().err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["ratio"] == pytest.approx(0.1) and metrics["trigger"] == "composite"  # from the run's record
    assert metrics["blocks"]["trigger"]["n_samples"] > 0


def test_an_old_moved_run_asks_for_its_training_data_and_takes_it(
    defense_setup: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = moved_copy(defense_setup["autobot_run"], tmp_path, keep_record=False)
    common = ["--data", str(defense_setup["clean"]), "--protocol", "backdoor", "--limit", "40"]
    code = evaluate(str(run), *common, "--out", str(tmp_path / "refused"))
    err = capsys.readouterr().err
    assert code == 2 and "--training-data" in err and "not on this machine" in err
    assert not (tmp_path / "refused").exists()  # nothing written
    code = evaluate(str(run), *common, "--training-data", str(defense_setup["poisoned"]), "--out", str(tmp_path / "ok"))
    assert code == 0, capsys.readouterr().err
    assert json.loads((tmp_path / "ok" / "metrics.json").read_text())["ratio"] == pytest.approx(0.1)
    # another dataset than the one the run was trained on is refused when the run records which it was
    recorded = moved_copy(defense_setup["autobot_run"], tmp_path / "again")
    code = evaluate(
        str(recorded), *common, "--training-data", str(defense_setup["clean"]), "--out", str(tmp_path / "x")
    )
    assert code == 2 and "fingerprints differ" in capsys.readouterr().err
