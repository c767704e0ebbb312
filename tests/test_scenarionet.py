"""ScenarioNet import on the 43 real nuScenes samples, and its refusal of bad input."""

from __future__ import annotations

import os
import pickle
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from trajbackdoor import load_dataset
from trajbackdoor.cli.app import main
from trajbackdoor.core.errors import DataError
from trajbackdoor.data.dataset import AGENT_TYPES, Dataset
from trajbackdoor.data.sources.scenarionet import import_scenarionet, load_scenario_pickle

N_REAL_SAMPLES = 43
PRESENT_INDEX = 20  # 10 Hz index of the present in the nuScenes conversion
STEP = 5  # 10 Hz -> 2 Hz


@pytest.fixture(scope="module")
def imported(scenarionet_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    out = tmp_path_factory.mktemp("scenarionet") / "nuscenes"
    report = import_scenarionet(scenarionet_dir, out)
    assert report.n_samples == N_REAL_SAMPLES and report.skipped == {}
    return load_dataset(out)


def _raw(scenarionet_dir: Path, dataset: Dataset, index: int) -> dict[str, Any]:
    return load_scenario_pickle(scenarionet_dir / str(dataset.meta["source_file"].iloc[index]))


def _to_frame(xy: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    """Independent of trajbackdoor.core.geometry: rotate by -yaw about the origin."""
    d = xy - origin
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def test_all_real_samples_imported_with_metadata(imported: Dataset) -> None:
    assert len(imported) == N_REAL_SAMPLES
    assert set(imported.meta["split"]) == {"val"}
    assert set(imported.meta["scene_id"]) == {"scene-0103"}
    assert imported.meta["sample_id"].is_unique
    # each file has its own coordinate frame, so its own map
    assert imported.meta["map_id"].nunique() == N_REAL_SAMPLES
    assert (imported.arrays["agent_type"][:, 0] == AGENT_TYPES["vehicle"]).all()
    assert imported.info["source"]["kind"] == "scenarionet"


def test_target_frame_and_positions_match_the_raw_pickle(imported: Dataset, scenarionet_dir: Path) -> None:
    for i in range(len(imported)):
        raw = _raw(scenarionet_dir, imported, i)
        target = str(imported.meta["target_id"].iloc[i])
        assert target in raw["metadata"]["tracks_to_predict"]
        state = raw["tracks"][target]["state"]
        origin = state["position"][PRESENT_INDEX, :2]
        yaw = float(state["heading"][PRESENT_INDEX])
        np.testing.assert_allclose(imported.meta[["origin_x", "origin_y"]].iloc[i], origin, atol=1e-9)
        assert imported.meta["origin_yaw"].iloc[i] == pytest.approx(yaw)
        # the present: target at the origin, heading +x
        np.testing.assert_allclose(imported.arrays["hist_xy"][i, 0, -1], [0.0, 0.0], atol=1e-4)
        assert imported.arrays["hist_yaw"][i, 0, -1] == pytest.approx(0.0, abs=1e-5)
        # 2 Hz aligned on the present: history 0, 5, ..., 20, future 25, ..., 80 (or the scenario's end)
        n_steps = len(state["valid"])
        hist_index = np.arange(PRESENT_INDEX - 4 * STEP, PRESENT_INDEX + 1, STEP)
        fut_index = np.arange(PRESENT_INDEX + STEP, PRESENT_INDEX + 12 * STEP + 1, STEP)
        in_scenario = fut_index < n_steps
        raw_valid = state["valid"] > 0.5
        np.testing.assert_array_equal(imported.arrays["hist_valid"][i, 0], raw_valid[hist_index])
        np.testing.assert_array_equal(
            imported.arrays["fut_valid"][i, 0, in_scenario], raw_valid[fut_index[in_scenario]]
        )
        assert not imported.arrays["fut_valid"][i, 0, ~in_scenario].any()
        hist_valid = imported.arrays["hist_valid"][i, 0]
        expected = _to_frame(state["position"][hist_index, :2], origin, yaw)
        np.testing.assert_allclose(imported.arrays["hist_xy"][i, 0][hist_valid], expected[hist_valid], atol=2e-3)
        fut_valid = imported.arrays["fut_valid"][i, 0]
        expected = _to_frame(state["position"][fut_index[in_scenario], :2], origin, yaw)
        np.testing.assert_allclose(
            imported.arrays["fut_xy"][i, 0, in_scenario][fut_valid[in_scenario]],
            expected[fut_valid[in_scenario]],
            atol=2e-3,
        )


def test_neighbours_are_real_tracks_at_the_same_times(imported: Dataset, scenarionet_dir: Path) -> None:
    """Every neighbour slot's present position is some raw track's position at index 20, same frame."""
    for i in range(0, len(imported), 7):
        raw = _raw(scenarionet_dir, imported, i)
        origin = imported.meta[["origin_x", "origin_y"]].iloc[i].to_numpy(dtype=float)
        yaw = float(imported.meta["origin_yaw"].iloc[i])
        present = np.stack([t["state"]["position"][PRESENT_INDEX, :2] for t in raw["tracks"].values()])
        seen = np.array([t["state"]["valid"][PRESENT_INDEX] > 0.5 for t in raw["tracks"].values()])
        candidates = _to_frame(present[seen], origin, yaw)
        slots = np.flatnonzero(imported.arrays["hist_valid"][i, :, -1])
        assert len(slots) >= 2
        for slot in slots:
            distance = np.linalg.norm(candidates - imported.arrays["hist_xy"][i, slot, -1], axis=1).min()
            assert distance < 2e-3


def test_lanes_follow_the_driving_direction(imported: Dataset, scenarionet_dir: Path) -> None:
    matched, matched_reversed, gaps = [], [], []
    for i in range(len(imported)):
        road_map = imported.road_map(str(imported.meta["map_id"].iloc[i]))
        raw = _raw(scenarionet_dir, imported, i)
        state = raw["tracks"][str(imported.meta["target_id"].iloc[i])]["state"]
        moving = (state["valid"] > 0.5) & (np.linalg.norm(state["velocity"], axis=1) > 2.0)
        if moving.any():
            xy, heading = state["position"][moving, :2], state["heading"][moving]
            matched.append(road_map.project(xy, heading)[0] >= 0)
            matched_reversed.append(road_map.project(xy, heading + np.pi)[0] >= 0)
        for lane in range(road_map.n_lanes):
            for successor in road_map.lane_successors(lane):
                gaps.append(np.linalg.norm(road_map.lane(lane)[-1] - road_map.lane(successor)[0]))
    # moving targets drive along lanes pointing their way; reversed lanes would match far less
    assert np.concatenate(matched).mean() >= 0.95
    assert np.concatenate(matched).mean() > np.concatenate(matched_reversed).mean() + 0.1
    # a successor starts where its lane ends
    assert len(gaps) > 100 and np.percentile(gaps, 99) < 1.5
    # the stored lane pieces keep the spacing in order
    lane_xy, lane_valid = imported.arrays["lane_xy"][:5], imported.arrays["lane_valid"][:5]
    step = np.linalg.norm(np.diff(lane_xy, axis=2), axis=-1)[lane_valid[..., 1:] & lane_valid[..., :-1]]
    assert step.max() <= imported.config.lane_spacing_m + 1e-3 and step.min() > 0


def test_real_targets_lie_on_the_drivable_area(imported: Dataset) -> None:
    from trajbackdoor.core.geometry import local_to_global

    on_road = []
    for i in range(len(imported)):
        road_map = imported.road_map(str(imported.meta["map_id"].iloc[i]))
        origin = imported.meta[["origin_x", "origin_y"]].iloc[i].to_numpy(dtype=float)
        yaw = float(imported.meta["origin_yaw"].iloc[i])
        for xy_name, valid_name in (("hist_xy", "hist_valid"), ("fut_xy", "fut_valid")):
            valid = imported.arrays[valid_name][i, 0]
            points = local_to_global(imported.arrays[xy_name][i, 0][valid], origin, yaw)
            on_road.append(road_map.on_road(points))
    assert np.concatenate(on_road).mean() >= 0.95


# ------------------------------------------------------------------------------ bad input


class _Hostile:
    """Pickles to a call of os.system: the restricted unpickler must never run it."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (os.system, (f"touch {self.marker}",))


def _write_pickle(path: Path, payload: Any) -> Path:
    with open(path, "wb") as f:
        pickle.dump(payload, f, protocol=4)
    return path


def _real_payload(scenarionet_dir: Path) -> tuple[str, dict[str, Any]]:
    first = sorted(scenarionet_dir.glob("*.pkl"))[0]
    payload = load_scenario_pickle(first)
    (target,) = payload["metadata"]["tracks_to_predict"]
    return target, payload


def _cli_import(src: Path, out: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str]:
    try:
        main(["data", "import", "scenarionet", str(src), "--out", str(out), *extra])
        code = 0
    except SystemExit as exit_info:
        code = int(exit_info.code or 0)
    return code, capsys.readouterr().err


def _assert_nothing_written(out: Path) -> None:
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}.tmp-*"))


def test_forbidden_global_is_refused_and_never_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    marker = tmp_path / "pwned"
    src = tmp_path / "src"
    src.mkdir()
    bad = _write_pickle(src / "hostile.pkl", {"id": "x", "metadata": _Hostile(marker)})
    with pytest.raises(DataError, match="system") as error:
        load_scenario_pickle(bad)
    assert "hostile.pkl" in str(error.value)
    out = tmp_path / "out"
    code, err = _cli_import(src, out, capsys)
    assert code == 2
    assert "hostile.pkl" in err and "system" in err and "Traceback" not in err
    assert not marker.exists()
    _assert_nothing_written(out)


def test_truncated_file_is_refused(scenarionet_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "src"
    src.mkdir()
    files = sorted(scenarionet_dir.glob("*.pkl"))[:2]
    shutil.copy(files[0], src / files[0].name)  # a good file first: the failure comes mid-import
    data = files[1].read_bytes()
    (src / files[1].name).write_bytes(data[: len(data) // 2])
    out = tmp_path / "out"
    code, err = _cli_import(src, out, capsys)
    assert code == 2 and files[1].name in err and "truncated" in err
    _assert_nothing_written(out)
    (src / "garbage.pkl").write_bytes(b"not a pickle at all")
    with pytest.raises(DataError, match=r"garbage\.pkl"):
        load_scenario_pickle(src / "garbage.pkl")


def test_missing_field_is_named(scenarionet_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    target, payload = _real_payload(scenarionet_dir)
    del payload["tracks"][target]["state"]["heading"]
    src = tmp_path / "src"
    src.mkdir()
    _write_pickle(src / "no_heading.pkl", payload)
    out = tmp_path / "out"
    code, err = _cli_import(src, out, capsys)
    assert code == 2 and "no_heading.pkl" in err and f"tracks/{target}/state/heading" in err
    _assert_nothing_written(out)
    _, payload = _real_payload(scenarionet_dir)
    del payload["metadata"]["tracks_to_predict"]
    _write_pickle(src / "no_heading.pkl", payload)
    with pytest.raises(DataError, match="metadata/tracks_to_predict"):
        import_scenarionet(src, out)
    _assert_nothing_written(out)


def test_nan_position_is_refused(scenarionet_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    target, payload = _real_payload(scenarionet_dir)
    payload["tracks"][target]["state"]["position"][37, 0] = np.nan
    src = tmp_path / "src"
    src.mkdir()
    _write_pickle(src / "nan.pkl", payload)
    out = tmp_path / "out"
    code, err = _cli_import(src, out, capsys)
    assert code == 2 and "nan.pkl" in err and f"tracks/{target}/state/position" in err and "index 37" in err
    _assert_nothing_written(out)


def test_skips_are_counted_and_strict_fails(
    scenarionet_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target, payload = _real_payload(scenarionet_dir)
    payload["tracks"][target]["state"]["valid"][PRESENT_INDEX] = 0.0
    src = tmp_path / "src"
    src.mkdir()
    _write_pickle(src / "unseen.pkl", payload)
    shutil.copy(sorted(scenarionet_dir.glob("*.pkl"))[1], src)
    report = import_scenarionet(src, tmp_path / "lenient")
    assert report.n_samples == 1
    assert report.skipped == {"target not observed at the present": 1}
    assert load_dataset(tmp_path / "lenient").info["skipped"] == {"target not observed at the present": 1}
    out = tmp_path / "strict"
    code, err = _cli_import(src, out, capsys, "--strict")
    assert code == 2 and "unseen.pkl" in err and "not observed" in err
    _assert_nothing_written(out)


def test_existing_output_is_refused(scenarionet_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    code, err = _cli_import(scenarionet_dir, out, capsys, "--limit", "1")
    assert code == 2 and "already exists" in err
    assert (out / "keep.txt").read_text() == "mine"


def test_cli_import_limit_and_split(scenarionet_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    code, _ = _cli_import(scenarionet_dir, out, capsys, "--limit", "3", "--split", "test")
    assert code == 0
    dataset = load_dataset(out)
    assert len(dataset) == 3 and set(dataset.meta["split"]) == {"test"}
