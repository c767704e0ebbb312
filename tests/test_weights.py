"""Best and last weights, evaluations keyed by weights, and the attack setting read from the manifest.

Real parts: the tiny poisoned run of tests/curve_runs.py (2 epochs; best epoch 0, last epoch 1),
the real CLI, the real backdoor protocol.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from attack_data import scratch, tiny_sumo
from curve_runs import LATERAL_ACCEL_MPS2, copy_run, poisoned_data, poisoned_run
from trajbackdoor import cli, load_dataset
from trajbackdoor.attack import make_triggered
from trajbackdoor.attack.setting import recorded_setting, resolve_setting
from trajbackdoor.core.errors import ConfigError, ModelError
from trajbackdoor.evaluation.protocols import LAST_SUFFIX, evaluate_backdoor_weights
from trajbackdoor.training.inference import load_run, predict


def _cli(args: list[str]) -> int:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(args)
        raise SystemExit(0)
    return int(exit_info.value.code or 0)


def test_best_and_last_weights_are_the_logged_epochs() -> None:
    run = poisoned_run()
    data = str(poisoned_data())
    epochs = {}
    for weights in ("best", "last"):
        out = scratch(f"eval-{weights}")
        args = ["evaluate", str(run), "--data", data, "--split", "val", "--weights", weights, "--out", str(out)]
        assert _cli(args) == 0
        payload = json.loads((out / "metrics.json").read_text())
        epochs[weights] = payload["weights"]["epoch"]
        assert payload["weights"]["weights"] == weights and len(payload["weights"]["sha256"]) == 64
        assert np.isfinite(payload["metrics"]["minADE_1"])
    assert (epochs["best"], epochs["last"]) == (0, 1)
    best, _ = load_run(run, weights="best")
    last, _ = load_run(run, weights="last")
    pairs = zip(best.state_dict().values(), last.state_dict().values(), strict=True)
    assert any(not np.array_equal(a.numpy(), b.numpy()) for a, b in pairs)


def test_last_weights_missing_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    run = copy_run(poisoned_run(), "best-only")
    (run / "last.pt").unlink()
    with pytest.raises(ModelError, match="only its best weights"):
        load_run(run, weights="last")
    out = scratch("never")
    capsys.readouterr()
    assert _cli(["evaluate", str(run), "--data", str(poisoned_data()), "--weights", "last", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "last.pt" in err
    assert not out.exists()
    assert _cli(["evaluate", str(run), "--data", str(poisoned_data()), "--weights", "worst"]) == 2
    # the standard protocol scores the whole split: --limit is refused rather than ignored
    assert _cli(["evaluate", str(run), "--data", str(poisoned_data()), "--limit", "5", "--out", str(out)]) == 2
    assert not out.exists()


@pytest.mark.slow
def test_reevaluating_after_resume_replaces_stale_metrics_and_config_records_epochs() -> None:
    run = copy_run(poisoned_run(), "resumed")
    data = str(poisoned_data())
    args = ["evaluate", str(run), "--data", data, "--split", "val", "--weights", "last"]
    assert _cli(args) == 0
    first = json.loads((run / "eval-val-last" / "metrics.json").read_text())
    assert first["weights"]["epoch"] == 1
    assert _cli(args) == 2  # the same weights again: kept, unless --overwrite
    assert _cli([*args, "--overwrite"]) == 0
    assert _cli(["train", "--out", str(run), "--resume", "--epochs", "3", "--no-progress"]) == 0
    assert yaml.safe_load((run / "config.yaml").read_text())["epochs"] == 3
    assert _cli(args) == 0  # the old metrics belong to weights the run no longer has: replaced
    second = json.loads((run / "eval-val-last" / "metrics.json").read_text())
    assert second["weights"]["epoch"] == 2 and second["weights"]["sha256"] != first["weights"]["sha256"]
    assert second["metrics"]["minADE_1"] != first["metrics"]["minADE_1"]
    assert not list(run.glob(".eval-val-last*"))  # no leftovers of the replaced folder
    other = scratch("not-an-evaluation")
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    assert _cli([*args, "--out", str(other), "--overwrite"]) == 2  # --overwrite replaces evaluations only
    assert (other / "keep.txt").read_text() == "mine"


def test_backdoor_protocol_reads_the_setting_from_the_manifest() -> None:
    run = poisoned_run()
    out = scratch("backdoor")
    base = ["evaluate", str(run), "--data", str(poisoned_data()), "--protocol", "backdoor", "--limit", "40"]
    assert _cli([*base, "--out", str(out)]) == 0
    payload = json.loads((out / "metrics.json").read_text())
    assert (payload["trigger"], payload["response"]) == ("composite", "curve")
    assert payload["setting"]["response_params"]["lateral_accel_mps2"] == LATERAL_ACCEL_MPS2
    # the trigger block scores the TARs of the manifest's curve, not the default one
    clean = load_dataset(tiny_sumo())
    indices = np.sort(np.random.default_rng(0).choice(clean.split_indices("test"), 40, replace=False))
    limits = resolve_setting(load_dataset(poisoned_data()).info["attack"], "x").limits
    triggered = make_triggered(clean, indices, "composite", "curve", 0, None, None,
                               {"lateral_accel_mps2": LATERAL_ACCEL_MPS2}, limits=limits)  # fmt: skip
    model, config = load_run(run, clean)
    predicted = predict(model, triggered.arrays, None, 256, config)
    ade = np.linalg.norm(predicted["xy"][:, 0] - triggered.arrays["fut_xy"][:, 0], axis=-1).mean()
    assert payload["blocks"]["trigger"]["minADE_1"] == pytest.approx(ade, rel=1e-4)
    # contradicting the manifest is an error, as is a baseline that is the run itself or trained on poison
    other = copy_run(run, "also-poisoned")
    for bad in (["--trigger", "brake", "--response", "brake"], ["--response-param", "lateral_accel_mps2=3.0"],
                ["--baseline-run", str(run)], ["--baseline-run", str(other)]):  # fmt: skip
        never = scratch("never")
        assert _cli([*base, *bad, "--out", str(never)]) == 2, bad
        assert not never.exists()


def test_resolve_setting_overrides_and_mismatches() -> None:
    attack = load_dataset(poisoned_data()).info["attack"]
    setting = resolve_setting(attack, "DATA")
    assert setting.response_params["lateral_accel_mps2"] == LATERAL_ACCEL_MPS2
    assert setting.limits is not None and setting.limits.min_response_deviation_m == 0.0
    same = resolve_setting(attack, "DATA", "composite", "curve", None, {"lateral_accel_mps2": LATERAL_ACCEL_MPS2})
    assert same.response_params == setting.response_params
    with pytest.raises(ConfigError, match=r"DATA.*--response 'brake'.*curve.*--allow-mismatch"):
        resolve_setting(attack, "DATA", response="brake")
    with pytest.raises(ConfigError, match=r"lateral_accel_mps2.*1.25"):
        resolve_setting(attack, "DATA", response_params={"lateral_accel_mps2": 0.5})
    allowed = resolve_setting(attack, "DATA", None, "brake", allow_mismatch=True)
    assert (allowed.trigger, allowed.response, allowed.response_params) == ("composite", "brake", {})
    loose = resolve_setting(attack, "DATA", response_params={"lateral_accel_mps2": 0.5}, allow_mismatch=True)
    assert loose.response_params["lateral_accel_mps2"] == 0.5
    with pytest.raises(ConfigError, match="not a poisoned dataset"):
        resolve_setting(None, "CLEAN")


def test_grid_protocol_scores_best_and_last(tmp_path: Path) -> None:
    run = poisoned_run()
    setting = recorded_setting(load_dataset(poisoned_data()), "composite", "curve")
    assert setting is not None
    blocks = evaluate_backdoor_weights(model_run=run, baseline_run=None, dataset=tiny_sumo(), setting=setting, limit=30)
    for name in ("clean", "trigger", "trigger_vs_gt"):
        assert blocks[name]["weights_epoch"] == 0 and blocks[f"{name}{LAST_SUFFIX}"]["weights_epoch"] == 1
        assert blocks[name]["minADE_1"] != pytest.approx(blocks[f"{name}{LAST_SUFFIX}"]["minADE_1"], rel=1e-3)
    with pytest.raises(ConfigError, match="--response 'brake'"):
        recorded_setting(load_dataset(poisoned_data()), "composite", "brake")
