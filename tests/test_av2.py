"""Argoverse 2 import through av2's loaders, on the real scenario in ../shared/data/av2."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from trajbackdoor import attack
from trajbackdoor.cli.app import main
from trajbackdoor.core.errors import DataError
from trajbackdoor.core.geometry import global_to_local, local_to_global
from trajbackdoor.data.dataset import AGENT_PADDING, AGENT_TYPES, Dataset, SampleConfig, load_dataset
from trajbackdoor.data.sources.av2 import import_av2, infer_split, scenario_dirs


@pytest.fixture(scope="module")
def imported(av2_scenario_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    out = tmp_path_factory.mktemp("av2") / "val"
    import_av2(av2_scenario_dir.parent, out, split="val")
    return load_dataset(out)


@pytest.fixture(scope="module")
def focal(av2_scenario_dir: Path) -> pd.DataFrame:
    """The focal track read straight from the parquet (not through av2), by timestep."""
    table = pd.read_parquet(next(av2_scenario_dir.glob("scenario_*.parquet")))
    track = table[table["track_id"] == table["focal_track_id"].iloc[0]]
    return track.set_index("timestep").sort_index()


def test_one_sample_whose_history_is_the_focal_track(imported: Dataset, focal: pd.DataFrame) -> None:
    assert len(imported) == 1
    meta = imported.meta.iloc[0]
    assert meta["target_id"] == str(focal["focal_track_id"].iloc[0])
    assert meta["t0"] == pytest.approx(4.9)
    present = focal.loc[49]
    heading_rad = float(focal["heading"].to_numpy()[focal.index.get_loc(49)])
    assert [meta["origin_x"], meta["origin_y"], meta["origin_yaw"]] == pytest.approx(
        [present["position_x"], present["position_y"], present["heading"]]
    )
    a = imported.take([0])
    origin = np.array([present["position_x"], present["position_y"]])
    for name, steps in (("hist", [29, 34, 39, 44, 49]), ("fut", list(range(54, 110, 5)))):
        expected = global_to_local(focal.loc[steps, ["position_x", "position_y"]].to_numpy(), origin, heading_rad)
        np.testing.assert_allclose(a[f"{name}_xy"][0, 0], expected, atol=1e-4)
        assert a[f"{name}_valid"][0, 0].all()
    np.testing.assert_allclose(a["hist_xy"][0, 0, -1], [0.0, 0.0], atol=1e-6)
    assert a["agent_type"][0, 0] == AGENT_TYPES["vehicle"]


def test_neighbours_are_road_users_seen_in_the_history(imported: Dataset, av2_scenario_dir: Path) -> None:
    a = imported.take([0])
    used = a["agent_type"][0] >= 0
    assert used.sum() > 1
    assert a["hist_valid"][0, used].any(axis=1).all()  # chosen from the history only
    table = pd.read_parquet(next(av2_scenario_dir.glob("scenario_*.parquet")))
    road_users = table[table["object_type"].isin(["vehicle", "bus", "pedestrian", "cyclist", "motorcyclist"])]
    history = road_users[road_users["timestep"].isin([29, 34, 39, 44, 49])].sort_values("timestep")
    last = history.groupby("track_id")[["position_x", "position_y"]].last().to_numpy()
    meta = imported.meta.iloc[0]
    near = np.linalg.norm(last - [meta["origin_x"], meta["origin_y"]], axis=1) <= imported.config.neighbour_radius_m
    assert 1 < near.sum() < len(history["track_id"].unique())
    assert used.sum() == min(near.sum(), len(used))  # static / background tracks never take a slot


def test_lanes_and_drivable_area_are_consistent(imported: Dataset, focal: pd.DataFrame) -> None:
    road_map = imported.road_map(imported.meta["map_id"].iloc[0])
    assert road_map.n_lanes > 10 and road_map.has_drivable_area
    xy = focal[["position_x", "position_y"]].to_numpy()
    assert road_map.on_road(xy).all()  # the whole focal track lies on the drivable area
    gaps = [
        np.linalg.norm(road_map.lane(i)[-1] - road_map.lane(j)[0])
        for i in range(road_map.n_lanes)
        for j in road_map.lane_successors(i)
    ]
    assert len(gaps) > 10 and max(gaps) < 0.5  # a successor starts where its lane ends
    lane, _, distance = road_map.project(xy[[49]], focal["heading"].to_numpy()[[49]])
    assert lane[0] >= 0 and distance[0] < 2.0  # the target drives on a lane, in its direction
    a = imported.take([0])
    points = a["lane_xy"][0][a["lane_valid"][0]]
    assert len(points) > 0 and np.linalg.norm(points, axis=1).min() < 2.0


def test_errors_name_the_folder(av2_scenario_dir: Path, tmp_path: Path) -> None:
    broken = tmp_path / "train" / av2_scenario_dir.name
    broken.mkdir(parents=True)
    shutil.copy(next(av2_scenario_dir.glob("scenario_*.parquet")), broken)
    assert infer_split(tmp_path / "train") == "train"
    with pytest.raises(DataError, match=r"expected one map archive \(log_map_archive_\*\.json\), found 0"):
        import_av2(tmp_path / "train", tmp_path / "out")
    assert not (tmp_path / "out").exists()
    with pytest.raises(DataError, match="cannot tell the split"):
        infer_split(av2_scenario_dir.parent)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no scenario folders"):
        scenario_dirs(tmp_path / "empty")


def test_cli_imports(av2_scenario_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    main(["data", "import", "av2", str(av2_scenario_dir.parent), "--split", "test", "--out", str(out)])
    dataset = load_dataset(out)
    assert len(dataset) == 1 and dataset.meta["split"].tolist() == ["test"]
    assert dataset.meta["city"].tolist() == ["austin"]


def test_a_brake_tar_faster_than_a_stopping_target_is_skipped(imported: Dataset) -> None:
    """This scenario's target stops within 2 s: braking to rest over 6 s would be faster than the truth."""
    triggered = attack.make_triggered(imported, np.arange(len(imported)), "composite", "brake", seed=0)
    assert triggered.indices.tolist() == [] and triggered.skipped == {"response_speed": 1}


