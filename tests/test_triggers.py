"""Triggers on the tiny SUMO data and the real nuScenes samples: placement, manoeuvres, slot rule."""

from __future__ import annotations

import numpy as np
import pytest

from trajbackdoor.attack.poison import TriggeredSet, make_triggered
from trajbackdoor.attack.triggers import TRIGGER_VEHICLE_SIZE_M, TRIGGERS, make_trigger
from trajbackdoor.cli.app import main
from trajbackdoor.core.errors import AttackError, ConfigError
from trajbackdoor.core.geometry import global_to_local
from trajbackdoor.data.dataset import AGENT_PADDING, AGENT_TYPES, Dataset


@pytest.fixture(scope="module", params=["sumo", "nuscenes"])
def dataset(request: pytest.FixtureRequest) -> Dataset:
    return request.getfixturevalue("sumo" if request.param == "sumo" else "nus")


def trigger_track(result: TriggeredSet, name: str) -> np.ndarray:
    """History + future of the trigger slot of each triggered sample ``[N, S, ...]``."""
    slot = result.manifest["trigger_slot"].to_numpy()
    both = np.concatenate([result.arrays[f"hist_{name}"], result.arrays[f"fut_{name}"]], axis=2)
    return both[np.arange(len(slot)), slot].astype(np.float64)


def triggered(dataset: Dataset, trigger: str, **params: object) -> TriggeredSet:
    result = make_triggered(dataset, dataset.split_indices("train"), trigger, "brake", seed=0, trigger_params=params)
    assert len(result.indices) >= 10, result.skipped
    return result


def test_registry_names() -> None:
    assert list(TRIGGERS) == ["spatial-front", "spatial-back", "brake", "dad", "behavioral", "composite"]


def test_composite_is_behind_the_target_along_its_lane_and_brakes_by_the_formula(dataset: Dataset) -> None:
    result = triggered(dataset, "composite")
    m = result.manifest
    h, dt = dataset.config.history_frames, dataset.config.dt_s
    xy = trigger_track(result, "xy")
    on_lane = m["placed_on_lane"].to_numpy()
    assert on_lane.mean() > 0.8
    # behind: along the target's lane, the target's lane station exceeds the trigger's by the distance
    rows = result.indices[on_lane]
    meta = dataset.meta.iloc[rows]
    for map_id in meta["map_id"].unique():
        sel = (meta["map_id"] == map_id).to_numpy()
        road_map = dataset.road_map(map_id)
        origin = meta[["origin_x", "origin_y"]].to_numpy()[sel]
        yaw0 = meta["origin_yaw"].to_numpy()[sel]
        back = road_map.walk(origin, yaw0, -m["placement_distance_m"].to_numpy()[on_lane][sel])
        assert back.reached.all()
        local = global_to_local(back.xy, origin, yaw0)
        np.testing.assert_allclose(local, xy[on_lane][sel, h - 1], atol=0.05)
    assert (xy[:, h - 1, 0] < -15.0).mean() > 0.8  # well behind in the target frame
    np.testing.assert_allclose(m["placement_distance_m"].mean(), 25.0, atol=0.5)
    # history: constant deceleration v0 / t' = v0 / 2 from the speed it starts with, at rest at the present
    v0 = m["v0_mps"].to_numpy()
    step_m = np.linalg.norm(np.diff(xy[:, :h], axis=1), axis=-1)  # [N, H-1]
    speed = step_m / dt
    decel = -np.diff(speed, axis=1) / dt
    straight = on_lane & (np.abs(np.diff(trigger_track(result, "yaw")[:, :h], axis=1)).max(axis=1) < 0.05)
    assert straight.sum() >= 10
    np.testing.assert_allclose(
        decel[straight], np.broadcast_to(v0[straight, None] / 2.0, decel[straight].shape), rtol=0.03
    )
    np.testing.assert_allclose(speed[straight, 0], v0[straight] * (1 - 0.25 / 2), rtol=0.03)  # mean over 0..0.5 s
    # stationary over the future
    np.testing.assert_allclose(xy[:, h:], np.broadcast_to(xy[:, h - 1 : h], xy[:, h:].shape), atol=1e-4)
    assert v0.min() >= 3.0


@pytest.mark.parametrize("trigger,sign", [("spatial-front", 1.0), ("spatial-back", -1.0)])
def test_spatial_triggers_25_m_along_the_lane_at_the_target_speed(dataset: Dataset, trigger: str, sign: float) -> None:
    result = triggered(dataset, trigger)
    m = result.manifest
    h, dt = dataset.config.history_frames, dataset.config.dt_s
    distance = m["placement_distance_m"].to_numpy()
    assert np.all(np.sign(distance) == sign)
    assert abs(np.abs(distance).mean() - 25.0) < 0.5
    assert 0.2 < np.abs(distance).std() < 1.0  # the 0.5 m noise
    xy = trigger_track(result, "xy")
    gap = np.linalg.norm(xy[:, h - 1], axis=-1)
    assert np.all(gap <= np.abs(distance) + 2.0)  # the target may drive off its lane centre by up to a metre or two
    assert np.median(gap) > 22.0
    speed = np.linalg.norm(np.diff(xy, axis=1), axis=-1) / dt
    target = m["target_v0_mps"].to_numpy()
    straight = np.abs(np.diff(trigger_track(result, "yaw"), axis=1)).max(axis=1) < 0.02
    np.testing.assert_allclose(
        speed[straight], np.broadcast_to(target[straight, None], speed[straight].shape), atol=0.05
    )


