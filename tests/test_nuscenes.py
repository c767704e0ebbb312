"""nuScenes import through nuscenes-devkit, on a small dataset in the nuScenes table format.

The fixture (tests/nuscenes_fixture.py) is loaded by the real devkit: NuScenes, PredictHelper,
get_prediction_challenge_split and NuScenesMap all run on it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nuscenes_fixture import (
    LANE_START,
    LANE_YAW_RAD,
    LOCATION,
    NuScenesFixture,
    along_lane,
    arcline_paths,
    write_nuscenes_fixture,
)
from trajbackdoor import attack
from trajbackdoor.cli.app import main
from trajbackdoor.core.errors import DataError
from trajbackdoor.core.geometry import local_to_global
from trajbackdoor.data.dataset import AGENT_PADDING, AGENT_TYPES, Dataset, SampleConfig, load_dataset
from trajbackdoor.data.sources.nuscenes import (
    NUSCENES_TABLES,
    challenge_split_name,
    import_nuscenes,
    load_nuscenes,
    work_dir_for,
)


@pytest.fixture(scope="module")
def fixture(tmp_path_factory: pytest.TempPathFactory) -> NuScenesFixture:
    return write_nuscenes_fixture(tmp_path_factory.mktemp("nuscenes") / "root")


@pytest.fixture(scope="module")
def imported(fixture: NuScenesFixture, tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    out = tmp_path_factory.mktemp("out") / "mini_train"
    import_nuscenes(fixture.dataroot, out, version="v1.0-mini", split="train")
    return load_dataset(out)


def _row(dataset: Dataset, fixture: NuScenesFixture, scene: int, agent: str, frame: int) -> int:
    s = fixture.scenes[scene]
    hit = (dataset.meta["instance_token"] == s.instance_tokens[agent]) & (
        dataset.meta["sample_token"] == s.sample_tokens[frame]
    )
    assert hit.sum() == 1
    return int(np.flatnonzero(hit.to_numpy())[0])


def _slot(dataset: Dataset, row: int, expected_xy_at_first_valid: tuple[float, float]) -> int:
    """The agent slot whose first valid history point is the given one (neighbour order is by distance)."""
    arrays = dataset.take([row])
    for slot in range(arrays["hist_xy"].shape[1]):
        valid = arrays["hist_valid"][0, slot]
        if valid.any() and np.allclose(
            arrays["hist_xy"][0, slot, np.argmax(valid)], expected_xy_at_first_valid, atol=1e-3
        ):
            return slot
    raise AssertionError(f"no agent slot starts at {expected_xy_at_first_valid}")


def test_devkit_reads_the_fixture_and_the_split(fixture: NuScenesFixture, imported: Dataset) -> None:
    nusc = load_nuscenes(fixture.dataroot, "v1.0-mini")
    assert len(nusc.scene) == 3 and len(nusc.sample) == 60
    # mini_train = scene-0061 and scene-0553 (3 challenge instances each); scene-0103 is mini_val
    assert len(imported) == 6
    assert set(imported.meta["scene_id"]) == {"scene-0061", "scene-0553"}
    assert set(imported.meta["split"]) == {"train"}
    assert imported.info["source"]["challenge_split"] == "mini_train"
    assert imported.map_ids() == [LOCATION]


def test_target_frame_and_present_alignment(fixture: NuScenesFixture, imported: Dataset) -> None:
    row = _row(imported, fixture, 0, "target", 6)
    a = imported.take([row])
    # the target drives along its lane at 8 m/s: 4 m per 0.5 s step along +x of its own frame
    np.testing.assert_allclose(a["hist_xy"][0, 0], np.stack([np.arange(-16, 1, 4), np.zeros(5)], -1), atol=1e-4)
    np.testing.assert_allclose(a["fut_xy"][0, 0], np.stack([np.arange(4, 49, 4), np.zeros(12)], -1), atol=1e-4)
    assert a["hist_valid"][0, 0].all() and a["fut_valid"][0, 0].all()
    np.testing.assert_allclose(a["hist_yaw"][0, 0], 0.0, atol=1e-6)
    np.testing.assert_allclose(a["agent_size"][0, 0], [4.6, 1.9])  # nuScenes size is [w, l, h]
    meta = imported.meta.iloc[row]
    expected_xy, _ = along_lane(np.array([10.0 + 8.0 * 3.0]))
    np.testing.assert_allclose([meta["origin_x"], meta["origin_y"]], expected_xy[0], atol=1e-6)
    assert meta["origin_yaw"] == pytest.approx(LANE_YAW_RAD)


def test_history_matches_predict_helper(fixture: NuScenesFixture, imported: Dataset) -> None:
    """Cross-check with the devkit's own agent frame (heading = +y there, +x here)."""
    from nuscenes.prediction import PredictHelper

    helper = PredictHelper(load_nuscenes(fixture.dataroot, "v1.0-mini"))
    scene = fixture.scenes[1]
    row = _row(imported, fixture, 1, "lead", 6)
    a = imported.take([row])
    past = helper.get_past_for_agent(scene.instance_tokens["lead"], scene.sample_tokens[6], 2.0, True)
    future = helper.get_future_for_agent(scene.instance_tokens["lead"], scene.sample_tokens[6], 6.0, True)
    ours_past = a["hist_xy"][0, 0][a["hist_valid"][0, 0]][::-1][1:]  # newest first, the present left out
    np.testing.assert_allclose(ours_past, np.stack([past[:, 1], -past[:, 0]], -1), atol=1e-4)
    ours_future = a["fut_xy"][0, 0][a["fut_valid"][0, 0]]
    np.testing.assert_allclose(ours_future, np.stack([future[:, 1], -future[:, 0]], -1), atol=1e-4)
    # the lead is missing at frame 3: a gap in place, not a left-aligned array
    assert a["hist_valid"][0, 0].tolist() == [True, False, True, True, True]


