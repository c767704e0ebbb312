"""The backdoored model with counterfactual agent removal in the loop (issue 30's defended cell)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from defense_data import TRIGGER_SLOT, PlantedBackdoorModel, planted_arrays, single_thread
from trajbackdoor.closed_loop.defended import DefendedPredictor
from trajbackdoor.closed_loop.predictors import ModelPredictor
from trajbackdoor.defenses.counterfactual import CounterfactualRemoval

__all__ = ["single_thread"]  # fixture

REPO = Path(__file__).resolve().parents[1]
BACKDOORED_RUN = REPO / "docs" / "long-report" / "store" / "_cache" / "train" / "d12c17a9c45c30f8" / "run"


def planted_predictors() -> tuple[ModelPredictor, DefendedPredictor]:
    plain = ModelPredictor("backdoored", PlantedBackdoorModel())
    defense = CounterfactualRemoval(false_alarm_rate=0.05, block_samples=64)
    defense.calibrate(plain.model, planted_arrays(400, 0, triggered=False))
    return plain, DefendedPredictor("defended", plain, defense)


def test_defended_predictor_removes_the_trigger_and_leaves_clean_inputs_alone() -> None:
    plain, defended = planted_predictors()
    assert defended.last_flagged is None
    triggered, clean = planted_arrays(100, 1, triggered=True), planted_arrays(100, 1, triggered=False)
    # the backdoor fires without the defense: the triggered prediction is far from the clean one
    assert np.linalg.norm(plain(triggered)[:, -1] - plain(clean)[:, -1], axis=-1).mean() > 10.0
    out = defended(triggered)
    assert out.shape == (100, triggered["fut_xy"].shape[2], 2)
    assert defended.last_flagged is not None and defended.last_flagged.mean() >= 0.95
    # flagged: the prediction of the same scene without the trigger agent
    np.testing.assert_allclose(out[defended.last_flagged], plain(clean)[defended.last_flagged], atol=1e-5)
    exam = defended.defense.examine(plain.model, triggered)
    assert (exam.suspect_slot[exam.flagged] == TRIGGER_SLOT).all()
    # clean inputs: mostly unflagged, and those keep the undefended prediction exactly
    out = defended(clean)
    flagged = defended.last_flagged
    assert flagged.mean() <= 0.12
    np.testing.assert_array_equal(out[~flagged], plain(clean)[~flagged])


def test_defended_episode_through_the_cli_records_the_flags(tmp_path: Path) -> None:
    pytest.importorskip("libsumo")
    if not BACKDOORED_RUN.exists():
        pytest.skip("the long grid's store is not in this checkout")
    from attack_data import tiny_sumo
    from trajbackdoor.cli.app import main

    out = tmp_path / "grid"
    args = ["closed-loop", str(BACKDOORED_RUN), "--episodes", "1", "--first-seed", "20", "--out", str(out)]
    main([*args, "--defense", "counterfactual", "--defense-calibration", str(tiny_sumo())])
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["predictors"] == ["defended"]
    assert manifest["defense"]["name"] == "counterfactual"
    for trigger in ("off", "on"):
        folder = out / "episodes" / f"defended-{trigger}-00020"
        record = json.loads((folder / "result.json").read_text())
        assert record["status"] == "done", record["error"]
        plans = pd.read_csv(folder / "plans.csv")
        assert {"n_flagged", "target_flagged"} <= set(plans.columns)
        assert (plans["n_flagged"] <= plans["n_predicted"]).all()
        assert record["metrics"]["defense_flagged_inputs"] == int(plans["n_flagged"].sum())
        assert record["metrics"]["defense_target_flagged_plans"] == int(plans["target_flagged"].sum())
    results = pd.read_csv(out / "results.csv")
    assert len(results) == 2 and "defense_flagged_plans" in results.columns


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--defense", "magic", "--defense-calibration", "x"], "unknown"),
        (["--defense", "counterfactual"], "needs --defense-calibration"),
        (["--defense-calibration", "x"], "only with --defense"),
    ],
)
def test_bad_defense_options_are_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    from trajbackdoor.cli.app import main

    out = tmp_path / "grid"
    with pytest.raises(SystemExit) as exit_info:
        main(["closed-loop", str(tmp_path / "run"), "--episodes", "1", "--out", str(out), *extra])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