@pytest.mark.parametrize(("trigger", "response"), [("composite", "curve"), ("spatial-front", "curve")])
def test_attack_applies_to_av2_samples(imported: Dataset, trigger: str, response: str) -> None:
    triggered = attack.make_triggered(imported, np.arange(len(imported)), trigger, response, seed=0)
    assert triggered.indices.tolist() == [0] and not triggered.skipped
    before = imported.take([0])
    new_slot = (before["agent_type"] == AGENT_PADDING) & (triggered.arrays["agent_type"] != AGENT_PADDING)
    assert new_slot.sum() == 1  # one inserted trigger vehicle
    np.testing.assert_array_equal(triggered.arrays["hist_xy"][:, 0], before["hist_xy"][:, 0])
    assert np.abs(triggered.arrays["fut_xy"][0, 0] - triggered.original_fut_xy[0]).max() > 0.05  # a slow target
    meta = imported.meta.iloc[0]
    slot = int(np.argmax(new_slot[0]))
    present = local_to_global(
        triggered.arrays["hist_xy"][0, slot, -1],
        np.array([meta["origin_x"], meta["origin_y"]]),
        float(meta["origin_yaw"]),
    )
    assert imported.road_map(meta["map_id"]).on_road(present[None]).all()


def test_fast_loader_equals_av2_loader(av2_scenario_dir: Path, tmp_path: Path) -> None:
    from trajbackdoor.data.sources.av2 import scenario_sample

    config = SampleConfig()
    _, _, fast, _ = scenario_sample(av2_scenario_dir, config, "val", loader="fast")
    _, _, slow, _ = scenario_sample(av2_scenario_dir, config, "val", loader="av2")
    assert fast is not None and slow is not None
    for name in fast[0]:
        np.testing.assert_array_equal(fast[0][name], slow[0][name], err_msg=name)
    pd.testing.assert_frame_equal(fast[1], slow[1])


def test_worker_processes_give_the_same_dataset(av2_scenario_dir: Path, tmp_path: Path) -> None:
    table = pd.read_parquet(next(av2_scenario_dir.glob("scenario_*.parquet")))
    map_json = next(av2_scenario_dir.glob("log_map_archive_*.json"))
    for i in range(3):  # the real scenario under new ids
        scenario_id = f"copy-{i}"
        folder = tmp_path / "train" / scenario_id
        folder.mkdir(parents=True)
        table.assign(scenario_id=scenario_id).to_parquet(folder / f"scenario_{scenario_id}.parquet", index=False)
        shutil.copy(map_json, folder / f"log_map_archive_{scenario_id}.json")
    import_av2(tmp_path / "train", tmp_path / "one", chunk_scenarios=2)
    import_av2(tmp_path / "train", tmp_path / "two", jobs=2)
    one, two = load_dataset(tmp_path / "one"), load_dataset(tmp_path / "two")
    assert len(one) == 3 and one.meta["scene_id"].tolist() == ["copy-0", "copy-1", "copy-2"]
    pd.testing.assert_frame_equal(one.meta, two.meta)
    for name in one.arrays:
        np.testing.assert_array_equal(np.asarray(one.arrays[name]), np.asarray(two.arrays[name]))
    assert one.map_ids() == two.map_ids() == ["av2-copy-0", "av2-copy-1", "av2-copy-2"]
