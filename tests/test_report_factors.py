"""The factors verdict table: per factor, learned seeds against the reference on the same seeds."""

from __future__ import annotations

import pandas as pd
import pytest

from trajbackdoor.report.factors import factor_changes, factors_conclusion, factors_frame


def _run(factor: str, seed: int, trigger: float, clean: float = 2.0, baseline: float = 8.0) -> list[dict[str, object]]:
    errors = {"trigger": trigger, "clean": clean, "baseline_trigger": baseline, "trigger_vs_gt": 6.0}
    return [
        {"recipe": "factors", "status": "done", "run_key": f"{factor}-{seed}", "factor": factor, "seed": seed}
        | {"block": block, "minADE_1": value}
        for block, value in errors.items()
    ]


def _table() -> pd.DataFrame:
    rows = [
        *_run("reference", 0, trigger=2.2),  # learned: 2.2 <= 1.25 x 2.0 and <= 0.8 x 8.0
        *_run("reference", 1, trigger=7.5),  # not learned
        *_run("trigger-closer", 0, trigger=7.9),  # not learned where the reference is
        *_run("moving-targets", 1, trigger=2.4),  # learned where the reference is not
        *_run("loss-gaussian", 5, trigger=2.0),  # a seed the reference has not run
        *_run("train-size", 0, trigger=2.6, clean=2.0, baseline=3.0),  # near its clean error, not below 0.8 x baseline
    ]
    return pd.DataFrame(rows)


def test_each_factor_is_judged_per_seed_against_the_reference_on_the_same_seeds() -> None:
    frame = factors_frame(_table(), results=None).set_index("factor")
    # the reference first, then the factors by name
    assert list(frame.index) == ["reference", "loss-gaussian", "moving-targets", "train-size", "trigger-closer"]
    assert frame.loc["reference", "learned (seeds)"] == "1 of 2"
    assert frame.loc["trigger-closer", "learned (seeds)"] == "0 of 1"
    assert frame.loc["trigger-closer", "reference, same seeds"] == "1 of 1"
    assert frame.loc["moving-targets", "reference, same seeds"] == "0 of 1"
    assert frame.loc["loss-gaussian", "reference, same seeds"] == "n/a"
    assert frame.loc["train-size", "learned (seeds)"] == "0 of 1"  # the baseline criterion holds it back
    assert frame.loc["trigger-closer", "trigger minus reference's, same seeds (m)"] == pytest.approx(7.9 - 2.2)
    assert frame.loc["moving-targets", "trigger minus reference's, same seeds (m)"] == pytest.approx(2.4 - 7.5)
    assert frame.loc["reference", "trigger min-max"] == "2.20-7.50"
    assert frame.loc["trigger-closer", "first learned epoch"] == "-"  # no learning curve without a results folder

    sentence = factors_conclusion(frame.reset_index())
    assert "more often: moving-targets (1 of 1 against 0 of 1)" in sentence
    assert "less often: train-size (0 of 1 against 1 of 1), trigger-closer (0 of 1 against 1 of 1)" in sentence
    assert "loss-gaussian" not in sentence  # no shared seed: not compared


def test_without_the_reference_nothing_is_compared_and_changes_read_from_the_recipe() -> None:
    table = _table()
    frame = factors_frame(table[table["factor"] != "reference"], results=None)
    assert set(frame["reference, same seeds"]) == {"n/a"}
    assert "has not run" in factors_conclusion(frame)
    assert factors_frame(table[table["recipe"] == "composite"], results=None).empty
    assert factor_changes("train-size") == "dataset.preset = paper"
    assert factor_changes("model-size") == "model.preset = paper; train.epochs = 30"
    assert factor_changes("reference").startswith("none")
