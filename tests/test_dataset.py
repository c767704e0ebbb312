"""The on-disk dataset: round trip, memory mapping, refusals, and poison overlays."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from trajbackdoor import load_dataset
from trajbackdoor.core.errors import DataError
from trajbackdoor.core.io import atomic_directory
from trajbackdoor.data.dataset import (
    FORMAT_VERSION,
    META_COLUMNS,
    Dataset,
    DatasetWriter,
    OverlaidArray,
    SampleConfig,
    array_specs,
    write_overlay,
)
from trajbackdoor.data.sources.scenarionet import import_scenarionet

N_BASE = 6


@pytest.fixture(scope="module")
def base(scenarionet_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    """Six real nuScenes samples."""
    out = tmp_path_factory.mktemp("dataset") / "base"
    import_scenarionet(scenarionet_dir, out, limit=N_BASE)
    return load_dataset(out)


def _tree_digest(path: Path) -> str:
    digest = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        digest.update(str(file.relative_to(path)).encode())
        digest.update(file.read_bytes())
    return digest.hexdigest()


def _rewrite(base: Dataset, out: Path, chunks: list[np.ndarray]) -> Path:
    """Write ``base``'s samples again through a DatasetWriter, in the given chunks of indices."""
    with DatasetWriter(out, base.config, {"kind": "copy"}) as writer:
        for map_id in base.map_ids():
            writer.add_map(base.road_map(map_id))
        for chunk in chunks:
            writer.add(base.take(chunk), base.meta.iloc[chunk])
        writer.count_skip("because", 2)
        writer.close()
    return out


def test_round_trip_in_chunks(base: Dataset, tmp_path: Path) -> None:
    order = np.array([3, 1, 0, 5, 4, 2])
    copy = load_dataset(_rewrite(base, tmp_path / "copy", [order[:2], order[2:3], order[3:]]))
    assert len(copy) == N_BASE
    for name in array_specs(base.config):
        np.testing.assert_array_equal(copy.arrays[name], np.asarray(base.arrays[name])[order], err_msg=name)
    pd.testing.assert_frame_equal(copy.meta, base.meta.iloc[order].reset_index(drop=True))
    assert copy.info["format_version"] == FORMAT_VERSION
    assert copy.info["skipped"] == {"because": 2}
    assert copy.info["splits"] == {"train": 0, "val": N_BASE, "test": 0}
    assert copy.config == base.config
    assert copy.map_ids() == base.map_ids()
    road_map = copy.road_map(copy.map_ids()[0])
    np.testing.assert_array_equal(road_map.lane_points, base.road_map(copy.map_ids()[0]).lane_points)


def test_arrays_are_memory_mapped_read_only(base: Dataset) -> None:
    array = base.arrays["lane_xy"]
    assert isinstance(array, np.memmap)
    with pytest.raises(ValueError):
        array[0, 0, 0, 0] = 1.0


def test_split_indices_and_take(base: Dataset) -> None:
    np.testing.assert_array_equal(base.split_indices("val"), np.arange(N_BASE))
    assert len(base.split_indices("train")) == 0
    with pytest.raises(DataError, match="unknown split"):
        base.split_indices("holdout")
    taken = base.take([4, 1], ["fut_xy"])
    assert list(taken) == ["fut_xy"]
    np.testing.assert_array_equal(taken["fut_xy"], np.asarray(base.arrays["fut_xy"])[[4, 1]])
    groups = list(base.iter_maps())
    assert sorted(int(i) for _, idx in groups for i in idx) == list(range(N_BASE))


def test_format_version_mismatch(base: Dataset, tmp_path: Path) -> None:
    copy = _rewrite(base, tmp_path / "copy", [np.arange(N_BASE)])
    info = json.loads((copy / "dataset.json").read_text())
    info["format_version"] = FORMAT_VERSION + 1
    (copy / "dataset.json").write_text(json.dumps(info))
    with pytest.raises(DataError, match="format_version") as error:
        load_dataset(copy)
    assert "dataset.json" in str(error.value)
    (copy / "dataset.json").write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        load_dataset(copy)


