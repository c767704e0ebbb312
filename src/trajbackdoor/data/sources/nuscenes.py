"""The nuScenes prediction challenge, read through nuscenes-devkit, into target-centric samples.

What the devkit does and what this module adds:

- ``get_prediction_challenge_split`` gives the official ``{instance}_{sample}`` tokens of a split
  (32,186 train / 8,560 train_val / 9,041 val on v1.0-trainval; ``mini_train`` / ``mini_val`` on
  v1.0-mini, where ``train`` and ``val`` are read as those);
- ``NuScenes`` loads the 13 tables and :class:`~nuscenes.prediction.PredictHelper` gives each
  keyframe's annotations and each target's history (2 s) and future (6 s). All agents of a scene
  are placed on the scene's keyframe clock (2 Hz) by sample token, so every agent is aligned on the
  present time (an agent missing at a keyframe is a gap, never a shift), and the target's window
  is exactly what ``PredictHelper.get_past_for_agent`` / ``get_future_for_agent`` return;
- neighbours are chosen from the history only (:func:`~trajbackdoor.data.builder.build_samples`);
- ``NuScenesMap`` gives lanes and lane connectors (arcline paths discretised by the devkit, in
  driving order) with their ``connectivity`` (outgoing lanes = successors) and the drivable area.
  Connectivity entries that point at a token that is neither a lane nor a connector exist in the
  released maps (nuscenes-devkit issues #415, #885); they are dropped and counted.

Dataset splits: ``train`` -> train, ``train_val`` -> val, ``val`` -> test (the challenge's test
labels are hidden, so its val set is the test set), overridable.

Agents: vehicles, cyclists (``vehicle.bicycle``, ``vehicle.motorcycle``), pedestrians and animals
("other"); movable and static objects (cones, barriers, debris) are not road users and are left
out so they do not take neighbour slots. Sizes: nuScenes stores [width, length, height].

Memory and restarts: samples are streamed in shards of whole scenes into a work folder beside the
output (``.<out>.partial/``); a killed import started again with the same arguments skips the
shards already written; the finished dataset is assembled from the shards by
:class:`~trajbackdoor.data.dataset.DatasetWriter` one shard at a time. The devkit itself holds the
tables in memory (that is how it works); the samples are never all in memory.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import shapely
from numpy.typing import NDArray

from trajbackdoor.core.errors import DataError
from trajbackdoor.core.io import check_output_free
from trajbackdoor.data.builder import SceneTracks, build_samples
from trajbackdoor.data.dataset import AGENT_TYPES, SPLITS, DatasetWriter, SampleConfig, array_specs
from trajbackdoor.data.maps import RoadMap
from trajbackdoor.data.sources.base import ImportReport, Source, register_source

#: The tables ``NuScenes()`` loads, each ``<dataroot>/<version>/<table>.json``.
NUSCENES_TABLES = (
    "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
    "sample_annotation", "sample_data", "scene", "sensor", "visibility",
)  # fmt: skip
#: Challenge split -> dataset split (train / val / test).
DEFAULT_DATASET_SPLIT = {"train": "train", "train_val": "val", "val": "test", "mini_train": "train", "mini_val": "test"}
#: nuScenes category prefixes -> agent types; longest prefix wins; no match = not a road user.
CATEGORY_AGENT_TYPES = {
    "vehicle.": "vehicle",
    "vehicle.bicycle": "cyclist",
    "vehicle.motorcycle": "cyclist",
    "human.pedestrian.": "pedestrian",
    "animal": "other",
}
#: Spacing of the devkit's arcline-path discretisation; RoadMap resamples to 1 m afterwards.
LANE_DISCRETISATION_M = 0.5
#: nuScenes annotates keyframes at 2 Hz: the dataset clock of this source.
KEYFRAME_DT_S = 0.5
HISTORY_S = 2.0
FUTURE_S = 6.0
DEFAULT_SHARD_INSTANCES = 1024
WORK_FORMAT = 1


# ------------------------------------------------------------------------------------ input checks


def check_dataroot(dataroot: Path, version: str) -> None:
    """Name the first missing table or file before the devkit fails on it with a bare assertion."""
    if not dataroot.is_dir():
        raise DataError(f"{dataroot}: nuScenes dataroot not found")
    table_root = dataroot / version
    if not table_root.is_dir():
        raise DataError(f"{table_root}: no table folder for version {version!r}")
    missing = [t for t in NUSCENES_TABLES if not (table_root / f"{t}.json").is_file()]
    if missing:
        raise DataError(f"{table_root / (missing[0] + '.json')}: missing nuScenes table {missing[0]!r}")
    scenes_file = prediction_scenes_file(dataroot)
    if not scenes_file.is_file():
        raise DataError(f"{scenes_file}: missing (the prediction challenge split ships with the map expansion)")


def prediction_scenes_file(dataroot: Path) -> Path:
    return dataroot / "maps" / "prediction" / "prediction_scenes.json"


def challenge_split_name(version: str, split: str) -> str:
    """The devkit's split name: on v1.0-mini ``train`` / ``val`` mean ``mini_train`` / ``mini_val``."""
    if split not in DEFAULT_DATASET_SPLIT:
        raise DataError(f"unknown nuScenes split {split!r}; use one of {sorted(DEFAULT_DATASET_SPLIT)}")
    if version.endswith("mini"):
        if split == "train_val":
            raise DataError(f"version {version!r} has no train_val split; use train (mini_train) or val (mini_val)")
        return {"train": "mini_train", "val": "mini_val"}.get(split, split)
    if split.startswith("mini_"):
        raise DataError(f"split {split!r} belongs to v1.0-mini, not {version!r}")
    return split


