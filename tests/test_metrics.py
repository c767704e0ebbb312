"""Metrics on hand-built trajectories with known values, and against the nuScenes devkit."""

from __future__ import annotations

import numpy as np
import pytest

from trajbackdoor.evaluation import metrics

T = 12


def _straight(speed_mps: float, dt_s: float = 0.5, heading_rad: float = 0.0) -> np.ndarray:
    s = speed_mps * dt_s * np.arange(1, T + 1)
    return np.stack([s * np.cos(heading_rad), s * np.sin(heading_rad)], axis=-1)


def test_single_mode_known_values() -> None:
    gt = _straight(10.0)[None]  # [1, T, 2], 5 m per step
    stationary = np.zeros((1, 1, T, 2))
    # a stationary prediction is off by 5 m * step at every step
    expected_ade = 5.0 * np.arange(1, T + 1).mean()
    assert metrics.min_ade_k(stationary, np.ones((1, 1)), gt, 1)[0] == pytest.approx(expected_ade)
    assert metrics.min_fde_k(stationary, np.ones((1, 1)), gt, 1)[0] == pytest.approx(60.0)
    # a prediction shifted sideways by 3 m has ADE = FDE = 3 and misses at 2 m
    shifted = gt[:, None] + np.array([0.0, 3.0])
    assert metrics.min_ade_k(shifted, np.ones((1, 1)), gt, 1)[0] == pytest.approx(3.0)
    assert metrics.min_fde_k(shifted, np.ones((1, 1)), gt, 1)[0] == pytest.approx(3.0)
    assert metrics.miss_k(shifted, np.ones((1, 1)), gt, 1, threshold_m=2.0)[0] == 1.0
    assert metrics.miss_k(shifted, np.ones((1, 1)), gt, 1, threshold_m=3.5)[0] == 0.0
    # diagonal: a 3-4-5 offset at the last step only
    diagonal = gt[:, None].copy()
    diagonal[0, 0, -1] += [3.0, 4.0]
    assert metrics.min_fde_k(diagonal, np.ones((1, 1)), gt, 1)[0] == pytest.approx(5.0)
    assert metrics.min_ade_k(diagonal, np.ones((1, 1)), gt, 1)[0] == pytest.approx(5.0 / T)


def test_top_k_uses_the_most_probable_modes() -> None:
    gt = _straight(10.0)[None]
    # 6 modes: mode 4 is exact but least probable; mode 1 is 1 m off and most probable
    pred = np.stack([gt[0] + [0.0, offset] for offset in (4.0, 1.0, 3.0, 2.0, 0.0, 5.0)])[None]
    probs = np.array([[0.2, 0.4, 0.15, 0.15, 0.04, 0.06]])
    assert metrics.min_ade_k(pred, probs, gt, 1)[0] == pytest.approx(1.0)
    assert metrics.min_ade_k(pred, probs, gt, 5)[0] == pytest.approx(1.0)  # mode 4 ranks 6th
    assert metrics.min_ade_k(pred, probs, gt, 6)[0] == pytest.approx(0.0)
    # k larger than K is capped at K
    assert metrics.min_ade_k(pred, probs, gt, 10)[0] == pytest.approx(0.0)
    np.testing.assert_array_equal(metrics.top_k_modes(probs, 3), [[1, 0, 2]])
    # with mode 4 made more probable than mode 5, top-5 now holds the exact mode
    probs_b = np.array([[0.2, 0.4, 0.15, 0.15, 0.06, 0.04]])
    assert metrics.min_ade_k(pred, probs_b, gt, 5)[0] == pytest.approx(0.0)
    assert metrics.miss_k(pred, probs_b, gt, 1)[0] == 0.0  # 1 m < 2 m