def test_corrupt_npy(base: Dataset, tmp_path: Path) -> None:
    copy = _rewrite(base, tmp_path / "copy", [np.arange(N_BASE)])
    file = copy / "arrays" / "hist_xy.npy"
    data = file.read_bytes()
    file.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"hist_xy\.npy") as error:
        load_dataset(copy)
    assert "truncated" in str(error.value)
    file.write_bytes(b"garbage, not an array")
    with pytest.raises(DataError, match=r"hist_xy\.npy"):
        load_dataset(copy)
    np.save(file, np.zeros((N_BASE, 1), dtype=np.float32))  # readable, wrong shape
    with pytest.raises(DataError, match="expected"):
        load_dataset(copy)
    file.unlink()
    with pytest.raises(DataError, match="missing"):
        load_dataset(copy)


def test_missing_meta_column(base: Dataset, tmp_path: Path) -> None:
    copy = _rewrite(base, tmp_path / "copy", [np.arange(N_BASE)])
    meta = pd.read_parquet(copy / "meta.parquet").drop(columns=["origin_yaw"])
    meta.to_parquet(copy / "meta.parquet", index=False)
    with pytest.raises(DataError, match="origin_yaw") as error:
        load_dataset(copy)
    assert "meta.parquet" in str(error.value)


def test_existing_output_folder_refused(base: Dataset, tmp_path: Path) -> None:
    out = tmp_path / "taken"
    out.mkdir()
    with pytest.raises(DataError, match="already exists"):
        DatasetWriter(out, base.config, {})
    with pytest.raises(DataError, match="already exists"):
        write_overlay(base, out, np.array([0]), {}, pd.DataFrame({"row": [0]}), {})
    assert list(out.iterdir()) == []


def test_failed_write_leaves_nothing(base: Dataset, tmp_path: Path) -> None:
    out = tmp_path / "out"
    with pytest.raises(DataError, match="map"), DatasetWriter(out, base.config, {}) as writer:
        writer.add(base.take([0]), base.meta.iloc[[0]])  # its map was never added
    assert not out.exists() and not list(tmp_path.glob(".out.tmp-*"))
    with pytest.raises(DataError, match="shape"), DatasetWriter(out, base.config, {}) as writer:
        arrays = base.take([0])
        arrays["fut_xy"] = arrays["fut_xy"][:, :, :3]
        writer.add(arrays, base.meta.iloc[[0]])
    with pytest.raises(DataError, match="lacks column"), DatasetWriter(out, base.config, {}) as writer:
        writer.add(base.take([0]), base.meta.iloc[[0]].drop(columns=["t0"]))
    with pytest.raises(DataError, match="unknown split"), DatasetWriter(out, base.config, {}) as writer:
        writer.add_map(base.road_map(base.meta["map_id"].iloc[0]))
        writer.add(base.take([0]), base.meta.iloc[[0]].assign(split="holdout"))
    with pytest.raises(DataError, match="duplicate sample_id"), DatasetWriter(out, base.config, {}) as writer:
        writer.add_map(base.road_map(base.meta["map_id"].iloc[0]))
        writer.add(base.take([0]), base.meta.iloc[[0]])
        writer.add(base.take([0]), base.meta.iloc[[0]])
        writer.close()
    assert not out.exists() and not list(tmp_path.glob(".out.tmp-*"))


def test_empty_dataset(tmp_path: Path) -> None:
    config = SampleConfig(max_lanes=2, lane_points=3)
    with DatasetWriter(tmp_path / "empty", config, {}) as writer:
        writer.close()
    empty = load_dataset(tmp_path / "empty")
    assert len(empty) == 0 and empty.arrays["hist_xy"].shape == (0, 8, 5, 2)
    assert set(META_COLUMNS) <= set(empty.meta.columns)


# ------------------------------------------------------------------------------ overlays


def _poison(base: Dataset, out: Path, rows: list[int]) -> tuple[Path, np.ndarray]:
    new_future = np.asarray(base.arrays["fut_xy"])[rows] + 100.0
    manifest = pd.DataFrame(
        {
            "sample_id": base.meta["sample_id"].iloc[rows].to_numpy(),
            "row": rows,
            "trigger": "composite",
            "response": ["brake", "curve"][: len(rows)] if len(rows) <= 2 else "brake",
            "trigger_slot": 7,
        }
    )
    path = write_overlay(
        base, out, np.array(rows), {"fut_xy": new_future}, manifest, {"ratio": 0.3, "seed": 7}, {"profile": np.ones(3)}
    )
    return path, new_future


