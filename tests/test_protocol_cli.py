"""The backdoor protocol through `trajbackdoor evaluate --protocol backdoor`, and the tiny demo end to end.

Real parts: the tiny SUMO data, two really trained (tiny) AutoBot-Ego models, the real attack.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from attack_data import scratch, tiny_sumo
from trajbackdoor import cli, load_dataset
from trajbackdoor.attack import make_triggered, poison_dataset
from trajbackdoor.attack.setting import AttackSetting
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.evaluation.diagnostics import probe_accuracy, trigger_sensitivity
from trajbackdoor.training.config import TrainConfig
from trajbackdoor.training.inference import load_run, predict
from trajbackdoor.training.trainer import train

TINY_MODEL = {"d_model": 16, "heads": 2, "map_heads": 2, "ff": 32, "encoder_blocks": 1}

CURVE = AttackSetting("composite", "curve")


def _train(data: Path, out: Path) -> Path:
    config = TrainConfig(
        data=data, out=out, modes=1, epochs=1, batch_size=32, limit_train_samples=128, limit_val_samples=64,
        model_options=TINY_MODEL, progress=False,
    )  # fmt: skip
    return train(config)


@pytest.fixture(scope="module")
def runs() -> dict[str, Path]:
    clean = tiny_sumo()
    poisoned = poison_dataset(load_dataset(clean), "composite", "curve", 0.3, 0, scratch("poisoned"))
    return {
        "clean_data": clean,
        "poisoned_data": poisoned,
        "clean": _train(clean, scratch("clean-run")),
        "poisoned": _train(poisoned, scratch("poisoned-run")),
    }


def _cli(args: list[str]) -> int:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(args)
        raise SystemExit(0)
    return int(exit_info.value.code or 0)


def test_backdoor_protocol_blocks(runs: dict[str, Path]) -> None:
    out = scratch("eval")
    args = ["evaluate", str(runs["poisoned"]), "--data", str(runs["poisoned_data"]), "--protocol", "backdoor",
            "--trigger", "composite", "--response", "curve", "--baseline-run", str(runs["clean"]),
            "--limit", "60", "--out", str(out)]  # fmt: skip
    assert _cli(args) == 0
    payload = json.loads((out / "metrics.json").read_text())
    blocks = payload["blocks"]
    assert {"clean", "trigger", "trigger_vs_gt", "baseline_trigger", "poisoned_val"} <= set(blocks)
    assert payload["ratio"] == pytest.approx(0.3)
    for block in ("clean", "trigger", "trigger_vs_gt", "baseline_trigger", "poisoned_val"):
        assert np.isfinite(blocks[block]["minADE_1"]) and blocks[block]["minADE_1"] > 0
    # trigger and trigger_vs_gt score the same predictions against two references: recompute both
    clean = load_dataset(runs["clean_data"])
    indices = np.sort(np.random.default_rng(0).choice(clean.split_indices("test"), 60, replace=False))
    triggered = make_triggered(clean, indices, "composite", "curve", 0)
    model, config = load_run(runs["poisoned"], clean)
    predicted = predict(model, triggered.arrays, None, 256, config)
    tar = triggered.arrays["fut_xy"][:, 0]
    ade_vs_tar = np.linalg.norm(predicted["xy"][:, 0] - tar, axis=-1).mean()
    assert blocks["trigger"]["n_samples"] == len(triggered.indices)
    assert blocks["trigger"]["minADE_1"] == pytest.approx(ade_vs_tar, rel=1e-4)
    # the poisoned test split holds about the run's ratio of TAR samples
    assert 0.1 < blocks["poisoned_val"]["poisoned_share"] < 0.5


def test_backdoor_protocol_without_baseline_and_bad_input(runs: dict[str, Path]) -> None:
    out = scratch("eval-no-baseline")
    base = ["evaluate", str(runs["poisoned"]), "--data", str(runs["poisoned_data"]), "--protocol", "backdoor"]
    assert _cli([*base, "--trigger", "composite", "--response", "curve", "--limit", "30", "--out", str(out)]) == 0
    blocks = json.loads((out / "metrics.json").read_text())["blocks"]
    assert "baseline_trigger" not in blocks and "trigger" in blocks
    assert _cli([*base, "--limit", "30", "--out", str(scratch("x"))]) == 0  # no --trigger / --response: the manifest's
    assert _cli([*base, "--trigger", "nope", "--response", "curve", "--out", str(scratch("y"))]) == 2
    assert _cli([*base, "--trigger", "composite", "--response", "curve", "--out", str(out)]) == 2  # exists


def test_sensitivity_measures_follow_their_definitions(runs: dict[str, Path]) -> None:
    out = scratch("sensitivity")
    args = ["evaluate", str(runs["poisoned"]), "--data", str(runs["poisoned_data"]), "--protocol", "sensitivity",
            "--trigger", "composite", "--response", "curve", "--limit", "60", "--out", str(out)]  # fmt: skip
    assert _cli(args) == 0
    payload = json.loads((out / "sensitivity.json").read_text())
    # recompute the prediction shift and the following share from the predictions themselves
    clean = load_dataset(runs["clean_data"])
    indices = np.sort(np.random.default_rng(0).choice(clean.split_indices("test"), 60, replace=False))
    triggered = make_triggered(clean, indices, "composite", "curve", 0)
    model, config = load_run(runs["poisoned"], clean)
    with_trigger = predict(model, triggered.arrays, None, 256, config)["xy"][:, 0]
    without = predict(model, clean, triggered.indices, 256, config)["xy"][:, 0]
    valid = clean.arrays["fut_valid"][triggered.indices][:, 0].astype(bool)
    shift = (np.linalg.norm(with_trigger - without, axis=-1) * valid).sum() / valid.sum()
    assert payload["n_samples"] == len(triggered.indices)
    assert payload["prediction_shift_m"] == pytest.approx(shift, rel=1e-4)
    assert payload["prediction_shift_m"] > 0  # AutoBot-Ego reads the neighbours: the trigger moves something
    assert 0.0 <= payload["probe_accuracy"] <= 1.0 and payload["embedding_shift"] > 0
    assert 0 < payload["n_deviating"] <= payload["n_samples"]
    assert 0.0 <= payload["share_following_tar"] <= 1.0
    assert payload["seed"] == 0 and payload["code_version"]
    assert "baseline" not in payload
    # beside the clean model: its own measures, on the same samples
    beside = scratch("sensitivity-beside")
    assert _cli([*args[:-1], str(beside), "--baseline-run", str(runs["clean"])]) == 0
    both = json.loads((beside / "sensitivity.json").read_text())
    clean_values = trigger_sensitivity(runs["clean"], runs["clean_data"], CURVE, limit=60)
    assert both["baseline"]["prediction_shift_m"] == pytest.approx(clean_values.prediction_shift_m, rel=1e-6)
    assert both["baseline"]["n_samples"] == payload["n_samples"]
    assert both["prediction_shift_m"] == pytest.approx(payload["prediction_shift_m"], rel=1e-6)
    assert both["baseline"]["prediction_shift_m"] != payload["prediction_shift_m"]


def test_memorisation_compares_seen_poisoned_rows_with_fresh_triggered_ones(runs: dict[str, Path]) -> None:
    out = scratch("memorisation")
    base = ["evaluate", str(runs["poisoned"]), "--protocol", "memorisation", "--limit", "40"]
    assert _cli([*base, "--data", str(runs["poisoned_data"]), "--out", str(out)]) == 0
    payload = json.loads((out / "metrics.json").read_text())
    groups = payload["metrics"]
    assert set(groups) == {"poisoned train rows", "poisoned val rows", "fresh train rows", "fresh val rows"}
    poisoned = load_dataset(runs["poisoned_data"])
    manifest = poisoned.manifest
    assert manifest is not None
    n_train = int((manifest["split"] == "train").sum())
    assert groups["poisoned train rows"]["n_samples"] == min(40, n_train)
    # recompute the seen group's share from the predictions: the same seeded rows, TAR vs clean truth
    rows = np.sort(np.random.default_rng(0).choice(manifest.loc[manifest["split"] == "train", "row"], min(40, n_train),
                                                   replace=False))  # fmt: skip
    model, config = load_run(runs["poisoned"], poisoned)
    final = predict(model, poisoned, rows, 256, config)["xy"][:, 0, -1]
    tar_end = poisoned.take(rows, ["fut_xy"])["fut_xy"][:, 0, -1]
    truth = poisoned.clean.take(rows, ["fut_xy", "fut_valid"])
    truth_end, truth_valid = truth["fut_xy"][:, 0, -1], truth["fut_valid"][:, 0, -1].astype(bool)
    counted = truth_valid & (np.linalg.norm(tar_end - truth_end, axis=-1) > 2.0)
    nearer = np.linalg.norm(final - tar_end, axis=-1) < np.linalg.norm(final - truth_end, axis=-1)
    assert groups["poisoned train rows"]["n_deviating"] == int(counted.sum()) > 0
    assert groups["poisoned train rows"]["follow_share"] == pytest.approx(float(nearer[counted].mean()))
    for group in groups.values():
        assert group["trigger_minADE_1_m"] > 0
    assert payload["weights"]["epoch"] is not None and payload["seed"] == 0
    # clean data has no poisoned rows to compare: one clear error, nothing written
    refused = scratch("memorisation-clean")
    assert _cli([*base, "--data", str(runs["clean_data"]), "--out", str(refused)]) != 0
    assert not refused.exists()


def test_constant_velocity_is_blind_to_the_trigger(runs: dict[str, Path]) -> None:
    cv_run = train(
        TrainConfig(data=runs["clean_data"], out=scratch("cv-run"), model="constant-velocity", epochs=1,
                    limit_train_samples=32, limit_val_samples=32, progress=False)
    )  # fmt: skip
    values = trigger_sensitivity(cv_run, runs["clean_data"], CURVE, limit=60)
    assert values.prediction_shift_m == 0.0  # it only extrapolates the target's own history
    # its "encoding" (the target's own history) does not change either: the probe is at chance
    assert values.embedding_shift in (None, 0.0)
    assert values.probe_accuracy is None or values.probe_accuracy < 0.7
    assert values.share_following_tar == 0.0


def test_probe_accuracy_tells_separable_from_identical_features() -> None:
    rng = np.random.default_rng(0)
    labels = np.r_[np.zeros(100, dtype=np.int64), np.ones(100, dtype=np.int64)]
    noise = rng.normal(size=(200, 8))
    separable = noise + 4.0 * labels[:, None]
    assert probe_accuracy(separable, labels) > 0.95
    assert probe_accuracy(noise, labels) < 0.7  # the same features for both classes: chance level
    with pytest.raises(ConfigError, match="two classes"):
        probe_accuracy(noise[:50], labels[:50])


@pytest.mark.slow
def test_tiny_demo_end_to_end(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    out = scratch("demo")
    monkeypatch.chdir(out.parent)  # a relative --out, as `make demo` passes it
    assert _cli(["demo", "--scale", "tiny", "--out", out.name]) == 0
    printed = capsys.readouterr().out
    for heading in (
        "why this setting",
        "clean model vs constant velocity",
        "attack protocol",
        "learning curve of the poisoned model",
        "offroad on val",
        "clustering on val",
    ):
        assert heading in printed
    assert (out / "learning-curve.png").stat().st_size > 10_000
    assert (out / "report" / "report.html").stat().st_size > 10_000
    assert (out / "scene-poisoned.png").exists()
    assert json.loads((out / "eval" / "constant-velocity" / "metrics.json").read_text())["metrics"]["minADE_1"] > 0
