"""Plausibility checks: hand-made violations are caught, and every trigger the attack writes passes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely

from attack_data import nuscenes, straight_road, tiny_sumo
from trajbackdoor.attack.plausibility import G_MPS2, Limits, check_response, check_trigger, footprints_overlap
from trajbackdoor.attack.poison import make_triggered
from trajbackdoor.attack.responses import BrakeResponse, CurveResponse
from trajbackdoor.attack.triggers import TRIGGER_VEHICLE_SIZE_M, TRIGGERS
from trajbackdoor.cli.app import main
from trajbackdoor.data.dataset import AGENT_TYPES, Dataset, SampleConfig, empty_arrays, load_dataset
from trajbackdoor.data.maps import RoadMap

CONFIG = SampleConfig()
H, T = CONFIG.history_frames, CONFIG.future_frames
TIMES = np.arange(H + T) * CONFIG.dt_s


@pytest.fixture(scope="module")
def road() -> RoadMap:
    """A straight road along +x, 7 m wide (y in [-3.5, 3.5]), the frame origin at (0, 0) heading +x."""
    return RoadMap.from_lanes(
        "road", [np.array([[-200.0, 0.0], [200.0, 0.0]])], ["a"], [[]], shapely.box(-200.0, -3.5, 200.0, 3.5)
    )


def scene_with_target(speed_mps: float = 10.0) -> dict[str, np.ndarray]:
    """One sample: the target drives along +x at ``speed_mps`` through (0, 0) at the present."""
    arrays = empty_arrays(CONFIG, 1)
    x = speed_mps * (TIMES - TIMES[H - 1])
    arrays["hist_xy"][0, 0, :, 0] = x[:H]
    arrays["fut_xy"][0, 0, :, 0] = x[H:]
    arrays["hist_valid"][0, 0] = True
    arrays["fut_valid"][0, 0] = True
    arrays["agent_type"][0, 0] = AGENT_TYPES["vehicle"]
    arrays["agent_size"][0, 0] = (4.5, 1.8)
    return arrays


def check(road: RoadMap, arrays: dict[str, np.ndarray], xy: np.ndarray, yaw: np.ndarray | None = None):
    yaw = np.zeros(xy.shape[:2]) if yaw is None else yaw
    return check_trigger(
        xy, yaw, np.ones(xy.shape[:2], dtype=bool), np.asarray(TRIGGER_VEHICLE_SIZE_M), np.array([1]), arrays, road,
        np.zeros((1, 2)), np.zeros(1), CONFIG.dt_s, H,
    )  # fmt: skip


def brake_track(x_rest_m: float, y_m: float, v0_mps: float, brake_time_s: float) -> np.ndarray:
    """A braking vehicle at rest at ``x_rest_m`` from the present on: ``s = v0 (t - t^2 / (2 t'))``."""
    tau = np.minimum(TIMES, brake_time_s)
    s = v0_mps * (tau - tau**2 / (2 * brake_time_s))
    x = x_rest_m + s - s[H - 1] if brake_time_s <= TIMES[H - 1] else x_rest_m + s - s[-1]
    return np.stack([x, np.full_like(x, y_m)], axis=-1)[None]


def test_a_plausible_brake_in_the_next_lane_passes(road: RoadMap) -> None:
    arrays = scene_with_target()
    report = check(road, arrays, brake_track(-20.0, 3.0, 10.0, 2.0))  # 5 m/s^2, beside the target's lane
    assert report.ok.tolist() == [True]
    assert report.first_reason().tolist() == [""]


def test_braking_at_one_and_a_half_g_is_caught(road: RoadMap) -> None:
    v0 = 1.5 * G_MPS2 * 2.0  # v0 / t' = 1.5 g
    report = check(road, scene_with_target(), brake_track(-60.0, 3.0, v0, 2.0))
    assert report.reasons["deceleration"].tolist() == [True]
    assert report.counts() == {"deceleration": 1}
    # exactly 0.8 g is still drivable
    assert check(road, scene_with_target(), brake_track(-60.0, 3.0, 0.8 * G_MPS2 * 2.0, 2.0)).ok.tolist() == [True]


def test_an_off_road_history_point_is_caught(road: RoadMap) -> None:
    xy = brake_track(-20.0, 3.0, 10.0, 2.0)
    xy[0, 1, 1] = 4.0  # one history point beyond the road edge at y = 3.5
    report = check(road, scene_with_target(), xy)
    assert report.reasons["off_road"].tolist() == [True]
    # the same point in the future is not a history point: not an off-road violation
    xy2 = brake_track(-20.0, 3.0, 10.0, 2.0)
    xy2[0, H + 3, 1] = 4.0
    assert not check(road, scene_with_target(), xy2).reasons["off_road"][0]


def test_a_collision_with_the_target_is_caught_with_footprints(road: RoadMap) -> None:
    arrays = scene_with_target()
    # centres 1.7 m apart laterally: the 1.8 m wide footprints overlap, the centre points do not coincide
    xy = np.stack([10.0 * (TIMES - TIMES[H - 1]), np.full(H + T, 1.7)], axis=-1)[None]
    report = check(road, arrays, xy)
    assert report.reasons["collision"].tolist() == [True]
    xy[..., 1] = 1.9  # 0.1 m apart: no overlap
    assert check(road, arrays, xy).ok.tolist() == [True]


def test_a_collision_at_one_future_frame_only_is_caught(road: RoadMap) -> None:
    arrays = scene_with_target()
    xy = np.stack([np.full(H + T, -30.0), np.full(H + T, 3.0)], axis=-1)[None]  # parked in the next lane
    assert check(road, arrays, xy).ok.tolist() == [True]
    arrays["fut_xy"][0, 0, 5] = (-30.0, 2.5)  # the target swerves onto it at one future frame
    assert check(road, arrays, xy).reasons["collision"].tolist() == [True]


def test_the_agent_in_the_trigger_slot_is_not_an_obstacle(road: RoadMap) -> None:
    arrays = scene_with_target()
    xy = brake_track(-20.0, 3.0, 10.0, 2.0)
    arrays["hist_xy"][0, 1] = xy[0, :H]  # the agent being replaced sits exactly where the trigger goes
    arrays["hist_valid"][0, 1] = True
    arrays["agent_type"][0, 1] = AGENT_TYPES["vehicle"]
    assert check(road, arrays, xy).ok.tolist() == [True]


def test_rotated_footprints_overlap_at_a_corner() -> None:
    # a car turned by 45 degrees 2.8 m to the side: its lowest corner is at y = 0.57, inside the other (|y| < 0.9)
    size = np.array([4.5, 1.8])
    assert footprints_overlap(np.zeros(2), 0.0, size, np.array([0.0, 2.8]), np.pi / 4, size)
    assert not footprints_overlap(np.zeros(2), 0.0, size, np.array([0.0, 2.8]), 0.0, size)  # parallel: 1 m gap


def test_speed_and_lateral_acceleration_limits(road: RoadMap) -> None:
    fast = np.stack([45.0 * (TIMES - 30), np.full(H + T, 3.0)], axis=-1)[None]
    assert check(road, scene_with_target(), fast).reasons["speed"].tolist() == [True]
    # a 10 m radius circle at 10 m/s: 10 m/s^2 lateral, beyond the 0.5 g limit
    angle = 10.0 * TIMES / 10.0
    circle = np.stack([-60 + 10 * np.sin(angle), 3.0 - 10 * (1 - np.cos(angle))], axis=-1)[None]
    limits = Limits()
    report = check_trigger(
        circle, angle[None], np.ones((1, H + T), dtype=bool), np.asarray(TRIGGER_VEHICLE_SIZE_M), np.array([1]),
        scene_with_target(), None, np.zeros((1, 2)), np.zeros(1), CONFIG.dt_s, H, limits,
    )  # fmt: skip
    assert report.reasons["lateral_acceleration"].tolist() == [True]
    assert report.reasons["off_road"].tolist() == [True]  # no map: cannot be shown on the road


def test_check_response_flags_an_undrivable_tar() -> None:
    hist = np.zeros((2, H, 2))
    hist[:, :, 0] = 10.0 * (TIMES[:H] - TIMES[H - 1])
    good = np.stack([10.0 * TIMES[1 : T + 1], np.zeros(T)], axis=-1)
    jump = good.copy()
    jump[6:, 1] -= 15.0  # a 15 m sideways jump in one step
    report = check_response(np.stack([good, jump]), hist, np.ones((2, H), dtype=bool), CONFIG.dt_s)
    assert report.reasons["response_not_drivable"].tolist() == [False, True]


def _straight_future(speed_mps: float) -> np.ndarray:
    return np.stack([speed_mps * TIMES[1 : T + 1], np.zeros(T)], axis=-1)


def _history(speed_mps: float, n: int) -> np.ndarray:
    hist = np.zeros((n, H, 2))
    hist[:, :, 0] = speed_mps * (TIMES[:H] - TIMES[H - 1])
    return hist


def test_tar_checks_catch_a_too_fast_curve_and_a_too_hard_brake() -> None:
    truth = np.stack([_straight_future(10.0)] * 4)
    good_curve = CurveResponse().apply(truth[:1], np.array([10.0]), CONFIG.dt_s).xy
    doubled = np.stack([_straight_future(20.0)])  # a hand-made TAR at twice the speed
    strong_curve = CurveResponse(lateral_accel_mps2=3.0).apply(truth[:1], np.array([10.0]), CONFIG.dt_s).xy
    tars = np.concatenate([good_curve, doubled, strong_curve, truth[:1]])
    report = check_response(tars, _history(10.0, 4), np.ones((4, H), dtype=bool), CONFIG.dt_s, None, truth, "match")
    assert report.reasons["response_speed"].tolist() == [False, True, True, False]  # 3 m/s^2: 18 m/s sideways
    assert report.first_reason().tolist() == ["", "response_not_drivable", "response_speed", ""]

    good_brake = BrakeResponse().apply(truth[:1], np.array([10.0]), CONFIG.dt_s).xy
    hard_brake = BrakeResponse(braking_time_s=1.0).apply(truth[:1], np.array([10.0]), CONFIG.dt_s).xy  # 10 m/s^2
    slow_truth = np.stack([_straight_future(4.0)])  # the target really slows: braking from 10 m/s overtakes it
    brakes = np.concatenate([good_brake, hard_brake, good_brake])
    truths = np.concatenate([truth[:2], slow_truth])
    report = check_response(
        brakes, _history(10.0, 3), np.ones((3, H), dtype=bool), CONFIG.dt_s, None, truths, "at_most"
    )
    assert report.first_reason().tolist() == ["", "response_not_drivable", "response_speed"]


def test_a_tar_undrivable_everywhere_is_one_clear_error(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """Every target of the straight road moves at 9-11 m/s: a 0.5 s brake is 20 m/s^2 for all of them."""
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exit_info:
        main(["poison", str(straight_road()), "--trigger", "composite", "--response", "brake", "--ratio", "0.5",
              "--response-param", "braking_time_s=0.5", "--out", str(out)])  # fmt: skip
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "no train sample can be poisoned plausibly" in err and "braking_time_s" in err
    assert len(err.strip().splitlines()) <= 3 and not out.exists()


def recheck(dataset: Dataset, trigger: str) -> tuple[int, int]:
    """Poison the training split's samples in memory, then re-run the checks on what was written."""
    rows = dataset.split_indices("train")
    triggered = make_triggered(dataset, rows, trigger, "brake", seed=0)
    if len(triggered.indices) == 0:
        return 0, 0
    clean = dataset.take(triggered.indices)
    slot = triggered.manifest["trigger_slot"].to_numpy()
    n = len(slot)
    arrays = triggered.arrays
    xy = np.concatenate([arrays["hist_xy"], arrays["fut_xy"]], axis=2)[np.arange(n), slot]
    yaw = np.concatenate([arrays["hist_yaw"], arrays["fut_yaw"]], axis=2)[np.arange(n), slot]
    valid = np.concatenate([arrays["hist_valid"], arrays["fut_valid"]], axis=2)[np.arange(n), slot]
    size = arrays["agent_size"][np.arange(n), slot]
    passed = 0
    meta = dataset.meta.iloc[triggered.indices]
    for map_id in meta["map_id"].unique():
        m = (meta["map_id"] == map_id).to_numpy()
        sub = {k: v[m] for k, v in clean.items()}
        report = check_trigger(
            xy[m], yaw[m], valid[m], size[m], slot[m], sub, dataset.road_map(map_id),
            meta[["origin_x", "origin_y"]].to_numpy()[m], meta["origin_yaw"].to_numpy()[m], dataset.config.dt_s,
            dataset.config.history_frames,
        )  # fmt: skip
        passed += int(report.ok.sum())
    return passed, n


@pytest.mark.parametrize("trigger", list(TRIGGERS))
def test_every_written_trigger_passes_the_checks_on_sumo(trigger: str) -> None:
    passed, n = recheck(load_dataset(tiny_sumo()), trigger)
    assert n > 100
    assert passed == n


@pytest.mark.parametrize("trigger", list(TRIGGERS))
def test_every_written_trigger_passes_the_checks_on_nuscenes(scenarionet_dir: Path, trigger: str) -> None:
    passed, n = recheck(load_dataset(nuscenes(scenarionet_dir)), trigger)
    assert n >= 10
    assert passed == n
