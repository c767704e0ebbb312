"""The SUMO source, on real (small) SUMO runs: splits, frames, positions, teleports, lanes, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import trajbackdoor
from trajbackdoor.cli.app import main
from trajbackdoor.core.errors import DataError
from trajbackdoor.core.geometry import global_to_local, local_to_global, wrap_angle
from trajbackdoor.data.dataset import SPLITS, SampleConfig
from trajbackdoor.data.sources import sumo


def _cli(*args: str) -> int:
    """Run the command line in-process (as ``python -m trajbackdoor.cli.app`` would); its exit status."""
    try:
        main(list(args))
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> trajbackdoor.data.dataset.Dataset:
    """The tiny preset, end to end through the command line."""
    out = tmp_path_factory.mktemp("tiny") / "ds"
    assert _cli("data", "simulate", "--preset", "tiny", "--network", "grid", "--seed", "7", "--out", str(out)) == 0
    return trajbackdoor.load_dataset(str(out))


@pytest.fixture(scope="module")
def raw_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """One short run kept at the low level: the FCD file, its road map, and the samples built from it."""
    work = tmp_path_factory.mktemp("run")
    net, _ = sumo.prepare_network("grid", work)
    road_map = sumo.road_map_from_net(net, "grid")
    run_dir = work / "train"
    run_dir.mkdir()
    run = sumo.RunConfig(warmup_s=60.0)
    fcd, _, stats, _ = sumo.simulate_run(net, sumo.NETWORKS["grid"], run_dir, 11, 150.0, run)
    arrays, metas, skipped = _convert(sumo.read_fcd(fcd), road_map, run)
    return {"fcd": fcd, "map": road_map, "arrays": arrays, "meta": metas, "skipped": skipped, "stats": stats}


def _convert(
    tracks: sumo.RunTracks, road_map: sumo.RoadMap, run: sumo.RunConfig
) -> tuple[dict[str, np.ndarray], pd.DataFrame, dict[str, int]]:
    chunks: list[tuple[dict[str, np.ndarray], pd.DataFrame]] = []
    skipped: dict[str, int] = {}

    def skip(reason: str, count: int) -> None:
        skipped[reason] = skipped.get(reason, 0) + count

    sumo.convert_run(tracks, road_map, SampleConfig(), run, "train", "t", lambda a, m: chunks.append((a, m)), skip)
    arrays = {name: np.concatenate([c[0][name] for c in chunks]) for name in chunks[0][0]}
    return arrays, pd.concat([c[1] for c in chunks], ignore_index=True), skipped


# ----------------------------------------------------------------------------------- the dataset


def test_tiny_preset_has_three_splits_from_separate_runs(tiny_dataset: trajbackdoor.data.dataset.Dataset) -> None:
    ds = tiny_dataset
    assert all(ds.info["splits"][s] > 100 for s in SPLITS)
    runs = {r["split"]: r for r in ds.info["source"]["runs"]}
    assert sorted(runs) == sorted(SPLITS)
    seeds = [r["seed"] for r in ds.info["source"]["runs"]]
    assert len(set(seeds)) == len(seeds) >= 3  # one run (or more) per split, each with its own seed
    scenes = {s: set(ds.meta.loc[ds.split_indices(s), "scene_id"]) for s in SPLITS}
    assert not (scenes["train"] & scenes["val"]) and not (scenes["train"] & scenes["test"])
    assert ds.info["source"]["sumo_version"] == "1.28.0"
    assert "teleports" in runs["train"]["sumo_statistics"]
    assert ds.map_ids() == ["grid"]
    for split in SPLITS:  # the seed of each split appears in its command lines
        sim = runs[split]["commands"][-1]
        assert sim[sim.index("--seed") + 1] == str(runs[split]["seed"])


def test_target_frame_origin_and_heading(tiny_dataset: trajbackdoor.data.dataset.Dataset) -> None:
    a = tiny_dataset.take(np.arange(len(tiny_dataset)), ["hist_xy", "hist_yaw", "hist_valid", "fut_xy", "fut_valid"])
    assert a["hist_valid"][:, 0].all() and a["fut_valid"][:, 0].all()  # whole window observed
    np.testing.assert_allclose(a["hist_xy"][:, 0, -1], 0.0, atol=1e-5)
    np.testing.assert_allclose(a["hist_yaw"][:, 0, -1], 0.0, atol=1e-5)
    # a moving target drives along +x: its next position lies ahead, not to the side
    step = a["fut_xy"][:, 0, 0]
    moving = np.linalg.norm(step, axis=-1) > 1.0
    assert moving.mean() > 0.3
    assert (step[moving, 0] > 0).all()
    # SUMO's angle is the lane tangent at the front bumper: in tight junction turns it can lag the
    # body heading by a few tenths of a radian, so a few sharp turners step sideways
    assert (np.abs(step[moving, 1]) < 0.3 * step[moving, 0] + 0.2).mean() > 0.99


def test_vehicle_sizes_and_types(tiny_dataset: trajbackdoor.data.dataset.Dataset) -> None:
    a = tiny_dataset.take(np.arange(len(tiny_dataset)), ["agent_type", "agent_size"])
    lengths = {round(float(v), 2) for v in a["agent_size"][:, 0, 0]}
    assert lengths <= {t[0] for t in sumo.CAR_TYPES.values()} and len(lengths) >= 2
    assert (a["agent_type"][:, 0] == 0).all()


def test_lanes_in_driving_order(tiny_dataset: trajbackdoor.data.dataset.Dataset) -> None:
    a = tiny_dataset.take(np.arange(min(len(tiny_dataset), 600)), ["lane_xy", "lane_valid"])
    xy, valid = a["lane_xy"], a["lane_valid"]
    step = np.linalg.norm(np.diff(xy, axis=2), axis=-1)
    pair = valid[:, :, 1:] & valid[:, :, :-1]
    assert (step[pair] <= 2.0 + 1e-3).all() and (step[pair] > 1e-3).all()
    assert np.median(step[pair]) == pytest.approx(2.0, abs=1e-3)
    # the target's own lane passes near the origin pointing along +x
    direction = np.arctan2(np.diff(xy[..., 1], axis=2), np.diff(xy[..., 0], axis=2))
    near = pair & (np.linalg.norm(xy[:, :, :-1], axis=-1) < 2.0)
    along = near & (np.abs(wrap_angle(direction)) < np.deg2rad(30))
    assert along.any(axis=(1, 2)).mean() > 0.97
    against = near & (np.abs(wrap_angle(direction - np.pi)) < np.deg2rad(30))
    assert against.any(axis=(1, 2)).mean() < along.any(axis=(1, 2)).mean() / 3


def test_targets_on_drivable_area(tiny_dataset: trajbackdoor.data.dataset.Dataset) -> None:
    ds = tiny_dataset
    road_map = ds.road_map("grid")
    origin = ds.meta[["origin_x", "origin_y"]].to_numpy()
    assert road_map.on_road(origin).mean() > 0.99
    a = ds.take(np.arange(len(ds)), ["fut_xy"])
    yaw = ds.meta["origin_yaw"].to_numpy()
    future = local_to_global(a["fut_xy"][:, 0], origin[:, None, :], yaw[:, None])
    assert road_map.on_road(future, tolerance_m=0.5).mean() > 0.99
    # the lane graph runs through junctions: every junction lane has a way in and out
    internal = np.char.startswith(road_map.lane_ids.astype(str), ":")
    assert internal.any()
    n_succ = np.diff(road_map.successor_offsets)[internal]
    n_pred = np.diff(road_map.predecessor_offsets)[internal]
    assert (n_succ > 0).all() and (n_pred > 0).all()


def test_real_osm_network(tmp_path: Path) -> None:
    """Ingolstadt (an OSM network shipped with SUMO, gzipped): samples on its roads, lanes along +x."""
    out = sumo.simulate_dataset(tmp_path / "in", "ingolstadt", {"train": 1.0}, seed=2, run=sumo.RunConfig(warmup_s=30))
    ds = trajbackdoor.load_dataset(str(out))
    assert len(ds) > 50 and ds.map_ids() == ["ingolstadt"]
    assert ds.info["source"]["network_file"] == "$SUMO_HOME/tools/game/fkk_in/ingolstadt.net.xml.gz"
    road_map = ds.road_map("ingolstadt")
    assert road_map.on_road(ds.meta[["origin_x", "origin_y"]].to_numpy()).all()
    a = ds.take(np.arange(len(ds)), ["lane_xy", "lane_valid"])
    xy, valid = a["lane_xy"], a["lane_valid"]
    pair = valid[:, :, 1:] & valid[:, :, :-1]
    direction = np.arctan2(np.diff(xy[..., 1], axis=2), np.diff(xy[..., 0], axis=2))
    near = pair & (np.linalg.norm(xy[:, :, :-1], axis=-1) < 2.0)
    assert (near & (np.abs(wrap_angle(direction)) < np.deg2rad(30))).any(axis=(1, 2)).mean() > 0.95


# --------------------------------------------------------------------------- against the raw run


def test_positions_match_raw_tracks(raw_run: dict[str, object]) -> None:
    """Samples = raw FCD (front bumper, compass angle) converted independently and transformed."""
    arrays, meta = raw_run["arrays"], raw_run["meta"]
    assert isinstance(arrays, dict) and isinstance(meta, pd.DataFrame) and len(meta) > 50
    fcd = pd.read_parquet(raw_run["fcd"])  # type: ignore[arg-type]
    length = fcd["vehicle_type"].map({k: v[0] for k, v in sumo.CAR_TYPES.items()}).to_numpy()
    compass = np.deg2rad(fcd["vehicle_angle"].to_numpy(dtype=np.float64))
    # compass angle: 0 = north (+y), 90 = east (+x)
    fcd["cx"] = fcd["vehicle_x"] - 0.5 * length * np.sin(compass)
    fcd["cy"] = fcd["vehicle_y"] - 0.5 * length * np.cos(compass)
    fcd["yaw"] = np.arctan2(np.cos(compass), np.sin(compass))
    by_key = fcd.set_index(["vehicle_id", "timestep_time"]).sort_index()
    rng = np.random.default_rng(0)
    for i in rng.choice(len(meta), size=40, replace=False):
        row = meta.iloc[i]
        times = row.t0 + 0.5 * np.arange(-4, 13)
        vehicle = row.target_id.split("~")[0]  # "~k": the k-th piece of a track cut by a jump
        track = by_key.loc[[(vehicle, t) for t in times]]
        present = track.iloc[4]
        np.testing.assert_allclose([row.origin_x, row.origin_y], [present.cx, present.cy], atol=1e-6)
        assert abs(wrap_angle(row.origin_yaw - present.yaw)) < 1e-6
        local = global_to_local(track[["cx", "cy"]].to_numpy(), [present.cx, present.cy], present.yaw)
        got = np.concatenate([arrays["hist_xy"][i, 0], arrays["fut_xy"][i, 0]])
        np.testing.assert_allclose(got, local, atol=2e-3)
        # every neighbour at the present is some vehicle's centre at that time
        at_t0 = fcd[fcd["timestep_time"] == row.t0]
        others = global_to_local(at_t0[["cx", "cy"]].to_numpy(), [present.cx, present.cy], present.yaw)
        for slot in np.flatnonzero(arrays["hist_valid"][i, 1:, -1]) + 1:
            assert np.linalg.norm(others - arrays["hist_xy"][i, slot, -1], axis=-1).min() < 2e-3


def test_teleports_are_dropped_and_counted(raw_run: dict[str, object]) -> None:
    """A vehicle moved 150 m (as a teleport does) loses exactly the windows that straddle the jump."""
    fcd = pd.read_parquet(raw_run["fcd"])  # type: ignore[arg-type]
    road_map = raw_run["map"]
    run = sumo.RunConfig(warmup_s=60.0)
    clean_tracks = sumo.read_fcd(raw_run["fcd"])  # type: ignore[arg-type]
    _, _, clean_windows = sumo.candidate_windows(clean_tracks, 17, run.stride_frames, 120)
    assert clean_windows.all()
    # pick the vehicle with the longest record after the warm-up and teleport it in the middle
    late = fcd[fcd["timestep_time"] >= 60.0]
    victim = late["vehicle_id"].value_counts().index[0]
    times = np.sort(fcd.loc[fcd["vehicle_id"] == victim, "timestep_time"].to_numpy())
    first_t = max(times[0], 60.0)
    n_windows = int((times[-1] - first_t - 8.0) // 8.5) + 1
    assert n_windows >= 3
    jump_t = first_t + (n_windows // 2) * 8.5 + 4.0  # inside a window, not at its edge
    moved = fcd.copy()
    after = (moved["vehicle_id"] == victim) & (moved["timestep_time"] >= jump_t)
    moved.loc[after, "vehicle_x"] += 150.0
    path = Path(str(raw_run["fcd"])).with_name("fcd-teleport.parquet")
    moved.to_parquet(path)
    tracks = sumo.read_fcd(path)
    arrays, meta, skipped = _convert(tracks, road_map, run)  # type: ignore[arg-type]
    assert skipped.get(sumo.SKIP_JUMP, 0) == 1  # only the window that straddles the jump
    victims = meta[meta["target_id"].isin([victim, f"{victim}~1"])]
    assert len(victims) >= 1
    for _, row in victims.iterrows():
        assert not (row.t0 - 2.0 < jump_t <= row.t0 + 6.0)
    # no kept target moves faster than the network allows between two frames
    xy = np.concatenate([arrays["hist_xy"][:, 0], arrays["fut_xy"][:, 0]], axis=1)
    assert np.linalg.norm(np.diff(xy, axis=1), axis=-1).max() < 12.0


def test_real_teleports_counted_and_strict(tmp_path: Path) -> None:
    """Vehicles teleported by SUMO itself (patience of 1 s at red lights) are dropped; --strict fails."""
    run = sumo.RunConfig(warmup_s=30.0, time_to_teleport_s=1.0)
    out = tmp_path / "tele"
    sumo.simulate_dataset(out, "grid", {"train": 0.5}, seed=1, run=run)
    ds = trajbackdoor.load_dataset(str(out))
    teleports = ds.info["source"]["runs"][0]["sumo_statistics"]["teleports"]["total"]
    assert teleports > 0 and ds.info["skipped"].get(sumo.SKIP_JUMP, 0) > 0
    a = ds.take(np.arange(len(ds)), ["hist_xy", "fut_xy"])
    xy = np.concatenate([a["hist_xy"][:, 0], a["fut_xy"][:, 0]], axis=1)
    assert np.linalg.norm(np.diff(xy, axis=1), axis=-1).max() < 12.0
    with pytest.raises(DataError, match="strict"):
        sumo.simulate_dataset(tmp_path / "strict", "grid", {"train": 0.5}, seed=1, run=run, strict=True)
    assert list(tmp_path.iterdir()) == [out]  # nothing half-written


# ------------------------------------------------------------------------ determinism and errors


def test_same_seed_same_dataset(tmp_path: Path) -> None:
    run = sumo.RunConfig(warmup_s=30.0)
    paths = [
        sumo.simulate_dataset(tmp_path / name, "grid", {"train": 0.5, "test": 0.5}, seed=seed, run=run)
        for name, seed in (("a", 5), ("b", 5))
    ]
    a, b = (trajbackdoor.load_dataset(str(p)) for p in paths)
    assert len(a) > 100 and len(a) == len(b)
    for name in a.arrays:
        np.testing.assert_array_equal(np.asarray(a.arrays[name]), np.asarray(b.arrays[name]))
    pd.testing.assert_frame_equal(a.meta, b.meta)
    info_a, info_b = (json.loads((p / "dataset.json").read_text()) for p in paths[:2])
    info_a.pop("code_version"), info_b.pop("code_version")  # others may commit between the two runs
    assert info_a == info_b
    # the two splits are different runs: no target is at the same place at the same time in both
    train, test = a.meta.iloc[a.split_indices("train")], a.meta.iloc[a.split_indices("test")]
    both = train.merge(test, on=["target_id", "t0"])
    apart = np.hypot(both["origin_x_x"] - both["origin_x_y"], both["origin_y_x"] - both["origin_y_y"])
    assert len(both) > 20 and (apart < 0.01).mean() < 0.1  # same departure edge and time: rare


def test_unknown_network_names_it(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="'atlantis'"):
        sumo.simulate_dataset(tmp_path / "x", "atlantis", {"train": 1.0})
    assert not (tmp_path / "x").exists()


def test_existing_output_refused(tmp_path: Path) -> None:
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "keep.txt").write_text("mine")
    with pytest.raises(DataError, match="already exists"):
        sumo.simulate_dataset(tmp_path / "x", "grid", {"train": 1.0})
    assert [p.name for p in (tmp_path / "x").iterdir()] == ["keep.txt"]


def test_cli_bad_input_exit_status_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _cli("data", "simulate", "--network", "atlantis", "--minutes", "1", "--out", str(tmp_path / "x")) == 2
    err = capsys.readouterr().err
    assert "atlantis" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()
    (tmp_path / "y").mkdir()
    assert _cli("data", "simulate", "--preset", "tiny", "--out", str(tmp_path / "y")) == 2
    assert "already exists" in capsys.readouterr().err
    assert _cli("data", "simulate", "--preset", "huge", "--out", str(tmp_path / "z")) == 2
    assert "huge" in capsys.readouterr().err
    assert _cli("data", "simulate", "--minutes", "-3", "--out", str(tmp_path / "z")) == 2
    assert "--minutes" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["y"]