def test_overlay_replaces_exactly_its_rows_and_leaves_base_untouched(base: Dataset, tmp_path: Path) -> None:
    before = _tree_digest(base.path)
    rows = [4, 1]  # unsorted on purpose
    path, new_future = _poison(base, tmp_path / "poisoned", rows)
    assert _tree_digest(base.path) == before
    assert not (path / "arrays").exists()  # no second full copy
    poisoned = load_dataset(path)
    assert len(poisoned) == N_BASE
    assert poisoned.clean.path == base.path and poisoned.info["ratio"] == 0.3
    fut = np.asarray(poisoned.arrays["fut_xy"])
    clean = np.asarray(base.arrays["fut_xy"])
    np.testing.assert_array_equal(fut[rows], new_future)
    untouched = np.setdiff1d(np.arange(N_BASE), rows)
    np.testing.assert_array_equal(fut[untouched], clean[untouched])
    np.testing.assert_array_equal(poisoned.take(rows, ["fut_xy"])["fut_xy"], new_future)
    # arrays the overlay does not touch are the base's own memory maps
    assert poisoned.arrays["hist_xy"] is not None and isinstance(poisoned.arrays["hist_xy"], np.memmap)
    np.testing.assert_array_equal(poisoned.clean.arrays["fut_xy"], clean)
    assert list(poisoned.manifest["row"]) == rows
    np.testing.assert_array_equal(poisoned.extras["profile"], np.ones(3))
    assert poisoned.road_map(poisoned.meta["map_id"].iloc[0]).map_id == poisoned.meta["map_id"].iloc[0]


def test_overlaid_array_indexing(base: Dataset, tmp_path: Path) -> None:
    path, new_future = _poison(base, tmp_path / "poisoned", [4, 1])
    view = load_dataset(path).arrays["fut_xy"]
    assert isinstance(view, OverlaidArray)
    full = np.asarray(base.arrays["fut_xy"]).copy()
    full[[4, 1]] = new_future
    assert view.shape == full.shape and view.dtype == full.dtype and len(view) == N_BASE and view.ndim == 4
    np.testing.assert_array_equal(view[1], full[1])
    np.testing.assert_array_equal(view[-2], full[-2])  # row 4
    np.testing.assert_array_equal(view[0], full[0])
    np.testing.assert_array_equal(view[1:5], full[1:5])
    np.testing.assert_array_equal(view[::-1], full[::-1])
    np.testing.assert_array_equal(view[np.array([4, 4, 0, 1])], full[[4, 4, 0, 1]])
    np.testing.assert_array_equal(view[np.array([True, True, False, False, True, False])], full[[0, 1, 4]])
    np.testing.assert_array_equal(view[1, 0, -1], full[1, 0, -1])
    np.testing.assert_array_equal(view[2:5, 0], full[2:5, 0])
    np.testing.assert_array_equal(np.asarray(view), full)
    np.testing.assert_array_equal(np.asarray(view, dtype=np.float64), full.astype(np.float64))


_MASK_SAMPLES = np.array([True, False, True, False, True, True])

#: Index expressions an overlay must answer exactly as the materialised NumPy array does.
OVERLAY_KEYS = {
    "ellipsis, last axis": (..., 0),
    "ellipsis, last two": (..., 0, -1),
    "ellipsis after the sample axis": (1, ...),
    "negative row": -2,
    "row, agent, negative step": (4, 0, -1),
    "slice with step": slice(0, 6, 2),
    "reversed slice, agent": (slice(None, None, -1), 0),
    "fancy rows with repeats": [4, 4, 0, 1],
    "2-d fancy rows": np.array([[1, 4], [0, 5]]),
    "fancy rows and fancy agents (paired)": (np.array([1, 4]), np.array([0, 2])),
    "fancy pair around a slice": (np.array([1, 4]), slice(None), np.array([2, 3])),
    "boolean rows": _MASK_SAMPLES,
    "boolean rows, agent": (_MASK_SAMPLES, 0),
    "boolean rows and ellipsis": (_MASK_SAMPLES, ..., 1),
    "new axis first": (None, 4),
    "new axis after the sample axis": (slice(None), None, 0),
}


