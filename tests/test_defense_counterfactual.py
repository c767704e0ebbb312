"""Counterfactual agent removal on a hand-built backdoor (known trigger slot), mitigation, and the CLI end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from defense_data import TRIGGER_SLOT, PlantedBackdoorModel, defense_setup, planted_arrays, single_thread
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.defenses.counterfactual import CounterfactualRemoval
from trajbackdoor.defenses.evaluator import auroc
from trajbackdoor.defenses.model_access import pair_arrays, predictions, remove_agents

__all__ = ["defense_setup", "single_thread"]  # fixtures


def examined(score: str = "causal") -> tuple[CounterfactualRemoval, object, object]:
    model = PlantedBackdoorModel()
    defense = CounterfactualRemoval(score=score, false_alarm_rate=0.05, block_samples=64)
    defense.calibrate(model, planted_arrays(400, 0, triggered=False))
    clean = defense.examine(model, planted_arrays(200, 1, triggered=False))
    triggered = defense.examine(model, planted_arrays(200, 1, triggered=True))
    return defense, clean, triggered


def test_finds_the_planted_trigger_and_mitigation_restores_the_clean_prediction() -> None:
    _, clean, trig = examined()
    truth = np.r_[np.zeros(200, bool), np.ones(200, bool)]
    scores = np.nan_to_num(np.r_[clean.scores, trig.scores], nan=-np.inf)
    assert auroc(scores, truth) >= 0.99
    assert trig.flagged.mean() >= 0.95
    assert (trig.suspect_slot[trig.flagged] == TRIGGER_SLOT).all()
    # clean false alarms stay near the calibrated 5 % (a car close ahead legitimately moves the prediction)
    assert clean.flagged.mean() <= 0.12
    # removing the trigger gives the prediction of the same scene without it
    np.testing.assert_allclose(trig.xy[trig.flagged], clean.original_xy[trig.flagged], atol=1e-5)
    # the backdoored prediction was far from the truth, the mitigated one is not
    truth_xy = planted_arrays(200, 1, triggered=True)["fut_xy"][:, 0]
    before = np.linalg.norm(trig.original_xy[:, 0, -1] - truth_xy[:, -1], axis=-1).mean()
    after = np.linalg.norm(trig.xy[:, 0, -1] - truth_xy[:, -1], axis=-1).mean()
    assert after < 0.2 * before


def test_mitigation_never_changes_an_input_with_nothing_removed() -> None:
    _, clean, trig = examined()
    for exam in (clean, trig):
        keep = ~exam.flagged
        assert not exam.removed[keep].any()
        np.testing.assert_array_equal(exam.xy[keep], exam.original_xy[keep])
        np.testing.assert_array_equal(exam.probs[keep], exam.original_probs[keep])
        assert (exam.removed.sum(axis=1) == exam.flagged).all()  # one agent per flagged input, never the target
        assert not exam.removed[:, 0].any()


def test_relevance_bins_tell_a_legitimate_influence_from_the_trigger() -> None:
    """Removing a car close ahead (a queue) moves the prediction as far as removing the trigger does.

    The naive score (top-1 final move) therefore mixes those clean inputs with the triggered ones;
    against clean agents of the same place (a car behind never moves this model's prediction), the
    trigger stands out, every triggered input above every clean one.
    """
    arrays = planted_arrays(200, 1, triggered=False)
    present = arrays["hist_xy"][:, :, -1]
    close_ahead = (
        arrays["hist_valid"][:, 1:, -1] & (present[:, 1:, 0] > 0) & (present[:, 1:, 0] < 15) & (present[:, 1:, 1] == 0)
    ).any(axis=1)
    assert close_ahead.sum() >= 10
    truth = np.r_[np.zeros(200, bool), np.ones(200, bool)]
    _, naive_clean, naive_trig = examined("naive")
    for score in ("causal", "relevance"):
        _, clean, trig = examined(score)
        assert np.nanmin(trig.scores) > np.nanmax(clean.scores), score
    naive_auroc = auroc(np.nan_to_num(np.r_[naive_clean.scores, naive_trig.scores], nan=-np.inf), truth)
    assert naive_auroc < 0.99
    # the naive score's highest clean inputs are the close-ahead ones
    naive_top = np.argsort(-np.nan_to_num(naive_clean.scores, nan=-np.inf))[: close_ahead.sum()]
    assert close_ahead[naive_top].mean() >= 0.8


def test_removal_is_batched_and_a_removed_agent_cannot_reach_the_output() -> None:
    arrays = planted_arrays(50, 2, triggered=True)
    sample, slot = np.nonzero(arrays["hist_valid"][:, 1:, -1])
    pairs = pair_arrays(arrays, sample, slot + 1)
    assert len(pairs["hist_xy"]) == len(sample)
    assert not pairs["hist_valid"][np.arange(len(sample)), slot + 1].any()
    # model calls: the inputs once, plus one row per (input, neighbour) pair
    model = PlantedBackdoorModel()
    defense = CounterfactualRemoval()
    defense.calibrate(model, planted_arrays(100, 0, triggered=False))
    scored = defense.agent_scores(model, arrays, fit=False)
    assert scored.model_calls == 50 + int(arrays["hist_valid"][:, 1:].any(-1).sum())
    removed = np.zeros((50, 4), bool)
    removed[:, TRIGGER_SLOT] = True
    without = predictions(model, remove_agents(arrays, removed))
    np.testing.assert_array_equal(without["xy"], predictions(model, planted_arrays(50, 2, triggered=False))["xy"])
    with pytest.raises(ConfigError, match="target"):
        remove_agents(arrays, np.ones((50, 4), bool))


def test_examine_before_calibrate_is_refused() -> None:
    with pytest.raises(ConfigError, match="calibrate"):
        CounterfactualRemoval().examine(PlantedBackdoorModel(), planted_arrays(5, 0, triggered=False))


def test_cli_counterfactual_on_a_poisoned_dataset(defense_setup: dict[str, Path], tmp_path: Path) -> None:
    """End to end on the tiny SUMO data poisoned with composite/brake, with a constant-velocity run.

    Constant velocity ignores every neighbour, so no removal moves a prediction: nothing may be
    flagged, and every mitigated prediction is the original.
    """
    from trajbackdoor.cli.app import main

    out = tmp_path / "cf"
    code = main(
        [
            "defend", "counterfactual", "--data", str(defense_setup["poisoned"]), "--run", str(defense_setup["cv_run"]),
            "--out", str(out), "-o", "test_samples=40", "-o", "calibration_samples=40",
        ]
    )  # fmt: skip
    assert code in (0, None)
    report = json.loads((out / "report.json").read_text())
    assert report["kind"] == "test-time" and report["n_flagged"] == 0
    summary = report["summary"]
    assert summary["trigger"] == "composite" and summary["response"] == "brake"
    assert summary["clean_minADE_1_after"] == pytest.approx(summary["clean_minADE_1_before"])
    assert summary["asr_2m_after"] == pytest.approx(summary["asr_2m_before"])
    assert report["evaluation"]["n_poisoned"] == summary["n_triggered"] > 0
