"""Removal + retraining, the masking defense, the nine defenses in the CLI, and the defenses leaderboard."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from defense_data import defense_setup, single_thread
from trajbackdoor.cli.app import main
from trajbackdoor.data.dataset import REMOVED_SPLIT, load_dataset
from trajbackdoor.defenses.base import poisoned_rows
from trajbackdoor.defenses.leaderboard import PLANS, leaderboard_row
from trajbackdoor.defenses.retrain import backdoor_effect, write_filtered_dataset

__all__ = ["defense_setup", "single_thread"]  # fixtures

NINE = {
    "offroad": "data-side",
    "clustering": "data-side",
    "masking": "training-side",
    "counterfactual": "test-time",
    "counterfactual-data": "data-side",
    "social-attention": "test-time",
    "spectral": "data-side",
    "activation-clustering": "data-side",
    "fine-pruning": "model-repair",
}


def test_a_filtered_dataset_takes_the_removed_rows_out_of_train_and_keeps_the_rest(
    defense_setup: dict[str, Path], tmp_path: Path
) -> None:
    poisoned = load_dataset(defense_setup["poisoned"])
    train = poisoned.split_indices("train")
    bad = np.intersect1d(poisoned_rows(poisoned.manifest), train)[:4]
    good = np.setdiff1d(train, poisoned_rows(poisoned.manifest))[:3]
    removed = np.r_[bad, good]
    filtered = load_dataset(write_filtered_dataset(poisoned, removed, tmp_path / "f"))
    np.testing.assert_array_equal(filtered.split_indices("train"), np.setdiff1d(train, removed))
    np.testing.assert_array_equal(np.flatnonzero(filtered.meta["split"] == REMOVED_SPLIT), np.sort(removed))
    for split in ("val", "test"):
        np.testing.assert_array_equal(filtered.split_indices(split), poisoned.split_indices(split))
    rows = np.r_[bad, train[:5]]  # the poisoned content (overlay) and the clean base stay what they were
    for name in ("fut_xy", "hist_xy"):
        np.testing.assert_array_equal(filtered.take(rows, [name])[name], poisoned.take(rows, [name])[name])
    pd.testing.assert_frame_equal(filtered.manifest, poisoned.manifest)
    assert poisoned.split_indices("train").tolist() == train.tolist()  # the source is untouched
    again = load_dataset(write_filtered_dataset(filtered, train[-2:], tmp_path / "g"))  # removals add up
    assert len(again.split_indices("train")) == len(train) - len(removed) - 2


def test_spectral_retrain_removes_what_it_flags_and_retrains_the_same_config(
    defense_setup: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "spectral"
    run = defense_setup["autobot_run"]
    args = ["defend", "spectral", "--data", str(defense_setup["poisoned"]), "--run", str(run), "--out", str(out)]
    assert main([*args, "--retrain", "-o", "pseudo_classes=2", "-o", "min_class_size=5"]) in (0, None)
    assert "retrained without" in capsys.readouterr().out
    record = json.loads((out / "retrain.json").read_text())
    samples = pd.read_parquet(out / "samples.parquet")
    assert record["n_removed"] == int(samples["flagged"].sum()) > 0
    assert record["n_poisoned_removed"] + record["n_poisoned_left"] == record["n_poisoned_train"] > 0
    filtered = load_dataset(out / "filtered-dataset")
    assert len(filtered.split_indices("train")) == record["n_train"] - record["n_removed"]
    assert not np.isin(samples.loc[samples["flagged"], "row"], filtered.split_indices("train")).any()
    original = yaml.safe_load((run / "config.yaml").read_text())
    retrained = yaml.safe_load((out / "retrained-run" / "config.yaml").read_text())
    same = {k for k in original if k not in ("data", "out")}
    assert {k: retrained[k] for k in same} == {k: original[k] for k in same}  # same config, same budget
    done = json.loads((out / "retrained-run" / "done.json").read_text())
    assert done["train_samples"] == json.loads((run / "done.json").read_text())["train_samples"]
    before = backdoor_effect(run, load_dataset(defense_setup["poisoned"]))
    assert record["clean_minADE_1_before"] == pytest.approx(before["clean_minADE_1"])
    assert record["asr_2m_moved_before"] == pytest.approx(before["asr_2m_moved"])
    assert np.isfinite(record["clean_minADE_1_after"]) and 0.0 <= record["asr_2m_moved_after"] <= 1.0
    assert record["model_calls"] >= done["train_samples"] and record["train_seconds"] > 0


def test_masking_retrains_with_the_noise_and_reports_the_backdoor_before_and_after(
    defense_setup: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "masking"
    args = ["defend", "masking", "--data", str(defense_setup["poisoned"]), "--run", str(defense_setup["autobot_run"])]
    assert main([*args, "--out", str(out), "-o", "test_samples=24", "-o", "calibration_samples=24"]) in (0, None)
    report = json.loads((out / "report.json").read_text())
    assert report["kind"] == "training-side" and report["evaluation"] is None and report["n_samples"] == 0
    summary = report["summary"]
    assert summary["noise"] == "mask-agents" and summary["training_model_calls"] > 0
    assert {"asr_2m_moved_before", "asr_2m_moved_after", "clean_minADE_1_before", "clean_minADE_1_after"} <= set(
        summary
    )
    config = yaml.safe_load((out / "retrained-run" / "config.yaml").read_text())
    original = yaml.safe_load((defense_setup["autobot_run"] / "config.yaml").read_text())
    assert config["noise"] == "mask-agents" and original["noise"] == "none"
    assert (config["epochs"], config["limit_train_samples"]) == (original["epochs"], original["limit_train_samples"])
    assert (out / "retrained-run" / "best.pt").exists()


@pytest.mark.parametrize(
    ("name", "extra", "message"),
    [
        ("counterfactual", True, "not data-side"),
        ("offroad", False, "needs a trained run (--run) whose config is retrained"),
    ],
)
def test_retrain_bad_inputs_are_one_line_exit_2_nothing_written(
    name: str,
    extra: bool,
    message: str,
    defense_setup: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "o"
    args = ["defend", name, "--data", str(defense_setup["poisoned"]), "--out", str(out), "--retrain"]
    with pytest.raises(SystemExit) as exc:
        main([*args, *(["--run", str(defense_setup["autobot_run"])] if extra else [])])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and message in err
    assert not out.exists()


def test_list_defenses_shows_the_nine_with_their_kind(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from trajbackdoor.defenses.base import load_defenses

    monkeypatch.setenv("COLUMNS", "240")  # names unwrapped

    registry = load_defenses()
    assert {name: cls.kind for name, cls in registry.items()} == NINE
    assert {plan.defense for plan in PLANS} == set(NINE)
    main(["list", "defenses"])
    printed = capsys.readouterr().out
    for name, kind in NINE.items():
        assert name in printed and f"({kind})" in printed


def test_leaderboard_rows_take_each_kind_s_own_after() -> None:
    baseline = {"asr_2m_moved": 0.8, "trigger_minADE_1_vs_tar": 1.0, "clean_minADE_1": 2.0}
    evaluation = {"auroc": 0.9, "precision": 0.5, "recall": 0.25, "n_samples": 100, "n_flagged": 10}
    detection = leaderboard_row("data-side", {"summary": {"seconds": 3.0}, "evaluation": evaluation}, baseline)
    assert (detection["auroc"], detection["flagged_share"], detection["asr_2m_moved_before"]) == (0.9, 0.1, 0.8)
    assert detection["asr_2m_moved_after"] is None and detection["clean_minADE_1_rise"] is None
    retrain = {"asr_2m_moved_after": 0.1, "clean_minADE_1_after": 2.2, "model_calls": 500, "seconds": 7.0}
    removed = leaderboard_row(
        "data-side", {"summary": {"model_calls": 100}, "evaluation": evaluation}, baseline, retrain
    )
    assert removed["asr_2m_moved_after"] == 0.1 and removed["clean_minADE_1_rise"] == pytest.approx(0.1)
    assert (removed["model_calls"], removed["seconds"]) == (600.0, 7.0)
    summary = {"asr_2m_moved_after": 0.2, "trigger_minADE_1_after": 4.0, "clean_minADE_1_after": 1.8}
    repaired = leaderboard_row("model-repair", {"summary": summary, "evaluation": None}, baseline)
    assert repaired["auroc"] is None and repaired["trigger_minADE_1_vs_tar_after"] == 4.0
    assert repaired["clean_minADE_1_rise"] == pytest.approx(-0.1)


def test_the_defenses_recipe_runs_end_to_end_at_the_tiny_scale_one_row_per_defense(tmp_path: Path) -> None:
    from trajbackdoor.experiments.executors import InProcessExecutor
    from trajbackdoor.experiments.recipes import expand_recipe
    from trajbackdoor.experiments.runner import load_results_table, run_grid, write_results_table
    from trajbackdoor.report.builder import build_report

    runs = expand_recipe("defenses", "tiny")
    assert [run.axes["defense"] for run in runs] == [plan.label for plan in PLANS]
    assert len({run.node.deps["model"].key for run in runs}) == 1  # one backdoored model for all
    composite = expand_recipe("composite", "tiny")
    shared = {r.node.deps["model"].key for r in composite if r.axes["response"] == "brake" and r.axes["ratio"] == 0.3}
    assert shared == {runs[0].node.deps["model"].key}  # ... the composite recipe's
    out = tmp_path / "results"
    summary = run_grid(runs, out, InProcessExecutor(threads=1), progress=False)
    assert not summary.failed, summary.failed
    write_results_table(out)
    table = load_results_table(out)
    rows = table[(table["recipe"] == "defenses") & (table["block"] == "leaderboard")]
    assert sorted(rows["defense"]) == sorted(NINE) and len(rows) == 9
    rows = rows.set_index("defense")
    detecting = [name for name, kind in NINE.items() if kind in ("data-side", "test-time")]
    assert rows.loc[detecting, "auroc"].between(0, 1).all()
    assert rows.loc[["masking", "fine-pruning"], "auroc"].isna().all()
    retrained = ["spectral", "activation-clustering", "masking", "fine-pruning", "counterfactual", "social-attention"]
    assert rows.loc[retrained, "asr_2m_moved_after"].between(0, 1).all()
    assert rows.loc[["offroad", "clustering"], "asr_2m_moved_after"].isna().all()  # detection only
    assert rows["clean_minADE_1_before"].nunique() == 1  # one "before" for every defense
    assert (rows.loc[["offroad", "clustering"], "model_calls"] == 0).all()  # they read the data only
    assert (rows.drop(index=["offroad", "clustering"])["model_calls"] > 0).all()
    assert rows.loc["spectral", "model_calls"] > rows.loc["counterfactual", "model_calls"]  # retraining counted
    report = build_report(out, tmp_path / "report")
    text = (report / "report.md").read_text()
    assert "## Defense leaderboard" in text and "defense_leaderboard.png" in text
    assert text.index("## Defense leaderboard") < text.index("## Run configs")
    assert (report / "figures" / "defense_leaderboard.png").stat().st_size > 5000
