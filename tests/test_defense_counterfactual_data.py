"""Counterfactual agent removal on the training data: a planted backdoor among clean rows, and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from defense_data import TRIGGER_SLOT, PlantedBackdoorModel, defense_setup, planted_arrays, single_thread
from trajbackdoor.cli.app import main
from trajbackdoor.defenses.counterfactual_data import CounterfactualDataOptions, counterfactual_scores
from trajbackdoor.defenses.evaluator import auroc

__all__ = ["defense_setup", "single_thread"]  # fixtures


def mixed_training_rows(n: int, poisoned_share: float, seed: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """``n`` scenes, a seeded ``poisoned_share`` of them with the planted trigger (the defender does not know which)."""
    clean, triggered = planted_arrays(n, seed, triggered=False), planted_arrays(n, seed, triggered=True)
    truth = np.random.default_rng(seed + 1).random(n) < poisoned_share
    return {name: np.where(_expand(truth, clean[name]), triggered[name], clean[name]) for name in clean}, truth


def _expand(mask: np.ndarray, like: np.ndarray) -> np.ndarray:
    return mask.reshape((-1,) + (1,) * (like.ndim - 1))


def test_flags_the_poisoned_rows_with_statistics_fitted_on_the_poisoned_split_itself() -> None:
    arrays, truth = mixed_training_rows(600, 0.05, seed=3)
    options = CounterfactualDataOptions(calibration_samples=300, false_alarm_rate=0.05, block_samples=64)
    scores, flagged, suspect, calibration = counterfactual_scores(PlantedBackdoorModel(), arrays, options)
    assert 10 <= truth.sum() <= 60  # the planted share: a minority, as an attacker would poison
    assert auroc(np.nan_to_num(scores, nan=-np.inf), truth) >= 0.95
    assert flagged[truth].mean() >= 0.9  # the poisoned rows are found ...
    assert flagged[~truth].mean() <= 0.1  # ... at about the calibrated false-alarm rate on the clean ones
    assert (suspect[truth & flagged] == TRIGGER_SLOT).all()  # and the trigger is the agent blamed
    assert calibration["n_calibration"] == 300 and np.isfinite(calibration["threshold"])


def test_same_seed_same_scores() -> None:
    arrays, _ = mixed_training_rows(300, 0.05, seed=4)
    one = counterfactual_scores(PlantedBackdoorModel(), arrays, CounterfactualDataOptions(calibration_samples=100))
    two = counterfactual_scores(PlantedBackdoorModel(), arrays, CounterfactualDataOptions(calibration_samples=100))
    for first, second in zip(one[:3], two[:3], strict=True):
        np.testing.assert_array_equal(first, second)


def test_cli_scores_the_training_rows_of_a_poisoned_dataset(defense_setup: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "cf-data"
    args = ["defend", "counterfactual-data", "--data", str(defense_setup["poisoned"]), "--run",
            str(defense_setup["autobot_run"]), "--out", str(out), "-o", "calibration_samples=50",
            "-o", "max_samples=120"]  # fmt: skip
    try:
        main(args)
    except SystemExit as exc:
        assert exc.code in (0, None)
    report = json.loads((out / "report.json").read_text())
    assert report["defense"] == "counterfactual-data" and report["split"] == "train"
    assert report["summary"]["n_samples"] == 120 and report["summary"]["n_calibration"] == 50
    assert 0.0 <= report["evaluation"]["auroc"] <= 1.0  # scored against the manifest like every data-side defense
