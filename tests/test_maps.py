"""RoadMap: on-road tests, projections, walks along the lane graph, segments, storage."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely

from trajbackdoor import load_dataset
from trajbackdoor.core.errors import DataError
from trajbackdoor.core.geometry import local_to_global
from trajbackdoor.data.maps import RoadMap
from trajbackdoor.data.sources.scenarionet import import_scenarionet


def _arc(centre: tuple[float, float], radius: float, start_rad: float, stop_rad: float, n: int = 40) -> np.ndarray:
    angles = np.linspace(start_rad, stop_rad, n)
    return np.stack([centre[0] + radius * np.cos(angles), centre[1] + radius * np.sin(angles)], axis=1)


@pytest.fixture
def road_map() -> RoadMap:
    """A -> (B straight on | C turning left), and D the other way beside them.

    A: (0,0)->(100,0); B: (100,0)->(200,0); C: quarter circle (100,0)->(130,30); D: (200,4)->(0,4).
    """
    lane_a = np.array([[0.0, 0.0], [100.0, 0.0]])
    lane_b = np.array([[100.0, 0.0], [200.0, 0.0]])
    lane_c = _arc((100.0, 30.0), 30.0, -np.pi / 2, 0.0)
    lane_d = np.array([[200.0, 4.0], [0.0, 4.0]])
    area = shapely.union(shapely.box(-5.0, -5.0, 205.0, 9.0), shapely.buffer(shapely.LineString(lane_c), 2.0))
    return RoadMap.from_lanes("toy", [lane_a, lane_b, lane_c, lane_d], ["A", "B", "C", "D"], [[1, 2], [], [], []], area)


def test_lane_graph(road_map: RoadMap) -> None:
    assert road_map.n_lanes == 4
    assert list(road_map.lane_successors(0)) == [1, 2]
    assert list(road_map.lane_predecessors(1)) == [0] and list(road_map.lane_predecessors(2)) == [0]
    assert len(road_map.lane_predecessors(0)) == 0
    lane_a = road_map.lane(0)
    np.testing.assert_allclose(lane_a[[0, -1]], [[0, 0], [100, 0]])
    np.testing.assert_allclose(np.diff(lane_a[:, 0]), 1.0)  # resampled at 1 m


def test_on_road(road_map: RoadMap) -> None:
    points = np.array([[[50.0, 0.0], [50.0, 20.0], [50.0, 9.5]], [[130.0, 29.0], [-20.0, 0.0], [204.0, 8.0]]])
    on = road_map.on_road(points)
    assert on.shape == (2, 3)
    np.testing.assert_array_equal(on, [[True, False, False], [True, False, True]])
    assert road_map.on_road(np.array([50.0, 9.5]), tolerance_m=1.0)
    assert not road_map.on_road(np.array([50.0, 11.0]), tolerance_m=1.0)


def test_project(road_map: RoadMap) -> None:
    xy = np.array([[30.0, 0.3], [30.0, 3.8], [30.0, 0.3], [30.0, 0.3], [50.0, 30.0]])
    yaw = np.array([0.0, np.pi, np.pi, np.pi / 2, 0.0])
    lane, station, distance = road_map.project(xy, yaw)
    np.testing.assert_array_equal(lane, [0, 3, 3, -1, -1])
    assert station[0] == pytest.approx(30.0, abs=1e-6) and distance[0] == pytest.approx(0.3, abs=0.05)
    assert station[1] == pytest.approx(170.0, abs=1e-6)
    assert np.isinf(distance[3]) and np.isinf(distance[4])


def test_walk_forward_takes_the_straightest_successor(road_map: RoadMap) -> None:
    result = road_map.walk(np.array([[30.0, 0.0]]), np.array([0.0]), np.array([[10.0, 70.0, 120.0]]))
    assert result.xy.shape == (1, 3, 2) and result.reached.shape == (1, 3)
    np.testing.assert_allclose(result.xy[0], [[40, 0], [100, 0], [150, 0]], atol=1e-6)
    np.testing.assert_array_equal(result.lane_index[0], [0, 0, 1])
    assert result.reached.all()
    np.testing.assert_allclose(result.yaw_rad, 0.0, atol=1e-9)


def test_walk_backward_across_predecessors(road_map: RoadMap) -> None:
    result = road_map.walk(np.array([[150.0, 0.0], [60.0, 4.0]]), np.array([0.0, np.pi]), np.array([-120.0, -30.0]))
    assert result.xy.shape == (2, 2)
    np.testing.assert_allclose(result.xy[0], [30.0, 0.0], atol=1e-6)
    assert result.lane_index[0] == 0 and result.reached[0]
    np.testing.assert_allclose(result.xy[1], [90.0, 4.0], atol=1e-6)  # backward on D = towards +x
    assert result.lane_index[1] == 3 and result.reached[1]


def test_walk_past_the_graph_end_or_off_lane(road_map: RoadMap) -> None:
    result = road_map.walk(np.array([[30.0, 0.0], [50.0, 30.0]]), np.array([0.0, 0.0]), np.array([500.0, 10.0]))
    assert not result.reached[0]
    np.testing.assert_allclose(result.xy[0], [200.0, 0.0], atol=1e-6)  # clamped to the last lane end
    assert not result.reached[1] and result.lane_index[1] == -1
    behind = road_map.walk(np.array([[30.0, 0.0]]), np.array([0.0]), np.array([-40.0]))
    assert not behind.reached[0]  # A has no predecessor


def test_segments(road_map: RoadMap) -> None:
    segments = road_map.segments(5, 2.0)
    assert segments is road_map.segments(5, 2.0)  # cached
    assert len(segments) == len(segments.lane_index) == len(segments.valid)
    assert (segments.valid.sum(axis=1) >= 2).all()
    lane_a = segments.lane_index == 0
    assert lane_a.sum() == 13  # 100 m at 2 m = 51 points, pieces of 5 sharing ends: starts 0, 4, ..., 48
    pieces = segments.xy[lane_a]
    valid = segments.valid[lane_a]
    steps = np.linalg.norm(np.diff(pieces, axis=1), axis=-1)[valid[:, 1:]]
    np.testing.assert_allclose(steps, 2.0, atol=1e-9)
    for first, second, first_valid in zip(pieces[:-1], pieces[1:], valid[:-1], strict=True):
        np.testing.assert_allclose(first[first_valid][-1], second[0])  # continuous
    nearest = road_map.nearest_segments(np.array([[30.0, 0.0]]), 3, 5, 2.0)
    assert nearest.shape == (1, 3) and (nearest >= 0).all()
    closest = segments.xy[nearest[0, 0]][segments.valid[nearest[0, 0]]]
    assert np.linalg.norm(closest - [30.0, 0.0], axis=1).min() < 1e-6


def test_save_load_round_trip(road_map: RoadMap, tmp_path: Path) -> None:
    path = tmp_path / "toy.npz"
    road_map.save(path)
    loaded = RoadMap.load(path)
    assert loaded.map_id == "toy"
    for name in ("lane_points", "lane_offsets", "lane_ids", "successors", "predecessors", "polygon_points"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(road_map, name), err_msg=name)
    probe = np.random.default_rng(0).uniform([-10, -10], [210, 40], size=(500, 2))
    np.testing.assert_array_equal(loaded.on_road(probe), road_map.on_road(probe))
    assert not list(tmp_path.glob("*.tmp-*"))


def test_corrupt_map_files(road_map: RoadMap, tmp_path: Path) -> None:
    path = tmp_path / "toy.npz"
    road_map.save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"toy\.npz"):
        RoadMap.load(path)
    path.write_bytes(b"garbage")
    with pytest.raises(DataError, match="cannot read map file"):
        RoadMap.load(path)
    with np.load(_resave(road_map, tmp_path)) as npz:
        fields = {k: npz[k] for k in npz.files}
    np.savez(tmp_path / "no_succ.npz", **{k: v for k, v in fields.items() if k != "successors"})
    with pytest.raises(DataError, match="successors"):
        RoadMap.load(tmp_path / "no_succ.npz")
    np.savez(tmp_path / "version.npz", **{**fields, "format_version": np.int64(99)})
    with pytest.raises(DataError, match="format_version"):
        RoadMap.load(tmp_path / "version.npz")
    np.savez(tmp_path / "csr.npz", **{**fields, "successors": np.array([1, 9])})
    with pytest.raises(DataError, match="successors"):
        RoadMap.load(tmp_path / "csr.npz")
    with pytest.raises(DataError):
        RoadMap.load(tmp_path / "absent.npz")


def _resave(road_map: RoadMap, tmp_path: Path) -> Path:
    path = tmp_path / "good.npz"
    road_map.save(path)
    return path


def test_from_lanes_refusals() -> None:
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    area = shapely.box(0, -1, 10, 1)
    with pytest.raises(DataError, match="non-finite"):
        RoadMap.from_lanes("m", [np.array([[0.0, 0.0], [np.nan, 1.0]])], ["bad"], [[]], area)
    with pytest.raises(DataError, match="unknown successor"):
        RoadMap.from_lanes("m", [line], ["a"], [[3]], area)
    with pytest.raises(DataError, match="fewer than 2"):
        RoadMap.from_lanes("m", [np.array([[1.0, 1.0], [1.0, 1.0]])], ["dot"], [[]], area)
    with pytest.raises(DataError, match="same length"):
        RoadMap.from_lanes("m", [line], ["a", "b"], [[]], area)
    with pytest.raises(DataError, match="polygons"):
        RoadMap.from_lanes("m", [line], ["a"], [[]], shapely.LineString(line))


def test_walk_on_real_nuscenes_lanes(scenarionet_dir: Path, tmp_path: Path) -> None:
    """25 m ahead along the lane graph of real targets (where a trigger goes) stays on the road, on a lane."""
    import_scenarionet(scenarionet_dir, tmp_path / "ds", limit=12)
    dataset = load_dataset(tmp_path / "ds")
    on_road, reached = [], []
    for i in range(len(dataset)):
        road_map = dataset.road_map(str(dataset.meta["map_id"].iloc[i]))
        origin = dataset.meta[["origin_x", "origin_y"]].iloc[i].to_numpy(dtype=float)
        yaw = float(dataset.meta["origin_yaw"].iloc[i])
        result = road_map.walk(origin[None], np.array([yaw]), np.array([[25.0, -25.0]]))
        reached.append(result.reached[0])
        hits = result.reached[0]
        on_road.append(road_map.on_road(result.xy[0][hits]))
        if hits.any():  # the pose lies on its lane, heading along it
            lane = result.lane_index[0][hits]
            _, _, distance = road_map.project(result.xy[0][hits], result.yaw_rad[0][hits])
            assert (distance < 0.5).all() and (lane >= 0).all()
        # sanity of the frame: the target's own future in global coordinates is on this map's road
        fut = local_to_global(dataset.arrays["fut_xy"][i, 0], origin, yaw)[dataset.arrays["fut_valid"][i, 0]]
        assert road_map.on_road(fut).mean() >= 0.9
    assert np.concatenate(reached).mean() >= 0.7
    assert np.concatenate(on_road).mean() >= 0.95