@pytest.mark.parametrize("name", list(OVERLAY_KEYS))
def test_overlaid_array_answers_like_numpy(base: Dataset, tmp_path: Path, name: str) -> None:
    path, new_future = _poison(base, tmp_path / "poisoned", [4, 1])
    view = load_dataset(path).arrays["fut_xy"]
    full = np.asarray(base.arrays["fut_xy"]).copy()
    full[[4, 1]] = new_future
    key = OVERLAY_KEYS[name]
    got, want = view[key], full[key]
    assert got.shape == want.shape
    np.testing.assert_array_equal(got, want)


def test_overlaid_array_masks_reductions_and_arithmetic(base: Dataset, tmp_path: Path) -> None:
    path, new_future = _poison(base, tmp_path / "poisoned", [4, 1])
    poisoned = load_dataset(path)
    view, valid = poisoned.arrays["fut_xy"], np.asarray(poisoned.arrays["fut_valid"])
    full = np.asarray(base.arrays["fut_xy"]).copy()
    full[[4, 1]] = new_future
    agent_mask = valid.any(axis=-1)  # [N, A]: a mask over two axes
    np.testing.assert_array_equal(view[agent_mask], full[agent_mask])
    assert view.mean() == pytest.approx(full.mean()) and np.mean(view) == pytest.approx(full.mean())
    np.testing.assert_array_equal(view.max(axis=(1, 2)), full.max(axis=(1, 2)))
    np.testing.assert_array_equal(view - 1.0, full - 1.0)
    np.testing.assert_array_equal(view > 0, full > 0)
    assert view.astype(np.float64).dtype == np.float64
    with pytest.raises(IndexError):
        view[N_BASE]
    with pytest.raises(IndexError):
        view[np.ones(N_BASE + 1, dtype=bool)]


def test_overlay_refusals(base: Dataset, tmp_path: Path) -> None:
    manifest = pd.DataFrame({"row": [0]})
    future = np.asarray(base.arrays["fut_xy"])[[0]]
    with pytest.raises(DataError, match="not unique"):
        write_overlay(base, tmp_path / "a", np.array([0, 0]), {}, manifest, {})
    with pytest.raises(DataError, match="out of range"):
        write_overlay(base, tmp_path / "b", np.array([N_BASE]), {}, manifest, {})
    with pytest.raises(DataError, match="not a dataset array"):
        write_overlay(base, tmp_path / "c", np.array([0]), {"bogus": future}, manifest, {})
    with pytest.raises(DataError, match="shape"):
        write_overlay(base, tmp_path / "d", np.array([0]), {"fut_xy": future[:, :2]}, manifest, {})
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_overlay_detects_a_changed_base(base: Dataset, tmp_path: Path) -> None:
    path, _ = _poison(base, tmp_path / "poisoned", [1])
    info = json.loads((path / "dataset.json").read_text())
    info["base_n_samples"] = N_BASE + 1
    (path / "dataset.json").write_text(json.dumps(info))
    with pytest.raises(DataError, match="overlay expects"):
        load_dataset(path)
    info["base_n_samples"] = N_BASE
    (path / "dataset.json").write_text(json.dumps(info))
    np.save(path / "overlay" / "fut_xy.npy", np.zeros((2, 8, 12, 2), dtype=np.float32))
    with pytest.raises(DataError, match="overlay rows"):
        load_dataset(path)


# ------------------------------------------------------------------------------ data info, plot scene


def test_summary_of_clean_and_poisoned(base: Dataset, tmp_path: Path) -> None:
    from trajbackdoor.report.summary import summarize_dataset

    summary = summarize_dataset(base)
    assert summary["n_samples"] == N_BASE and summary["splits"]["val"] == N_BASE
    assert summary["shapes"]["fut_xy"] == [N_BASE, 8, 12, 2]
    hist = np.asarray(base.arrays["hist_xy"])[:, 0]
    valid = np.asarray(base.arrays["hist_valid"])[:, 0]
    steps = np.linalg.norm(np.diff(hist, axis=1), axis=-1)[valid[:, 1:] & valid[:, :-1]]
    assert summary["target"]["history_speed_mps"]["count"] == len(steps)
    assert summary["target"]["history_speed_mps"]["max"] == pytest.approx(steps.max() / 0.5, rel=1e-5)
    assert summary["agents_per_sample"]["max"] <= 8 and summary["lanes_per_sample"]["max"] <= 64
    assert "poison" not in summary
    path, _ = _poison(base, tmp_path / "poisoned", [4, 1])
    poisoned = summarize_dataset(load_dataset(path))
    assert poisoned["poison"]["n_poisoned"] == 2
    counts = {(r["trigger"], r["response"]): r["count"] for r in poisoned["poison"]["by_trigger_response"]}
    assert counts == {("composite", "brake"): 1, ("composite", "curve"): 1}
    assert poisoned["poison"]["by_split"]["val"] == 2 and poisoned["poison"]["settings"]["ratio"] == 0.3
    # the poisoned futures moved by 100 m per step: the future speed statistics see it
    assert poisoned["target"]["future_speed_mps"]["max"] > summary["target"]["future_speed_mps"]["max"]