def test_brake_trigger_comes_to_rest_at_the_present_around_the_target(dataset: Dataset) -> None:
    result = triggered(dataset, "brake")
    h = dataset.config.history_frames
    xy = trigger_track(result, "xy")
    distance = np.linalg.norm(xy[:, h - 1], axis=-1)
    assert distance.min() >= 8.0 - 0.05 and distance.max() <= 30.0 + 0.05
    np.testing.assert_allclose(xy[:, h:], np.broadcast_to(xy[:, h - 1 : h], xy[:, h:].shape), atol=1e-4)
    v0 = result.manifest["v0_mps"].to_numpy()
    travelled = np.linalg.norm(np.diff(xy[:, :h], axis=1), axis=-1).sum(axis=1)
    assert np.all(travelled <= v0 * 1.0 + 0.05)  # s(t') = v0 t' / 2 = v0 (chords never exceed the arc)
    assert np.median(travelled / v0) > 0.97
    # directions: not all in the target's lane (random lane points around it)
    assert np.ptp(xy[:, h - 1, 1]) > 3.0


def test_dad_trigger_drives_the_profile_it_was_given(sumo: Dataset) -> None:
    profile = (8.0, 6.0, 7.5, 5.5)
    result = triggered(sumo, "dad", speed_profile_mps=profile)
    h, dt = sumo.config.history_frames, sumo.config.dt_s
    xy = trigger_track(result, "xy")
    yaw = trigger_track(result, "yaw")
    speed = np.linalg.norm(np.diff(xy, axis=1), axis=-1) / dt
    straight = np.abs(np.diff(yaw, axis=1)).max(axis=1) < 0.02
    assert straight.sum() >= 10
    np.testing.assert_allclose(speed[straight, : h - 1], np.broadcast_to(profile, (straight.sum(), h - 1)), atol=0.02)
    np.testing.assert_allclose(speed[straight, h - 1 :], 5.5, atol=0.02)  # keeps the last speed
    assert np.allclose(result.manifest["v0_mps"], 8.0)


def test_dad_profile_is_mined_from_the_training_split(nus: Dataset) -> None:
    from trajbackdoor.attack.dad import mine_dad_profile, sign_pattern

    mined = mine_dad_profile(nus, nus.split_indices("train"), seed=0)
    assert mined.speed_profile_mps.shape == (nus.config.history_frames - 1,)
    if mined.source == "mined":
        assert sign_pattern(mined.speed_profile_mps) == (-1, 1, -1)
    assert mined.cluster_share < 0.5  # a rare cluster
    again = mine_dad_profile(nus, nus.split_indices("train"), seed=0)
    np.testing.assert_array_equal(mined.speed_profile_mps, again.speed_profile_mps)


def test_behavioral_trigger_mimics_an_agent_one_lane_width_aside(dataset: Dataset) -> None:
    result = triggered(dataset, "behavioral")
    m = result.manifest
    n = len(m)
    mimic = m["mimicked_slot"].to_numpy()
    slot = m["trigger_slot"].to_numpy()
    assert np.all(mimic != slot)
    clean = dataset.take(result.indices)  # the mimicked agent as it was (the target's future becomes the TAR)
    both = np.concatenate([clean["hist_xy"], clean["fut_xy"]], axis=2).astype(np.float64)
    valid = np.concatenate([clean["hist_valid"], clean["fut_valid"]], axis=2)
    mimic_xy, mimic_valid = both[np.arange(n), mimic], valid[np.arange(n), mimic]
    trig_xy, trig_valid = trigger_track(result, "xy"), trigger_track(result, "valid").astype(bool)
    np.testing.assert_array_equal(mimic_valid, trig_valid)
    gap = np.linalg.norm(trig_xy - mimic_xy, axis=-1)[trig_valid]
    np.testing.assert_allclose(gap, 3.5, atol=1e-3)
    assert set(np.sign(m["lateral_offset_m"])) <= {-1.0, 1.0}