def load_nuscenes(dataroot: Path, version: str) -> Any:
    """``NuScenes(version, dataroot)``, its failures turned into errors that name the file."""
    from nuscenes.nuscenes import NuScenes

    check_dataroot(dataroot, version)
    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except AssertionError as exc:  # e.g. "map mask <file> does not exist"
        raise DataError(f"{dataroot / version}: nuScenes tables rejected by the devkit: {exc}") from exc
    except json.JSONDecodeError as exc:
        bad = _first_unreadable_table(dataroot / version)
        raise DataError(f"{bad}: not valid JSON ({exc})") from exc
    except KeyError as exc:
        raise DataError(
            f"{dataroot / version}: tables are inconsistent: a record refers to token {exc} that does not exist"
        ) from exc


def _first_unreadable_table(table_root: Path) -> Path:
    for table in NUSCENES_TABLES:
        try:
            json.loads((table_root / f"{table}.json").read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            return table_root / f"{table}.json"
    return table_root


def challenge_tokens(nusc: Any, helper: Any, dataroot: Path, split: str) -> list[tuple[str, str]]:
    """The split's (instance, sample) pairs, each checked to be an annotation of the loaded tables."""
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    scenes_file = prediction_scenes_file(dataroot)
    try:
        tokens = get_prediction_challenge_split(split, dataroot=str(dataroot))
    except json.JSONDecodeError as exc:
        raise DataError(f"{scenes_file}: not valid JSON ({exc})") from exc
    except AttributeError as exc:
        raise DataError(f"{scenes_file}: expected an object mapping scene names to token lists") from exc
    pairs = []
    for token in tokens:
        instance, sep, sample = str(token).partition("_")
        if not sep:
            raise DataError(f"{scenes_file}: token {token!r} is not '<instance>_<sample>'")
        if (sample, instance) not in helper.inst_sample_to_ann:
            if instance not in nusc._token2ind["instance"]:
                why = f"instance token {instance!r} does not exist in instance.json"
            elif sample not in nusc._token2ind["sample"]:
                why = f"sample token {sample!r} does not exist in sample.json"
            else:
                why = f"instance {instance!r} has no annotation in sample {sample!r}"
            raise DataError(f"{scenes_file}: token {token!r}: {why}")
        pairs.append((instance, sample))
    return pairs


# ------------------------------------------------------------------------------------------- maps


def load_road_map(dataroot: Path, location: str) -> tuple[RoadMap, int]:
    """The map of ``location`` through ``NuScenesMap``: (RoadMap, dangling connections dropped).

    A lane or connector without a ``connectivity`` entry or without an arcline path is an
    inconsistent map and raises :class:`DataError` naming the file, layer and token.
    """
    from nuscenes.map_expansion.map_api import NuScenesMap, locations

    path = dataroot / "maps" / "expansion" / f"{location}.json"
    if location not in locations:
        raise DataError(f"log.json: unknown map location {location!r}; the devkit knows {sorted(locations)}")
    if not path.is_file():
        raise DataError(f"{path}: missing map expansion file for location {location!r}")
    try:
        nmap = NuScenesMap(dataroot=str(dataroot), map_name=location)
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from exc
    except KeyError as exc:
        raise DataError(f"{path}: missing layer or token {exc}") from exc
    except Exception as exc:  # the devkit raises a bare Exception for outdated map versions
        raise DataError(f"{path}: rejected by NuScenesMap: {exc}") from exc
    tokens = [record["token"] for record in nmap.lane + nmap.lane_connector]
    for token in tokens:
        if token not in nmap.connectivity:
            raise DataError(f"{path}: lane {token!r} has no entry in layer 'connectivity'")
        if not nmap.arcline_path_3.get(token):
            raise DataError(f"{path}: lane {token!r} has no arcline path in layer 'arcline_path_3'")
    poses = nmap.discretize_lanes(tokens, LANE_DISCRETISATION_M)
    index = {token: i for i, token in enumerate(tokens)}
    successors: list[list[int]] = []
    dropped = 0
    for token in tokens:
        outgoing = nmap.connectivity[token].get("outgoing")
        if not isinstance(outgoing, list):
            raise DataError(f"{path}: connectivity of lane {token!r} has no 'outgoing' list")
        known = [index[o] for o in outgoing if o in index]
        dropped += len(outgoing) - len(known)
        successors.append(known)
    centerlines = [np.asarray(poses[token], dtype=np.float64)[:, :2] for token in tokens]
    polygons = []
    for record in nmap.drivable_area:
        for polygon_token in record["polygon_tokens"]:
            polygon = nmap.extract_polygon(polygon_token)
            polygons.append(polygon if polygon.is_valid else shapely.make_valid(polygon))
    road_map = RoadMap.from_lanes(location, centerlines, tokens, successors, polygons, resample_spacing_m=1.0)
    return road_map, dropped


# ---------------------------------------------------------------------------------------- scenes


def agent_type_of(category: str) -> int | None:
    """The agent type code of a nuScenes category name; ``None`` for non-road-users."""
    best = max((p for p in CATEGORY_AGENT_TYPES if category.startswith(p)), key=len, default=None)
    return None if best is None else AGENT_TYPES[CATEGORY_AGENT_TYPES[best]]


def quaternion_yaw_rad(wxyz: NDArray[np.floating]) -> NDArray[np.float64]:
    """Yaw of quaternions ``[..., 4]`` (w, x, y, z): the devkit's ``quaternion_yaw``, vectorised."""
    q = np.asarray(wxyz, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def scene_sample_tokens(nusc: Any, scene_token: str) -> list[str]:
    """The scene's keyframes in time order (following ``next`` from ``first_sample_token``)."""
    scene = nusc.get("scene", scene_token)
    tokens = []
    token = scene["first_sample_token"]
    while token:
        tokens.append(token)
        token = nusc.get("sample", token)["next"]
        if len(tokens) > 10_000:
            raise DataError(f"sample.json: the 'next' links of scene {scene['name']!r} form a cycle")
    return tokens


def scene_tracks(
    nusc: Any, helper: Any, scene_token: str, keep_instances: set[str]
) -> tuple[SceneTracks, dict[str, int], dict[str, int]]:
    """All road users of a scene on its keyframe clock: (tracks, sample -> frame, instance -> agent).

    Instances in ``keep_instances`` (the targets) are kept whatever their category.
    """
    samples = scene_sample_tokens(nusc, scene_token)
    frame_of = {token: f for f, token in enumerate(samples)}
    timestamps = np.array([nusc.get("sample", token)["timestamp"] for token in samples], dtype=np.float64)
    rows: list[tuple[str, int]] = []
    values: list[list[float]] = []
    category_of: dict[str, str] = {}
    for frame, token in enumerate(samples):
        for ann in helper.get_annotations_for_sample(token):
            instance = ann["instance_token"]
            category_of[instance] = ann["category_name"]
            rows.append((instance, frame))
            values.append([*ann["translation"][:2], *ann["rotation"], ann["size"][1], ann["size"][0]])
    instances = sorted(i for i, c in category_of.items() if i in keep_instances or agent_type_of(c) is not None)
    agent_of = {instance: a for a, instance in enumerate(instances)}
    m, f = len(instances), len(samples)
    xy = np.full((m, f, 2), np.nan)
    yaw = np.zeros((m, f))
    valid = np.zeros((m, f), dtype=bool)
    size = np.zeros((m, 2), dtype=np.float32)
    if rows:
        table = np.asarray(values, dtype=np.float64)
        agent = np.array([agent_of.get(i, -1) for i, _ in rows], dtype=np.int64)
        frames = np.array([fr for _, fr in rows], dtype=np.int64)
        keep = agent >= 0
        agent, frames, table = agent[keep], frames[keep], table[keep]
        xy[agent, frames] = table[:, 0:2]
        yaw[agent, frames] = quaternion_yaw_rad(table[:, 2:6])
        valid[agent, frames] = True
        size[agent] = table[:, 6:8]  # length, width
    types = np.array(
        [t if (t := agent_type_of(category_of[i])) is not None else AGENT_TYPES["other"] for i in instances],
        dtype=np.int8,
    )
    tracks = SceneTracks(
        scene_id=nusc.get("scene", scene_token)["name"],
        map_id=_location(nusc, scene_token),
        agent_ids=np.asarray(instances, dtype=np.str_),
        xy=xy,
        yaw_rad=yaw,
        valid=valid,
        agent_type=types,
        size_m=size,
        frame_time_s=(timestamps - timestamps[0]) * 1e-6,
    )
    tracks.check()
    return tracks, frame_of, agent_of


def _location(nusc: Any, scene_token: str) -> str:
    return str(nusc.get("log", nusc.get("scene", scene_token)["log_token"])["location"])


def target_window_mask(
    helper: Any, pairs: Sequence[tuple[str, str]], frame_of: dict[str, int], config: SampleConfig
) -> NDArray[np.bool_]:
    """[n, H + T]: the frames of each target's window that PredictHelper returns (and the present)."""
    h, t = config.history_frames, config.future_frames
    mask = np.zeros((len(pairs), h + t), dtype=bool)
    history_s = (h - 1) * config.dt_s
    future_s = t * config.dt_s
    for row, (instance, sample) in enumerate(pairs):
        present = frame_of[sample]
        mask[row, h - 1] = True
        for records, lo, hi in (
            (helper.get_past_for_agent(instance, sample, history_s, False, just_xy=False), 0, h - 1),
            (helper.get_future_for_agent(instance, sample, future_s, False, just_xy=False), h, h + t),
        ):
            for record in records:
                column = frame_of[record["sample_token"]] - present + h - 1
                if lo <= column < hi:
                    mask[row, column] = True
    return mask


def build_scene_samples(
    nusc: Any,
    helper: Any,
    scene_token: str,
    pairs: Sequence[tuple[str, str]],
    road_map: RoadMap,
    config: SampleConfig,
    split: str,
) -> tuple[dict[str, NDArray], pd.DataFrame]:
    """The samples of the challenge pairs of one scene, in the order given."""
    tracks, frame_of, agent_of = scene_tracks(nusc, helper, scene_token, {i for i, _ in pairs})
    target = np.array([agent_of[i] for i, _ in pairs], dtype=np.int64)
    present = np.array([frame_of[s] for _, s in pairs], dtype=np.int64)
    arrays, meta = build_samples(tracks, road_map, target, present, config, split)
    mask = target_window_mask(helper, pairs, frame_of, config)
    h = config.history_frames
    arrays["hist_valid"][:, 0] &= mask[:, :h]
    arrays["fut_valid"][:, 0] &= mask[:, h:]
    for name, valid in (("hist", arrays["hist_valid"]), ("fut", arrays["fut_valid"])):
        arrays[f"{name}_xy"][~valid] = 0.0
        arrays[f"{name}_yaw"][~valid] = 0.0
    meta["instance_token"] = [i for i, _ in pairs]
    meta["sample_token"] = [s for _, s in pairs]
    return arrays, meta


# ---------------------------------------------------------------------------------------- shards


def plan_shards(
    nusc: Any, pairs: Sequence[tuple[str, str]], shard_instances: int
) -> list[list[tuple[str, list[tuple[str, str]]]]]:
    """Group pairs by scene (first-appearance order) and scenes into shards of about ``shard_instances``."""
    by_scene: dict[str, list[tuple[str, str]]] = {}
    for pair in pairs:
        by_scene.setdefault(nusc.get("sample", pair[1])["scene_token"], []).append(pair)
    shards: list[list[tuple[str, list[tuple[str, str]]]]] = [[]]
    count = 0
    for scene_token, scene_pairs in by_scene.items():
        if count >= shard_instances:
            shards.append([])
            count = 0
        shards[-1].append((scene_token, scene_pairs))
        count += len(scene_pairs)
    return [s for s in shards if s]


def work_dir_for(out: Path) -> Path:
    """Where the shards of an import into ``out`` live until it finishes."""
    return out.with_name(f".{out.name}.partial")


def _open_work_dir(work: Path, plan: dict[str, Any]) -> int:
    """Create the work folder or check that it belongs to the same import; returns shards done."""
    plan_file = work / "plan.json"
    if work.exists():
        try:
            previous = json.loads(plan_file.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DataError(f"{plan_file}: unreadable work plan ({exc}); remove {work} to start again") from exc
        if previous != plan:
            changed = sorted(k for k in set(plan) | set(previous) if plan.get(k) != previous.get(k))
            raise DataError(
                f"{work}: an unfinished import with other arguments ({', '.join(changed)}) is there; "
                f"remove it or use the same arguments to resume"
            )
        return sum(1 for d in work.glob("shard-*") if (d / "done.json").is_file())
    work.mkdir(parents=True)
    (work / "maps").mkdir()
    tmp = plan_file.with_name("plan.json.tmp")
    tmp.write_text(json.dumps(plan, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, plan_file)
    return 0


def _write_shard(directory: Path, arrays: dict[str, NDArray], meta: pd.DataFrame, info: dict[str, Any]) -> None:
    tmp = directory.with_name(directory.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    for name, values in arrays.items():
        np.save(tmp / f"{name}.npy", values)
    meta.to_parquet(tmp / "meta.parquet", index=False)
    (tmp / "done.json").write_text(json.dumps(info, sort_keys=True) + "\n")
    if directory.exists():  # a shard folder without done.json: an interrupted rename target
        shutil.rmtree(directory)
    os.replace(tmp, directory)


def _read_shard(directory: Path, config: SampleConfig) -> tuple[dict[str, NDArray], pd.DataFrame, dict[str, Any]]:
    arrays = {}
    for name in array_specs(config):
        file = directory / f"{name}.npy"
        try:
            arrays[name] = np.load(file, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise DataError(f"{file}: unreadable shard array ({exc}); remove {directory} to rebuild it") from exc
    meta = pd.read_parquet(directory / "meta.parquet")
    info = json.loads((directory / "done.json").read_text())
    return arrays, meta, info


# ---------------------------------------------------------------------------------------- import


def import_nuscenes(
    dataroot: str | Path,
    out: str | Path,
    version: str = "v1.0-trainval",
    split: str = "train",
    dataset_split: str | None = None,
    config: SampleConfig | None = None,
    limit: int | None = None,
    shard_instances: int = DEFAULT_SHARD_INSTANCES,
    progress: Callable[[int, int], None] | None = None,
    after_shard: Callable[[int], None] | None = None,
) -> ImportReport:
    """Import the prediction-challenge instances of ``split`` into a new dataset directory ``out``
    (:class:`NuScenesSource`)."""
    source = NuScenesSource(
        dataroot, version, split, dataset_split, config, limit, shard_instances, progress, after_shard
    )
    return source.import_to(out)


@register_source("nuscenes")
@dataclass
class NuScenesSource(Source):
    """The nuScenes prediction challenge's instances of ``split`` (through nuscenes-devkit) -> samples.

    Restartable: shards already written by an interrupted run with the same arguments are reused.
    ``progress(done, total)`` is called with instance counts; ``after_shard(i)`` after each new
    shard (tests use it to interrupt an import). Counts: ``n_instances``, ``n_scenes``, ``n_shards``,
    ``resumed_shards`` (reused from an interrupted run), ``dropped_connections`` (dangling lane links).
    """

    dataroot: str | Path
    version: str = "v1.0-trainval"
    split: str = "train"
    dataset_split: str | None = None
    config: SampleConfig | None = None
    limit: int | None = None
    shard_instances: int = DEFAULT_SHARD_INSTANCES
    progress: Callable[[int, int], None] | None = None
    after_shard: Callable[[int], None] | None = None

    def write(self, out: Path) -> dict[str, int]:
        from nuscenes.prediction import PredictHelper

        version, split, shard_instances = self.version, self.split, self.shard_instances
        config = self.config or SampleConfig()
        if abs(config.dt_s - KEYFRAME_DT_S) > 1e-9:
            raise DataError(f"dt_s is {config.dt_s}; nuScenes annotations are keyframes {KEYFRAME_DT_S} s apart")
        dataroot = Path(self.dataroot)
        out = check_output_free(out)
        devkit_split = challenge_split_name(version, split)
        target_split = self.dataset_split or DEFAULT_DATASET_SPLIT[split]
        if target_split not in SPLITS:
            raise DataError(f"unknown dataset split {target_split!r}; use one of {SPLITS}")
        nusc = load_nuscenes(dataroot, version)
        helper = PredictHelper(nusc)
        pairs = challenge_tokens(nusc, helper, dataroot, devkit_split)
        if self.limit is not None:
            pairs = pairs[: self.limit]
        shards = plan_shards(nusc, pairs, shard_instances)
        counts = {"n_instances": len(pairs), "n_scenes": 0, "n_shards": len(shards), "resumed_shards": 0}
        plan = {
            "work_format": WORK_FORMAT,
            "dataroot": str(dataroot.resolve()),
            "version": version,
            "split": devkit_split,
            "dataset_split": target_split,
            "config": asdict(config),
            "n_instances": len(pairs),
            "shard_instances": shard_instances,
        }
        work = work_dir_for(out)
        counts["resumed_shards"] = _open_work_dir(work, plan)

        locations = sorted({_location(nusc, scene) for shard in shards for scene, _ in shard})
        road_maps: dict[str, RoadMap] = {}
        map_drops: dict[str, int] = {}
        for location in locations:
            map_file = work / "maps" / f"{location}.npz"
            drops_file = work / "maps" / f"{location}.json"
            if map_file.is_file() and drops_file.is_file():
                road_maps[location] = RoadMap.load(map_file)
                map_drops[location] = int(json.loads(drops_file.read_text())["dropped_connections"])
            else:
                road_maps[location], map_drops[location] = load_road_map(dataroot, location)
                road_maps[location].save(map_file)
                drops_file.write_text(json.dumps({"dropped_connections": map_drops[location]}) + "\n")
        counts["dropped_connections"] = sum(map_drops.values())

        done = 0
        for index, shard in enumerate(shards):
            directory = work / f"shard-{index:05d}"
            n_shard = sum(len(p) for _, p in shard)
            if not (directory / "done.json").is_file():
                parts = [
                    build_scene_samples(
                        nusc, helper, scene, scene_pairs, road_maps[_location(nusc, scene)], config, target_split
                    )
                    for scene, scene_pairs in shard
                ]
                arrays = {name: np.concatenate([p[0][name] for p in parts]) for name in array_specs(config)}
                meta = pd.concat([p[1] for p in parts], ignore_index=True)
                _write_shard(directory, arrays, meta, {"n_samples": len(meta), "n_scenes": len(shard)})
                del parts, arrays, meta
                if self.after_shard is not None:
                    self.after_shard(index)
            done += n_shard
            if self.progress is not None:
                self.progress(done, len(pairs))

        source = {
            "kind": "nuscenes",
            "dataroot": str(dataroot.resolve()),
            "version": version,
            "challenge_split": devkit_split,
            "n_instances": len(pairs),
            "dropped_connections": map_drops,
            "history_s": HISTORY_S,
            "future_s": FUTURE_S,
        }
        with DatasetWriter(out, config, source) as writer:
            for location in locations:
                writer.add_map(road_maps[location])
            for index in range(len(shards)):
                arrays, meta, info = _read_shard(work / f"shard-{index:05d}", config)
                writer.add(arrays, meta)
                counts["n_scenes"] += int(info["n_scenes"])
                del arrays, meta
            writer.close()
        shutil.rmtree(work, ignore_errors=True)
        return counts