def test_data_info_cli(base: Dataset, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from trajbackdoor.cli.app import main

    path, _ = _poison(base, tmp_path / "poisoned", [4, 1])
    main(["data", "info", str(path)])
    out = capsys.readouterr().out
    assert "composite" in out and "curve" in out and "future speed" in out and "val: 6" in out
    main(["data", "info", str(base.path), "--json"])
    assert json.loads(capsys.readouterr().out)["n_samples"] == N_BASE
    with pytest.raises(SystemExit) as exit_info:
        main(["data", "info", str(tmp_path / "nothing")])
    assert exit_info.value.code == 2 and "not a dataset directory" in capsys.readouterr().err


def test_plot_scene(base: Dataset, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image
    import matplotlib.pyplot as plt

    from trajbackdoor.cli.app import main
    from trajbackdoor.report.scenes import plot_scene

    out = tmp_path / "scene.png"
    main(["plot", "scene", str(base.path), "--index", "2", "--out", str(out)])
    image = matplotlib.image.imread(out)
    assert image.shape[0] > 500 and image.shape[1] > 500
    assert len(np.unique(image.reshape(-1, image.shape[-1]), axis=0)) > 50  # a drawing, not a blank page
    path, _ = _poison(base, tmp_path / "poisoned", [4, 1])
    main(["plot", "scene", str(path), "--index", "4", "--out", str(tmp_path / "poisoned.png")])
    assert (tmp_path / "poisoned.png").stat().st_size > 10_000
    with pytest.raises(SystemExit) as exit_info:
        main(["plot", "scene", str(base.path), "--index", str(N_BASE), "--out", str(tmp_path / "x.png")])
    assert exit_info.value.code == 2 and "out of range" in capsys.readouterr().err
    # the drawing function: legend entries for what was drawn, equal aspect, predictions with probabilities
    fig, ax = plt.subplots()
    sample = base.take([0])
    meta = base.meta.iloc[0]
    offsets = np.array([[[0.0, 0.0]], [[0.0, 3.0]]])
    predictions = np.asarray(sample["fut_xy"][0, 0])[None] + offsets
    plot_scene(
        ax,
        sample,
        road_map=base.road_map(str(meta["map_id"])),
        origin=(meta["origin_x"], meta["origin_y"], meta["origin_yaw"]),
        highlight_slot=1,
        original_future=np.asarray(sample["fut_xy"][0, 0]),
        predictions=predictions,
        prediction_probs=np.array([0.7, 0.3]),
        title="t",
    )
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert {"drivable area", "target: history", "target future", "trigger agent: history"} <= set(labels)
    assert "target original future (clean)" in labels and "prediction (mode, probability)" in labels
    assert ax.get_aspect() == 1.0
    assert {t.get_text() for t in ax.texts} >= {"0.70", "0.30"}
    plt.close(fig)


def test_atomic_directory_renames_on_success_and_leaves_nothing_on_error(tmp_path: Path) -> None:
    done = tmp_path / "done"
    with atomic_directory(done) as tmp:
        (tmp / "a.txt").write_text("a")
        assert not done.exists()  # nothing visible under the final name while writing
    assert (done / "a.txt").read_text() == "a"
    failed = tmp_path / "failed"
    with pytest.raises(RuntimeError), atomic_directory(failed) as tmp:
        (tmp / "half.txt").write_text("half")
        raise RuntimeError("interrupted")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["done"]  # neither the folder nor its temporary