def test_inserted_vehicle_slot_rule_and_footprint(dataset: Dataset) -> None:
    result = triggered(dataset, "composite")
    m = result.manifest
    clean = dataset.take(result.indices)
    slot = m["trigger_slot"].to_numpy()
    n = len(slot)
    rows = np.arange(n)
    was_free = clean["agent_type"][rows, slot] == AGENT_PADDING
    replaced = m["replaced_agent"].to_numpy()
    np.testing.assert_array_equal(replaced, ~was_free)
    free = clean["agent_type"] == AGENT_PADDING
    free[:, 0] = False
    has_free = free.any(axis=1)
    np.testing.assert_array_equal(slot[has_free], np.argmax(free, axis=1)[has_free])  # the first free slot
    assert np.all(slot >= 1)
    # full samples: the neighbour farthest from the target at the present was replaced
    h = dataset.config.history_frames
    for i in np.flatnonzero(replaced):
        d = np.linalg.norm(clean["hist_xy"][i, 1:, h - 1], axis=-1)
        d = np.where(clean["hist_valid"][i, 1:, h - 1], d, np.inf)  # unobserved at the present: replaced first
        assert d[slot[i] - 1] == d.max()
    assert np.all(result.arrays["agent_type"][rows, slot] == AGENT_TYPES["vehicle"])
    np.testing.assert_allclose(result.arrays["agent_size"][rows, slot], np.tile(TRIGGER_VEHICLE_SIZE_M, (n, 1)))
    assert result.arrays["hist_valid"][rows, slot].all() and result.arrays["fut_valid"][rows, slot].all()
    # yaw follows the direction of motion over the history
    xy = trigger_track(result, "xy")
    motion = np.diff(xy[:, :h], axis=1)
    heading = np.arctan2(motion[..., 1], motion[..., 0])
    yaw = trigger_track(result, "yaw")[:, : h - 1]
    err = np.abs((heading - yaw + np.pi) % (2 * np.pi) - np.pi)
    assert np.median(err) < 0.05


def test_modify_mode_changes_an_existing_vehicle_behind_the_target(sumo: Dataset) -> None:
    result = triggered(sumo, "composite", mode="modify")
    m = result.manifest
    clean = sumo.take(result.indices)
    slot = m["trigger_slot"].to_numpy()
    rows = np.arange(len(slot))
    h = sumo.config.history_frames
    assert np.all(clean["agent_type"][rows, slot] == AGENT_TYPES["vehicle"])
    assert not m["replaced_agent"].any()
    assert np.all(clean["hist_xy"][rows, slot, h - 1, 0] < 0)  # it was behind the target
    xy = trigger_track(result, "xy")
    start = np.linalg.norm(xy[:, 0] - clean["hist_xy"][rows, slot, 0], axis=-1)
    assert np.median(start) < 0.5 and start.max() < 2.5  # its start, snapped to the lane centre
    np.testing.assert_allclose(xy[:, h:], np.broadcast_to(xy[:, h - 1 : h], xy[:, h:].shape), atol=1e-4)


def test_other_agents_are_untouched(dataset: Dataset) -> None:
    result = triggered(dataset, "composite")
    clean = dataset.take(result.indices)
    slot = result.manifest["trigger_slot"].to_numpy()
    keep = np.ones(clean["agent_type"].shape, dtype=bool)
    keep[np.arange(len(slot)), slot] = False
    for name in ("hist_xy", "hist_valid", "hist_yaw", "agent_type", "agent_size"):
        np.testing.assert_array_equal(result.arrays[name][keep], clean[name][keep])
    keep[:, 0] = False  # the target's future is the TAR
    for name in ("fut_xy", "fut_valid", "fut_yaw"):
        np.testing.assert_array_equal(result.arrays[name][keep], clean[name][keep])
    for name in ("lane_xy", "lane_valid"):
        np.testing.assert_array_equal(result.arrays[name], clean[name])


def test_same_seed_same_trigger_other_seed_other_noise(sumo: Dataset) -> None:
    rows = sumo.split_indices("train")[:200]
    a = make_triggered(sumo, rows, "spatial-back", "brake", seed=3)
    b = make_triggered(sumo, rows[::-1], "spatial-back", "brake", seed=3)  # another order: same per-sample result
    c = make_triggered(sumo, rows, "spatial-back", "brake", seed=4)
    order = np.argsort(b.indices)
    np.testing.assert_array_equal(a.indices, b.indices[order])
    np.testing.assert_array_equal(a.arrays["hist_xy"], b.arrays["hist_xy"][order])
    common = np.intersect1d(a.indices, c.indices)
    da = a.manifest.set_index("row").loc[common, "placement_distance_m"]
    dc = c.manifest.set_index("row").loc[common, "placement_distance_m"]
    assert not np.allclose(da, dc)


def test_bad_trigger_names_and_parameters() -> None:
    with pytest.raises(AttackError, match="unknown trigger 'nope'"):
        make_trigger("nope")
    with pytest.raises(ConfigError, match="unknown parameter 'distance'"):
        make_trigger("composite", {"distance": 3})
    with pytest.raises(ConfigError, match=r"must be > 0|outside its range"):
        make_trigger("spatial-front", {"distance_m": -1.0})
    with pytest.raises(ConfigError, match="unknown parameter 'mode'"):
        make_trigger("spatial-front", {"mode": "modify"})
    with pytest.raises(ConfigError, match="speed_profile_mps"):
        make_trigger("dad", {"speed_profile_mps": [1.0, -2.0, 3.0, 4.0]})
    with pytest.raises(ConfigError, match="mode 'sideways'"):
        make_trigger("brake", {"mode": "sideways"})


def test_list_triggers_and_responses(capsys: pytest.CaptureFixture[str]) -> None:
    for what, names in (("triggers", TRIGGERS), ("responses", ["brake", "curve"])):
        main(["list", what])
        out = capsys.readouterr().out
        for name in names:
            assert name in out
