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
from trajbackdoor.training import TrainConfig, load_run, predict, train

TINY_MODEL = {"d_model": 16, "heads": 2, "map_heads": 2, "ff": 32, "encoder_blocks": 1}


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
    assert _cli([*base, "--out", str(scratch("x"))]) == 2  # no --trigger / --response
    assert _cli([*base, "--trigger", "nope", "--response", "curve", "--out", str(scratch("y"))]) == 2
    assert _cli([*base, "--trigger", "composite", "--response", "curve", "--out", str(out)]) == 2  # exists


def test_tiny_demo_end_to_end(capsys: pytest.CaptureFixture[str]) -> None:
    out = scratch("demo")
    assert _cli(["demo", "--scale", "tiny", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    for heading in ("clean model vs constant velocity", "attack protocol", "offroad on val", "clustering on val"):
        assert heading in printed
    assert (out / "report" / "report.html").stat().st_size > 10_000
    assert (out / "scene-poisoned.png").exists()
    assert json.loads((out / "eval" / "constant-velocity" / "metrics.json").read_text())["metrics"]["minADE_1"] > 0