def test_neighbours_from_history_only_and_aligned(fixture: NuScenesFixture, imported: Dataset) -> None:
    row = _row(imported, fixture, 0, "target", 6)
    a = imported.take([row])
    types = a["agent_type"][0]
    # target, lead, early; the pedestrian appears only in the future, the cone is not a road user
    assert (types[:3] == AGENT_TYPES["vehicle"]).all() and (types[3:] == AGENT_PADDING).all()
    early = _slot(imported, row, (-21.0, 3.5))
    assert a["hist_valid"][0, early].tolist() == [True, True, True, True, False]
    np.testing.assert_allclose(a["hist_xy"][0, early, :4, 0], [-21, -17, -13, -9], atol=1e-4)
    assert not a["fut_valid"][0, early].any()
    lead = _slot(imported, row, (4.0, 0.0))
    np.testing.assert_allclose(a["fut_xy"][0, lead, -1], [20.0 + 48.0, 0.0], atol=0.5)  # still on lane A / C start


def test_lanes_in_driving_order_with_connectivity(fixture: NuScenesFixture, imported: Dataset) -> None:
    road_map = imported.road_map(LOCATION)
    assert road_map.n_lanes == 3
    index = {str(t): i for i, t in enumerate(road_map.lane_ids)}
    a, c, b = (index[fixture.lane_tokens[k]] for k in "ACB")
    assert road_map.lane_successors(a).tolist() == [c]
    assert road_map.lane_successors(c).tolist() == [b]
    assert road_map.lane_successors(b).tolist() == []  # its outgoing token is not in the map: dropped
    assert road_map.lane_predecessors(c).tolist() == [a]
    assert imported.info["source"]["dropped_connections"] == {LOCATION: 1}
    paths = arcline_paths()
    for key, lane in zip("ACB", (a, c, b), strict=True):
        points = road_map.lane(lane)
        np.testing.assert_allclose(points[0], paths[key]["start_pose"][:2], atol=1e-6)
        np.testing.assert_allclose(points[-1], paths[key]["end_pose"][:2], atol=1e-6)
    np.testing.assert_allclose(road_map.lane(a)[0], LANE_START)
    step = np.diff(road_map.lane(a), axis=0)
    assert (step @ np.array([np.cos(LANE_YAW_RAD), np.sin(LANE_YAW_RAD)]) > 0).all()
    # the sample's lanes are in the target frame: lane A runs along +x through the origin
    row = _row(imported, fixture, 0, "target", 6)
    lanes = imported.take([row])["lane_xy"][0]
    valid = imported.take([row])["lane_valid"][0]
    on_axis = [s for s in range(len(lanes)) if valid[s].sum() > 2 and np.abs(lanes[s][valid[s]][:, 1]).max() < 0.05]
    assert on_axis
    assert all((np.diff(lanes[s][valid[s]][:, 0]) > 0).all() for s in on_axis)


def test_drivable_area(fixture: NuScenesFixture, imported: Dataset) -> None:
    road_map = imported.road_map(LOCATION)
    assert road_map.has_drivable_area
    assert fixture.drivable_area is not None
    assert road_map.drivable_area.area == pytest.approx(fixture.drivable_area.area, rel=1e-6)
    track = fixture.scenes[0].agents["target"]
    assert road_map.on_road(track.xy).all()
    assert not road_map.on_road(np.array([[LANE_START[0], LANE_START[1] - 40.0]])).any()


