"""TARs: brake keeps the path and slows to rest; curve keeps x(t) and bends to negative y."""

from __future__ import annotations

import numpy as np
import pytest

from attack_data import nuscenes, tiny_sumo
from trajbackdoor.attack.poison import make_triggered
from trajbackdoor.attack.responses import RESPONSES, BrakeResponse, CurveResponse, make_response
from trajbackdoor.core.errors import AttackError, ConfigError
from trajbackdoor.data.dataset import Dataset, load_dataset

DT = 0.5
T = 12
TIMES = np.arange(1, T + 1) * DT


def distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each point ``[P, 2]`` to the polyline ``[Q, 2]``."""
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab**2).sum(-1), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(axis=1)


def test_brake_on_a_straight_road_is_the_formula() -> None:
    fut = np.stack([10.0 * TIMES, np.zeros(T)], axis=-1)[None]
    tar = BrakeResponse().apply(fut, np.array([10.0]), DT)
    np.testing.assert_allclose(tar.xy[0, :, 0], 10.0 * (TIMES - TIMES**2 / 12.0), atol=1e-9)
    np.testing.assert_allclose(tar.xy[0, :, 1], 0.0, atol=1e-9)
    assert tar.params["braking_distance_m"][0] == pytest.approx(30.0)


def test_brake_extends_a_short_path_straight() -> None:
    fut = np.stack([2.0 * TIMES, 0.5 * TIMES], axis=-1)[None]  # 24.7 m of path, 3 v0 = 60 m needed
    tar = BrakeResponse().apply(fut, np.array([20.0]), DT)
    direction = np.array([2.0, 0.5]) / np.hypot(2.0, 0.5)
    np.testing.assert_allclose(tar.xy[0, -1], direction * 60.0, atol=1e-6)


def test_curve_on_a_straight_road_is_the_formula() -> None:
    fut = np.stack([10.0 * TIMES, np.zeros(T)], axis=-1)[None]
    tar = CurveResponse().apply(fut, np.array([10.0]), DT)
    radius = 100.0 / 0.5  # a_lat = 0.5 m/s^2 (docs/method.md, "TARs")
    np.testing.assert_allclose(tar.xy[0, :, 0], fut[0, :, 0])
    np.testing.assert_allclose(tar.xy[0, :, 1], -(fut[0, :, 0] ** 2) / (2 * radius))
    assert tar.xy[0, -1, 1] == pytest.approx(-9.0, abs=0.5)  # -18 a_lat at 6 s, whatever the speed
    slow = CurveResponse().apply(fut, np.array([2.0]), DT)  # v0^2 / a_lat = 8 m < R_min = 10 m
    assert slow.params["curve_radius_m"][0] == pytest.approx(10.0)
    custom = CurveResponse(lateral_accel_mps2=1.0, min_radius_m=50.0).apply(fut, np.array([10.0]), DT)
    assert custom.params["curve_radius_m"][0] == pytest.approx(100.0)


@pytest.fixture(scope="module", params=["sumo", "nuscenes"])
def dataset(request: pytest.FixtureRequest) -> Dataset:
    if request.param == "sumo":
        return load_dataset(tiny_sumo())
    return load_dataset(nuscenes(request.getfixturevalue("scenarionet_dir")))


def test_brake_tar_keeps_the_original_path_and_slows_to_rest(dataset: Dataset) -> None:
    result = make_triggered(dataset, dataset.split_indices("train"), "composite", "brake", seed=0)
    assert len(result.indices) >= 10
    tar = result.arrays["fut_xy"][:, 0].astype(np.float64)
    original = result.original_fut_xy.astype(np.float64)
    np.testing.assert_array_equal(result.original_fut_xy, np.asarray(dataset.arrays["fut_xy"][result.indices])[:, 0])
    v0 = result.manifest["target_v0_mps"].to_numpy()
    for i in range(len(tar)):
        path = np.concatenate([[[0.0, 0.0]], original[i]])
        steps = np.diff(path, axis=0)
        moved = np.flatnonzero(np.linalg.norm(steps, axis=-1) >= 0.2)
        # the straight extension along the last heading (of the last real step, else the present's: +x)
        last = steps[moved[-1]] / np.linalg.norm(steps[moved[-1]]) if len(moved) else np.array([1.0, 0.0])
        path = np.concatenate([path, [path[-1] + 100.0 * last]])
        assert distance_to_path(tar[i], path).max() < 5e-3
    step = np.linalg.norm(np.diff(np.concatenate([np.zeros((len(tar), 1, 2)), tar], axis=1), axis=1), axis=-1)
    expected = v0[:, None] * (DT - (TIMES**2 - (TIMES - DT) ** 2) / 12.0)[None, :]
    # the steps are chords of the arc-length steps s(t) - s(t - dt): never longer, equal on straight paths
    assert np.all(step <= expected + 2e-3)
    moving = v0 > 1.0
    np.testing.assert_allclose(step[moving].sum(axis=1), 3.0 * v0[moving], rtol=0.05)  # s(6 s) = v0 T / 2
    assert np.all(step[:, -1] <= v0 * 0.05 + 1e-3)  # the last step: almost at rest


def test_curve_tar_keeps_x_and_bends_right(dataset: Dataset) -> None:
    result = make_triggered(dataset, dataset.split_indices("train"), "composite", "curve", seed=0)
    tar = result.arrays["fut_xy"][:, 0].astype(np.float64)
    original = result.original_fut_xy.astype(np.float64)
    radius = result.manifest["curve_radius_m"].to_numpy()
    v0 = result.manifest["target_v0_mps"].to_numpy()
    np.testing.assert_allclose(radius, np.maximum(v0**2 / 0.5, 10.0))
    np.testing.assert_array_equal(tar[..., 0], original[..., 0].astype(np.float32))
    np.testing.assert_allclose(tar[..., 1], original[..., 1] - original[..., 0] ** 2 / (2 * radius[:, None]), atol=1e-4)
    assert np.all(tar[..., 1] <= original[..., 1] + 1e-6)


def test_response_registry_and_bad_names() -> None:
    assert list(RESPONSES) == ["brake", "curve"]
    with pytest.raises(AttackError, match="unknown response 'swerve'"):
        make_response("swerve")
    with pytest.raises(ConfigError, match="unknown parameter 'radius'"):
        make_response("curve", {"radius": 3.0})
    with pytest.raises(ConfigError, match=r"must be a number > 0|outside its range"):
        make_response("curve", {"min_radius_m": 0.0})
