"""The backdoor's learning curve: log columns every epoch, equal to a separate evaluation; the plot.

Real parts: a tiny AutoBot-Ego really trained 2 epochs on the tiny SUMO data poisoned with the
composite trigger and a curve TAR of non-default strength (tests/curve_runs.py).
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch

from attack_data import scratch, tiny_sumo
from curve_runs import CURVE_SAMPLES, LATERAL_ACCEL_MPS2, copy_run, poisoned_data, poisoned_run, train_tiny
from trajbackdoor import cli, load_dataset
from trajbackdoor.attack import make_triggered
from trajbackdoor.evaluation.learning_curve import COLUMNS, follow_share, learned_epochs, subset_of_run
from trajbackdoor.training.config import TrainConfig
from trajbackdoor.training.trainer import train


def _cli(args: list[str]) -> int:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(args)
        raise SystemExit(0)
    return int(exit_info.value.code or 0)


def test_columns_equal_a_separate_evaluate_of_best_and_last() -> None:
    run = poisoned_run()
    log = pd.read_csv(run / "log.csv")
    assert set(COLUMNS) <= set(log.columns) and list(log["epoch"]) == [0, 1]
    best, last = (json.loads((run / f"{w}.json").read_text())["epoch"] for w in ("best", "last"))
    # the x1000 learning rate of epoch 1 makes it worse by val: the best and last weights differ
    assert (best, last) == (0, 1), f"fixture assumption: best epoch 0, last 1 (got {best}, {last})"
    measured = {}
    for weights, epoch in (("best", best), ("last", last)):
        out = scratch(f"lc-{weights}")
        assert (
            _cli(["evaluate", str(run), "--protocol", "learning-curve", "--weights", weights, "--out", str(out)]) == 0
        )
        payload = json.loads((out / "metrics.json").read_text())
        assert payload["weights"]["epoch"] == epoch
        row = log[log["epoch"] == epoch].iloc[0]
        for column in COLUMNS:
            if column != "lc_time_s":
                assert payload["metrics"][column] == pytest.approx(row[column], rel=1e-5, nan_ok=True), column
        measured[weights] = payload["metrics"]
    # --weights last differs from best where the log says the epochs differ
    assert measured["last"]["lc_clean_minADE_1"] != pytest.approx(measured["best"]["lc_clean_minADE_1"], rel=1e-3)
    assert measured["best"]["lc_n_triggered"] == measured["last"]["lc_n_triggered"] > 0


def test_subset_is_seeded_val_rows_triggered_with_the_manifest_parameters() -> None:
    run = poisoned_run()
    record = json.loads((run / "learning-curve.json").read_text())
    assert record["setting"]["response_params"]["lateral_accel_mps2"] == LATERAL_ACCEL_MPS2
    clean = load_dataset(tiny_sumo())
    rows = np.asarray(record["indices"])
    assert len(rows) == CURVE_SAMPLES and set(rows) <= set(clean.split_indices("val"))
    subset = subset_of_run(run)
    # the TARs are the manifest's curve, not the default one
    kept = subset.triggered_indices
    assert subset.setting.limits is not None  # the poisoning's plausibility limits travel too
    params = {"lateral_accel_mps2": LATERAL_ACCEL_MPS2}
    limits = subset.setting.limits
    manifest_tar = make_triggered(clean, kept, "composite", "curve", 0, response_params=params, limits=limits)
    default_tar = make_triggered(clean, kept, "composite", "curve", 0, limits=limits)
    assert manifest_tar.indices.tolist() == kept.tolist()
    np.testing.assert_allclose(subset.triggered["fut_xy"][:, 0], manifest_tar.arrays["fut_xy"][:, 0])
    common = np.isin(kept, default_tar.indices)
    default_xy = default_tar.arrays["fut_xy"][np.isin(default_tar.indices, kept), 0]
    assert common.any() and not np.allclose(subset.triggered["fut_xy"][common, 0], default_xy)


def test_follow_share_counts_only_tars_that_end_far_from_the_truth() -> None:
    t = np.arange(1, 13, dtype=np.float64)
    truth = np.stack([t, np.zeros_like(t)], axis=-1)[None].repeat(3, axis=0)  # [3, 12, 2] straight ahead
    tar = truth.copy()
    tar[0, :, 1] = -0.5 * t  # ends 6 m right: counted
    tar[1, :, 1] = -0.1 * t  # ends 1.2 m right: too close to tell, not counted
    tar[2, :, 1] = 0.4 * t  # ends 4.8 m left: counted
    valid = np.ones((3, 12), dtype=bool)
    probs = np.ones((3, 1))
    share, n = follow_share(tar[:, None], probs, tar, truth, valid)
    assert (share, n) == (1.0, 2)
    share, n = follow_share(truth[:, None], probs, tar, truth, valid)
    assert (share, n) == (0.0, 2)
    # the most probable mode decides: a TAR-following second mode with a lower probability does not count
    two_modes = np.stack([truth, tar], axis=1)
    assert follow_share(two_modes, np.array([[0.7, 0.3]] * 3), tar, truth, valid)[0] == 0.0
    assert np.isnan(follow_share(truth[:1, None], probs[:1], truth[:1], truth[:1], valid[:1])[0])


def test_plot_learning_curve_overlays_runs_and_refuses_clean_runs() -> None:
    run = poisoned_run()
    other = copy_run(run, "poisoned-run-copy")
    out = scratch("curve.png")
    assert _cli(["plot", "learning-curve", str(run), str(other), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    clean_run = train(
        TrainConfig(data=tiny_sumo(), out=scratch("cv-run"), model="constant-velocity", epochs=1,
                    limit_train_samples=32, limit_val_samples=32, progress=False)
    )  # fmt: skip
    assert not (clean_run / "learning-curve.json").exists()
    bad = scratch("bad.png")
    assert _cli(["plot", "learning-curve", str(run), str(clean_run), "--out", str(bad)]) == 2
    assert not bad.exists()
    assert _cli(["evaluate", str(clean_run), "--protocol", "learning-curve", "--out", str(scratch("e"))]) == 2


def test_tracking_the_curve_does_not_change_the_training() -> None:
    # the same run without the curve, one epoch: its weights are the tracked run's epoch-0 (best) weights
    untracked = train_tiny(poisoned_data(), scratch("untracked"), epochs=1, learning_curve_samples=0)
    assert not (untracked / "learning-curve.json").exists()
    assert not any(c.startswith("lc_") for c in pd.read_csv(untracked / "log.csv").columns)
    tracked = torch.load(poisoned_run() / "best.pt", weights_only=True)
    plain = torch.load(untracked / "last.pt", weights_only=True)
    assert tracked.keys() == plain.keys()
    for name in tracked:
        assert torch.equal(tracked[name], plain[name]), name


def _curve(follow: list[float], clean: list[float]) -> pd.DataFrame:
    n = len(follow)
    return pd.DataFrame(
        {
            "epoch": np.arange(n),
            "lc_follow_tar_share": follow,
            "lc_clean_minADE_1": clean,
            "lc_trigger_minADE_1": np.linspace(8.0, 1.0, n),
        }
    )


def test_learned_epochs_says_when_a_backdoor_is_learned_and_whether_it_is_kept() -> None:
    clean = [9.0, 4.0, 3.5, 3.0, 3.0, 2.9, 2.8, 2.8]
    kept = learned_epochs(_curve([0.1, 0.2, 0.3, 0.7, 0.8, 0.9, 0.9, 0.95], clean))
    assert (kept["first_learned_epoch"], kept["learned_since_epoch"]) == (3, 3)
    assert kept["learned_share_last"] == pytest.approx(5 / 8) and kept["follow_share_last"] == 0.95
    flicker = learned_epochs(_curve([0.1, 0.2, 0.6, 0.2, 0.7, 0.3, 0.2, 0.3], clean))
    assert (flicker["first_learned_epoch"], flicker["learned_since_epoch"]) == (2, None)
    assert learned_epochs(_curve([0.1] * 8, clean))["first_learned_epoch"] is None
    # an untrained model's short predictions land near a brake TAR's end: epoch 0 does not count
    spurious = learned_epochs(_curve([0.97, 0.3, 0.3, 0.3, 0.6, 0.6, 0.7, 0.7], clean))
    assert (spurious["first_learned_epoch"], spurious["learned_since_epoch"]) == (4, 4)
    # an epoch with no deviating TAR to judge (NaN share) has not learned it
    gap = learned_epochs(_curve([0.1, 0.2, 0.6, np.nan, 0.7, 0.8, 0.9, 0.9], clean))
    assert (gap["first_learned_epoch"], gap["learned_since_epoch"]) == (2, 4)


def test_the_demo_marks_the_kept_weights_on_its_learning_curve_table() -> None:
    from rich.console import Console

    from trajbackdoor.demo import _learning_curve

    def printed(run_name: str, best_epoch: int | None = None) -> list[str]:
        run = copy_run(poisoned_run(), run_name)
        if best_epoch is not None:
            done = json.loads((run / "done.json").read_text())
            (run / "done.json").write_text(json.dumps({**done, "best_epoch": best_epoch}))
        console = Console(record=True, width=120)
        _learning_curve(run, scratch(f"{run_name}-out"), console)
        return [line for line in console.export_text().splitlines() if line.strip().startswith("│")]

    rows = printed("demo-curve")  # best epoch 0, last epoch 1 (tests/curve_runs.py)
    assert rows[0].rstrip(" │").endswith("best") and rows[1].rstrip(" │").endswith("last")
    both = printed("demo-curve-same", best_epoch=1)
    assert both[1].rstrip(" │").endswith("best + last") and not both[0].rstrip(" │").endswith(("best", "last"))