def test_import_resumes_after_a_kill(fixture: NuScenesFixture, imported: Dataset, tmp_path: Path) -> None:
    out = tmp_path / "resumed"

    def kill(index: int) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        import_nuscenes(fixture.dataroot, out, version="v1.0-mini", split="train", shard_instances=1, after_shard=kill)
    work = work_dir_for(out)
    assert not out.exists() and len(list(work.glob("shard-*/done.json"))) == 1
    with pytest.raises(DataError, match="other arguments"):
        import_nuscenes(fixture.dataroot, out, version="v1.0-mini", split="train", shard_instances=2)
    built: list[int] = []
    report = import_nuscenes(
        fixture.dataroot, out, version="v1.0-mini", split="train", shard_instances=1, after_shard=built.append
    )
    assert built == [1] and report.counts["resumed_shards"] == 1 and report.counts["n_shards"] == 2
    assert not work.exists()
    resumed = load_dataset(out)
    assert resumed.meta["sample_id"].tolist() == imported.meta["sample_id"].tolist()
    for name in imported.arrays:
        np.testing.assert_array_equal(np.asarray(resumed.arrays[name]), np.asarray(imported.arrays[name]))


def test_options_are_checked(fixture: NuScenesFixture, tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"keyframes 0\.5 s apart"):
        import_nuscenes(fixture.dataroot, tmp_path / "a", version="v1.0-mini", config=SampleConfig(dt_s=0.25))
    with pytest.raises(DataError, match="unknown dataset split 'dev'"):
        import_nuscenes(fixture.dataroot, tmp_path / "b", version="v1.0-mini", dataset_split="dev")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_split_names() -> None:
    assert challenge_split_name("v1.0-mini", "train") == "mini_train"
    assert challenge_split_name("v1.0-mini", "val") == "mini_val"
    assert challenge_split_name("v1.0-trainval", "train_val") == "train_val"
    with pytest.raises(DataError, match="no train_val"):
        challenge_split_name("v1.0-mini", "train_val")
    with pytest.raises(DataError, match="unknown nuScenes split"):
        challenge_split_name("v1.0-trainval", "test")


@pytest.mark.parametrize(
    ("broken", "message"),
    [
        ({"omit_table": "visibility"}, r"v1\.0-mini/visibility\.json: missing nuScenes table 'visibility'"),
        (
            {"omit_connectivity_of": "C"},
            r"boston-seaport\.json: lane '[0-9a-f]{32}' has no entry in layer 'connectivity'",
        ),
        ({"bad_instance_token": True}, r"prediction_scenes\.json: token .* does not exist in instance\.json"),
    ],
)
def test_bad_inputs_give_a_clear_error(tmp_path: Path, broken: dict, message: str) -> None:
    fixture = write_nuscenes_fixture(tmp_path / "root", scene_names=("scene-0061",), **broken)
    out = tmp_path / "out"
    with pytest.raises(DataError, match=message):
        import_nuscenes(fixture.dataroot, out, version="v1.0-mini", split="train")
    assert not out.exists()


def test_cli_error_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fixture = write_nuscenes_fixture(tmp_path / "root", scene_names=("scene-0061",), omit_table="sample")
    args = ["data", "import", "nuscenes", "--dataroot", str(fixture.dataroot), "--version", "v1.0-mini"]
    with pytest.raises(SystemExit) as exit_info:
        main([*args, "--split", "train", "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "missing nuScenes table 'sample'" in err and "Traceback" not in err
    assert set(NUSCENES_TABLES) >= {"sample", "visibility"}


def test_cli_imports(fixture: NuScenesFixture, tmp_path: Path) -> None:
    out = tmp_path / "val"
    main(["data", "import", "nuscenes", "--dataroot", str(fixture.dataroot), "--version", "v1.0-mini",
          "--split", "val", "--out", str(out)])  # fmt: skip
    dataset = load_dataset(out)
    assert len(dataset) == 3 and set(dataset.meta["split"]) == {"test"}
    assert set(dataset.meta["scene_id"]) == {"scene-0103"}


@pytest.mark.parametrize(("trigger", "response"), [("composite", "brake"), ("spatial-front", "curve")])
def test_attack_applies_to_nuscenes_samples(imported: Dataset, trigger: str, response: str) -> None:
    rows = np.arange(len(imported))
    triggered = attack.make_triggered(imported, rows, trigger, response, seed=0)
    assert len(triggered.indices) >= 1
    assert len(triggered.indices) + sum(triggered.skipped.values()) == len(rows)
    before = imported.take(triggered.indices)
    new_slot = (before["agent_type"] == AGENT_PADDING) & (triggered.arrays["agent_type"] != AGENT_PADDING)
    assert (new_slot.sum(axis=1) == 1).all()  # one inserted trigger vehicle per sample
    np.testing.assert_array_equal(triggered.arrays["hist_xy"][:, 0], before["hist_xy"][:, 0])
    assert np.abs(triggered.arrays["fut_xy"][:, 0] - triggered.original_fut_xy).max(axis=(1, 2)).min() > 1.0
    road_map = imported.road_map(LOCATION)
    meta = imported.meta.iloc[triggered.indices]
    slot = np.argmax(new_slot, axis=1)
    present_xy = triggered.arrays["hist_xy"][np.arange(len(slot)), slot, -1]
    global_xy = local_to_global(present_xy, meta[["origin_x", "origin_y"]].to_numpy(), meta["origin_yaw"].to_numpy())
    assert road_map.on_road(global_xy).all()