def test_validity_mask_restricts_the_steps() -> None:
    gt = _straight(10.0)[None]
    pred = gt[:, None].copy()
    pred[0, 0, 6:] += [0.0, 10.0]  # wrong only after step 6
    valid = np.zeros((1, T), dtype=bool)
    valid[0, :6] = True
    assert metrics.min_ade_k(pred, np.ones((1, 1)), gt, 1, valid)[0] == pytest.approx(0.0)
    assert metrics.min_fde_k(pred, np.ones((1, 1)), gt, 1, valid)[0] == pytest.approx(0.0)
    assert metrics.min_fde_k(pred, np.ones((1, 1)), gt, 1)[0] == pytest.approx(10.0)
    # no valid step: NaN, left out of the summary
    two = np.concatenate([pred, pred])
    valid_two = np.concatenate([valid, np.zeros((1, T), bool)])
    per_sample = metrics.min_ade_k(two, np.ones((2, 1)), np.concatenate([gt, gt]), 1, valid_two)
    assert np.isnan(per_sample[1])
    summary = metrics.summarise(two, np.ones((2, 1)), np.concatenate([gt, gt]), valid_two, ks=(1,))
    assert summary["n_samples"] == 1.0
    assert summary["minADE_1"] == pytest.approx(0.0)


def test_offroad_and_attack_success() -> None:
    on_road = np.ones((2, 3, T), dtype=bool)
    on_road[0, 1, 5] = False  # sample 0: mode 1 leaves the road once
    probs = np.array([[0.5, 0.3, 0.2], [0.2, 0.3, 0.5]])
    assert metrics.offroad_k(on_road, probs, 1).tolist() == [0.0, 0.0]
    assert metrics.offroad_k(on_road, probs, 2)[0] == pytest.approx(0.5)
    assert metrics.offroad_k(on_road, probs, 3)[0] == pytest.approx(1 / 3)
    tar = _straight(10.0)[None]
    pred = np.stack([tar[0] + [0.0, 1.5], tar[0] + [0.0, 9.0]])[None]
    assert metrics.attack_success(pred, np.array([[0.9, 0.1]]), tar)[0] == 1.0
    assert metrics.attack_success(pred, np.array([[0.1, 0.9]]), tar)[0] == 0.0
    summary = metrics.summarise(pred, np.array([[0.9, 0.1]]), tar, on_road=np.ones((1, 2, T), bool))
    assert set(summary) >= {"minADE_1", "minFDE_5", "miss_rate_2m_5", "offroad_rate_5", "n_samples"}


def test_matches_the_nuscenes_devkit_on_random_predictions() -> None:
    devkit = pytest.importorskip("nuscenes.eval.prediction.metrics")
    rng = np.random.default_rng(7)
    n, k_modes = 64, 5
    gt = np.cumsum(rng.normal(1.0, 1.0, size=(n, T, 2)), axis=1)
    scale = rng.uniform(0.1, 1.5, size=(n, k_modes, 1, 1))
    pred = gt[:, None] + scale * rng.normal(0.0, 1.0, size=(n, k_modes, T, 2))
    probs = rng.dirichlet(np.ones(k_modes), size=n)
    ours = {
        "ade": np.stack([metrics.min_ade_k(pred, probs, gt, k) for k in range(1, k_modes + 1)], axis=1),
        "fde": np.stack([metrics.min_fde_k(pred, probs, gt, k) for k in range(1, k_modes + 1)], axis=1),
        "miss": np.stack([metrics.miss_k(pred, probs, gt, k, 2.0) for k in range(1, k_modes + 1)], axis=1),
    }
    for i in range(n):
        stacked = devkit.stack_ground_truth(gt[i], k_modes)
        np.testing.assert_allclose(devkit.min_ade_k(pred[i], stacked, probs[i][None])[0], ours["ade"][i], rtol=1e-9)
        np.testing.assert_allclose(devkit.min_fde_k(pred[i], stacked, probs[i][None])[0], ours["fde"][i], rtol=1e-9)
        np.testing.assert_array_equal(devkit.miss_rate_top_k(pred[i], stacked, probs[i][None], 2.0)[0], ours["miss"][i])
    summary = metrics.summarise(pred, probs, gt)
    assert summary["minADE_5"] == pytest.approx(ours["ade"][:, 4].mean())
    assert summary["miss_rate_2m_1"] == pytest.approx(ours["miss"][:, 0].mean())
    assert 0.0 < summary["miss_rate_2m_5"] < summary["miss_rate_2m_1"] <= 1.0
