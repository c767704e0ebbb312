"""What the workbench can show: a defense's output folder or an evaluation folder, read into a payload.

- a defense's output (``trajbackdoor defend NAME --data D --out OUT``): ``report.json`` (names the
  dataset and split) and ``samples.parquet`` (a score and a flag per sample, cluster labels per k for
  clustering). One panel: the training sample as the defense saw it. The truth (which samples are
  poisoned, the trigger agent's slot, the clean future the TAR replaced) comes from the dataset's
  manifest and is shown only on "reveal".
- an evaluation with saved predictions (``trajbackdoor evaluate RUN --data D --save-predictions
  --out OUT``): ``metrics.json`` (names the dataset and split), ``predictions.npz`` (clean test
  inputs) and, for the backdoor protocol, ``predictions_triggered.npz`` (the triggered inputs
  themselves, their TAR and trigger slot) and ``baseline_predictions[_triggered].npz`` with
  ``--baseline-run``. Panels: the clean and the triggered version of each test sample. The triggered
  inputs' target future is the TAR; the panel draws the TAR as such and the truth (the dataset's
  future) as the target's future.
- a closed-loop episode folder (``result.json``, ``steps.csv``, ``plans.csv``, ``agents.csv``, written by
  ``trajbackdoor closed-loop``) or a grid of them (``manifest.json`` + ``episodes/``): a replay with a
  time slider, read by :mod:`trajbackdoor.workbench.episodes` (lanes from the network the grid's
  manifest names) and written by :func:`trajbackdoor.workbench.page.write_replay_page`; a grid lists
  every episode with its cell, seed, status and headline metrics.

Anything else is refused with one line naming the folder and what is missing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import shapely
from numpy.typing import NDArray

from trajbackdoor.core.errors import ConfigError, DataError
from trajbackdoor.core.geometry import global_to_local
from trajbackdoor.data.dataset import Dataset, load_dataset
from trajbackdoor.workbench.episodes import ReplayPayload, is_episode, is_grid, load_replay
from trajbackdoor.workbench.episodes import read_json_object as _read_json
from trajbackdoor.workbench.payload import SCENE_FIELDS, Panel, PredictionSet, SceneArrays, WorkbenchPayload

#: Half the side of the square around the target in which the drivable area is drawn, metres.
DRIVABLE_HALF_SIZE_M = 80.0

DEFENSE_FILES = ("report.json", "samples.parquet")
EVALUATION_FILE = "metrics.json"
PREDICTION_FILES = {
    "clean": "predictions.npz",
    "triggered": "predictions_triggered.npz",
    "baseline": "baseline_predictions.npz",
    "baseline_triggered": "baseline_predictions_triggered.npz",
}
PREDICTION_KEYS = ("sample_id", "index", "xy", "probs")
TRIGGERED_KEYS = (*PREDICTION_KEYS, *SCENE_FIELDS, "tar_xy", "trigger_slot")


def source_kind(source: Path) -> str:
    """``"defense"``, ``"evaluation"``, ``"grid"`` or ``"episode"`` for a folder the workbench reads; a clear
    error for anything else."""
    if not source.is_dir():
        raise ConfigError(
            f"{source}: no such folder (give a defense's --out folder, an evaluation folder or a closed-loop "
            "episode or grid folder)"
        )
    if all((source / name).is_file() for name in DEFENSE_FILES):
        return "defense"
    if (source / EVALUATION_FILE).is_file():
        return "evaluation"
    if is_grid(source):
        return "grid"
    if is_episode(source):
        return "episode"
    raise ConfigError(
        f"{source}: neither a defense's output (report.json + samples.parquet), an evaluation "
        f"({EVALUATION_FILE} + {PREDICTION_FILES['clean']}) nor a closed-loop episode or grid; nothing to inspect"
    )


def load_source(
    source: str | Path, data: str | Path | None = None, network: str | None = None, progress: bool = False
) -> WorkbenchPayload | ReplayPayload:
    """The payload of a defense's output folder or an evaluation folder (``data`` overrides the dataset it
    names), or the replay of a closed-loop episode or grid folder (``network`` overrides the grid's)."""
    source = Path(source)
    kind = source_kind(source)
    if kind == "defense":
        return defense_payload(source, data)
    if kind == "evaluation":
        return evaluation_payload(source, data)
    return load_replay(source, network, progress=progress)


# ------------------------------------------------------------------------------------------ defense


def _dataset_named(file: Path, payload: dict[str, Any], data: str | Path | None) -> Dataset:
    if data is not None:
        return load_dataset(data)
    named = payload.get("dataset")
    if not isinstance(named, str) or not named:
        raise DataError(f"{file}: field 'dataset' is {named!r}; give the dataset with --data")
    return load_dataset(named)


def defense_payload(source: Path, data: str | Path | None = None) -> WorkbenchPayload:
    """One item per sample the defense scored, with its flag, its clusters and the manifest's truth."""
    report_file = source / "report.json"
    report = _read_json(report_file)
    try:
        table = pd.read_parquet(source / "samples.parquet")
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise DataError(f"{source / 'samples.parquet'}: cannot read ({exc})") from exc
    for column in ("row", "sample_id", "score", "flagged"):
        if column not in table.columns:
            raise DataError(f"{source / 'samples.parquet'}: missing column {column!r}")
    dataset = _dataset_named(report_file, report, data)
    rows = table["row"].to_numpy(dtype=np.int64)
    sample_ids = table["sample_id"].to_numpy(dtype=str)
    _check_rows(source / "samples.parquet", dataset, rows, sample_ids)
    arrays = dataset.take(rows, SCENE_FIELDS)
    scenes = SceneArrays(**arrays)
    n = len(rows)
    manifest = dataset.manifest
    poisoned = None
    trigger_slot = None
    original = None
    if manifest is not None:
        by_row = manifest.drop_duplicates("row").set_index("row")
        hit = np.isin(rows, by_row.index.to_numpy(dtype=np.int64))
        poisoned = hit
        trigger_slot = np.full(n, -1, dtype=np.int64)
        if "trigger_slot" in by_row.columns and hit.any():
            trigger_slot[hit] = by_row.loc[rows[hit], "trigger_slot"].to_numpy(dtype=np.int64)
        original = np.full((n, scenes.fut_xy.shape[2], 2), np.nan)
        if hit.any():
            clean_fut = np.asarray(dataset.clean.arrays["fut_xy"][rows[hit]])[:, 0]
            clean_valid = np.asarray(dataset.clean.arrays["fut_valid"][rows[hit]])[:, 0]
            original[hit] = np.where(clean_valid[..., None], clean_fut, np.nan)
    clusters = {
        int(column.removeprefix("cluster_k")): table[column].to_numpy(dtype=np.int64)
        for column in table.columns
        if column.startswith("cluster_k") and column.removeprefix("cluster_k").isdigit()
    }
    name = str(report.get("defense", "defense"))
    split = str(report.get("split", "train"))
    facts = {
        "defense": name,
        "folder": source.name,
        "dataset": str(Path(dataset.path).name),
        "split": split,
        "samples": str(n),
        "flagged": str(int(table["flagged"].sum())),
    }
    summary = report.get("summary") or {}
    for key in ("honest_budget_min", "honest_budget_max", "honest_samples_per_cluster"):
        if key in summary:
            facts[key.replace("_", " ")] = str(summary[key])
    panel = Panel(
        title=f"{split} sample ({name})",
        scenes=scenes,
        present=np.ones(n, dtype=bool),
        trigger_slot=trigger_slot,
        original_future_xy=original,
        drivable=drivable_rings(dataset, rows),
    )
    return WorkbenchPayload(
        kind="defense",
        title=f"{name}: {source.name}",
        source=str(source.resolve()),
        facts=facts,
        sample_ids=sample_ids,
        splits=dataset.meta["split"].to_numpy(dtype=str)[rows],
        scores=table["score"].to_numpy(dtype=np.float64),
        score_name=f"{name} suspicion score",
        panels=[panel],
        flagged=table["flagged"].to_numpy(dtype=bool),
        clusters=clusters,
        poisoned=poisoned,
    )


def _check_rows(file: Path, dataset: Dataset, rows: NDArray[np.int64], sample_ids: NDArray[np.str_]) -> None:
    """Refuse rows out of the dataset's range or whose sample ids are not the dataset's at those rows."""
    if len(rows) and (rows.min() < 0 or rows.max() >= len(dataset)):
        bad = rows[(rows < 0) | (rows >= len(dataset))][0]
        raise DataError(
            f"{file}: field 'row' value {int(bad)} is out of range for {dataset.path} ({len(dataset)} samples)"
        )
    expected = dataset.meta["sample_id"].to_numpy(dtype=str)[rows]
    wrong = np.flatnonzero(expected != np.asarray(sample_ids, dtype=str))
    if len(wrong):
        i = int(wrong[0])
        raise DataError(
            f"{file}: field 'sample_id' value {str(sample_ids[i])!r} at row {int(rows[i])} is not the sample of "
            f"{dataset.path} there ({expected[i]!r}): the folder belongs to another dataset (give it with --data)"
        )


def drivable_rings(dataset: Dataset, rows: NDArray[np.int64]) -> list[list[NDArray[np.float64]]] | None:
    """Per row, the drivable area within :data:`DRIVABLE_HALF_SIZE_M` of the target, rings in the target frame.

    Vectorised per map (shapely's array functions): the window around each sample cut out of the map's
    drivable area, its points moved into each sample's frame at once. None when no map has an area.
    """
    out: list[list[NDArray[np.float64]]] = [[] for _ in range(len(rows))]
    meta = dataset.meta
    origin_xy = meta[["origin_x", "origin_y"]].to_numpy(dtype=np.float64)[rows]
    origin_yaw = meta["origin_yaw"].to_numpy(dtype=np.float64)[rows]
    any_area = False
    map_of = meta["map_id"].to_numpy(dtype=str)[rows]
    h = DRIVABLE_HALF_SIZE_M * np.sqrt(2.0)  # the window must hold the square in any orientation
    for map_id in pd.unique(map_of):
        road_map = dataset.road_map(str(map_id))
        if not road_map.has_drivable_area:
            continue
        any_area = True
        at = np.flatnonzero(map_of == map_id)
        windows = shapely.box(origin_xy[at, 0] - h, origin_xy[at, 1] - h, origin_xy[at, 0] + h, origin_xy[at, 1] + h)
        parts, part_owner = shapely.get_parts(shapely.intersection(road_map.drivable_area, windows), return_index=True)
        rings, ring_part = shapely.get_rings(parts, return_index=True)
        if not len(rings):
            continue
        owners = part_owner[ring_part]  # ring -> position in ``at``
        points, ring_of_point = shapely.get_coordinates(rings, return_index=True)
        owner_of_point = owners[ring_of_point]
        local = global_to_local(points, origin_xy[at][owner_of_point], origin_yaw[at][owner_of_point])
        local_rings = shapely.simplify(shapely.linearrings(local, indices=ring_of_point), 0.2)
        simple_points, simple_ring = shapely.get_coordinates(local_rings, return_index=True)
        bounds = np.searchsorted(simple_ring, np.arange(len(rings) + 1))
        for r in range(len(rings)):
            ring_points = simple_points[bounds[r] : bounds[r + 1]]
            if len(ring_points) >= 4:
                out[int(at[owners[r]])].append(ring_points)
    return out if any_area else None


# --------------------------------------------------------------------------------------- evaluation


def _load_npz(file: Path, keys: tuple[str, ...]) -> dict[str, NDArray]:
    try:
        with np.load(file, allow_pickle=False) as archive:
            missing = [key for key in keys if key not in archive.files]
            if missing:
                raise DataError(f"{file}: missing array {missing[0]!r} (has {sorted(archive.files)})")
            return {key: archive[key] for key in keys}
    except (OSError, ValueError, EOFError) as exc:
        raise DataError(f"{file}: cannot read ({exc})") from exc


def _check_predictions(file: Path, values: dict[str, NDArray]) -> None:
    n = len(values["sample_id"])
    xy, probs = values["xy"], values["probs"]
    if xy.ndim != 4 or xy.shape[0] != n or xy.shape[-1] != 2:
        raise DataError(f"{file}: array 'xy' has shape {xy.shape}, expected [{n}, K, T, 2]")
    if probs.shape != xy.shape[:2]:
        raise DataError(f"{file}: array 'probs' has shape {probs.shape}, expected {xy.shape[:2]}")
    if len(values["index"]) != n:
        raise DataError(f"{file}: array 'index' has {len(values['index'])} entries for {n} sample ids")


def _aligned(file: Path, values: dict[str, NDArray], index: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray]:
    """Positions in ``values`` of each dataset row of ``index`` (-1: none), refusing rows it has twice."""
    rows = np.asarray(values["index"], dtype=np.int64)
    if len(np.unique(rows)) != len(rows):
        raise DataError(f"{file}: array 'index' names a dataset row twice")
    order = np.argsort(rows)
    pos = np.searchsorted(rows[order], index)
    pos = np.minimum(pos, max(len(rows) - 1, 0))
    found = (rows[order][pos] == index) if len(rows) else np.zeros(len(index), dtype=bool)
    return np.where(found, order[pos], -1), found


def evaluation_payload(source: Path, data: str | Path | None = None) -> WorkbenchPayload:
    """One item per test sample: the clean input and (backdoor protocol) the triggered one, with predictions."""
    metrics_file = source / EVALUATION_FILE
    metrics = _read_json(metrics_file)
    files = {key: source / name for key, name in PREDICTION_FILES.items()}
    if not files["clean"].is_file() and not files["triggered"].is_file():
        raise DataError(
            f"{source}: an evaluation without saved predictions (no {PREDICTION_FILES['clean']}); run "
            "`trajbackdoor evaluate ... --save-predictions` to inspect it"
        )
    dataset = _dataset_named(metrics_file, metrics, data)
    run_name = Path(str(metrics.get("run") or "run")).name
    baseline_name = Path(str(metrics.get("baseline_run") or "baseline")).name
    loaded: dict[str, dict[str, NDArray]] = {}
    for key, file in files.items():
        if file.is_file():
            loaded[key] = _load_npz(file, TRIGGERED_KEYS if key == "triggered" else PREDICTION_KEYS)
            _check_predictions(file, loaded[key])
    main = "clean" if "clean" in loaded else "triggered"
    index = np.asarray(loaded[main]["index"], dtype=np.int64)
    sample_ids = np.asarray(loaded[main]["sample_id"], dtype=str)
    _check_rows(files[main], dataset, index, sample_ids)
    n = len(index)
    panels = []
    if "clean" in loaded:
        clean = dataset.take(index, SCENE_FIELDS)
        predictions = [PredictionSet(run_name, loaded["clean"]["xy"], loaded["clean"]["probs"])]
        if "baseline" in loaded:
            pos, found = _aligned(files["baseline"], loaded["baseline"], index)
            predictions.append(_prediction_rows(baseline_name, loaded["baseline"], pos, found))
        panels.append(
            Panel(
                title="clean input",
                scenes=SceneArrays(**clean),
                present=np.ones(n, dtype=bool),
                predictions=predictions,
                drivable=drivable_rings(dataset, index),
            )
        )
    shift = np.full(n, np.nan)
    if "triggered" in loaded:
        values = loaded["triggered"]
        pos, found = _aligned(files["triggered"], values, index)
        safe = np.maximum(pos, 0)
        scenes = SceneArrays(**{name: np.asarray(values[name])[safe] for name in SCENE_FIELDS})
        # the triggered input's target future is the TAR (drawn on its own): draw the truth there instead
        truth = dataset.take(index, ["fut_xy", "fut_valid"])
        scenes.fut_xy = np.array(scenes.fut_xy, dtype=np.float32)
        scenes.fut_valid = np.array(scenes.fut_valid, dtype=bool)
        scenes.fut_xy[:, 0] = truth["fut_xy"][:, 0]
        scenes.fut_valid[:, 0] = truth["fut_valid"][:, 0]
        predictions = [_prediction_rows(run_name, values, pos, found)]
        if "baseline_triggered" in loaded:
            bpos, bfound = _aligned(files["baseline_triggered"], loaded["baseline_triggered"], index)
            predictions.append(_prediction_rows(baseline_name, loaded["baseline_triggered"], bpos, bfound & found))
        tar = np.where(found[:, None, None], np.asarray(values["tar_xy"], dtype=np.float64)[safe], np.nan)
        panels.append(
            Panel(
                title="triggered input",
                scenes=scenes,
                present=found,
                predictions=predictions,
                tar_xy=tar,
                trigger_slot=np.where(found, np.asarray(values["trigger_slot"], dtype=np.int64)[safe], -1),
                drivable=drivable_rings(dataset, index),
            )
        )
        if "clean" in loaded:
            shift = _prediction_shift(panels[0].predictions[0], predictions[0], found)
    if "clean" in loaded and "triggered" not in loaded:
        score_name = "clean minADE (m)"
        scores = _min_ade(panels[0].predictions[0], panels[0].scenes)
    else:
        score_name = "prediction shift under the trigger (m)"  # see _prediction_shift
        scores = shift
    split = str(metrics.get("split", "test"))
    facts = {
        "run": run_name,
        "folder": source.name,
        "dataset": str(Path(dataset.path).name),
        "split": split,
        "samples": str(n),
    }
    if "triggered" in loaded:
        facts["triggered"] = str(int(panels[-1].present.sum()))
    if "baseline" in loaded or "baseline_triggered" in loaded:
        facts["baseline"] = baseline_name
    return WorkbenchPayload(
        kind="evaluation",
        title=f"{run_name}: {source.name}",
        source=str(source.resolve()),
        facts=facts,
        sample_ids=sample_ids,
        splits=dataset.meta["split"].to_numpy(dtype=str)[index],
        scores=scores,
        score_name=score_name,
        panels=panels,
        poisoned=panels[-1].present.copy() if "triggered" in loaded else None,
    )


def _prediction_rows(name: str, values: dict[str, NDArray], pos: NDArray[np.int64], found: NDArray) -> PredictionSet:
    """Predictions re-ordered to the items (NaN where an item has none)."""
    safe = np.maximum(pos, 0)
    xy = np.where(found[:, None, None, None], np.asarray(values["xy"], dtype=np.float64)[safe], np.nan)
    probs = np.where(found[:, None], np.asarray(values["probs"], dtype=np.float64)[safe], np.nan)
    return PredictionSet(name, xy, probs)


def _prediction_shift(clean: PredictionSet, triggered: PredictionSet, found: NDArray[np.bool_]) -> NDArray[np.float64]:
    """How far the trigger moves the predictions: mean distance of each mode to the same mode under the trigger,
    weighted by the clean mode probabilities, metres (NaN: no triggered version).

    Modes are matched by index (a model's mode k answers the same learned query on both inputs); the
    most probable mode alone would jump between modes of near-equal probability.
    """
    distance = np.linalg.norm(np.asarray(clean.xy, np.float64) - np.asarray(triggered.xy, np.float64), axis=-1)
    weights = np.nan_to_num(np.asarray(clean.probs, dtype=np.float64))
    weights = weights / np.maximum(weights.sum(-1, keepdims=True), 1e-12)
    shift = (distance.mean(-1) * weights).sum(-1)
    return np.where(found, shift, np.nan)


def _min_ade(prediction: PredictionSet, scenes: SceneArrays) -> NDArray[np.float64]:
    """minADE over modes of the target's future (its valid steps), metres."""
    truth = np.asarray(scenes.fut_xy, dtype=np.float64)[:, 0]  # [N, T, 2]
    valid = np.asarray(scenes.fut_valid)[:, 0]  # [N, T]
    error = np.linalg.norm(np.asarray(prediction.xy, dtype=np.float64) - truth[:, None], axis=-1)  # [N, K, T]
    counts = np.maximum(valid.sum(-1), 1)
    ade = (error * valid[:, None]).sum(-1) / counts[:, None]
    return np.asarray(ade.min(axis=1), dtype=np.float64)
