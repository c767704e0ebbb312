"""Argoverse 2 motion forecasting, read through av2's scenario and map loaders, into samples.

An AV2 split is a folder of scenario folders, each ``scenario_<id>.parquet`` (tracks at 10 Hz over
11 s: 5 s observed, timesteps 0-49, then 6 s future, 50-109) and ``log_map_archive_<id>.json`` (the
local vector map). Per scenario, one sample:

- the target is the focal track (``focal_track_id``), the present is the last observed timestep
  (49, t = 4.9 s);
- 10 Hz is subsampled to the dataset step aligned on the present (every 5th timestep for 2 Hz:
  history 29, 34, 39, 44, 49 = the last 2 s of the observed 5 s; future 54, ..., 109);
- agents are the dynamic movers (vehicle, bus, pedestrian, cyclist, motorcyclist); static,
  background, construction, riderless-bicycle and unknown tracks are not road users and are left
  out so they do not take neighbour slots. AV2 has no box sizes: typical sizes per type are stored;
- lanes are the vehicle and bus lane segments' centrelines (``get_lane_segment_centerline``, in
  driving order) with their successors; successors outside the local map archive (common: the
  archive is a crop) are dropped and counted; bike lanes are left out;
- the drivable area is the map's ``vector_drivable_areas``.

Each scenario's map is its own ``map_id`` (``av2-<scenario id>``), stored once.

Loaders: the map always goes through ``ArgoverseStaticMap.from_json``. The tracks go through
av2's ``load_argoverse_scenario_parquet`` with ``loader="av2"``; the default ``"fast"`` reads the
same parquet columns with pyarrow (av2's loader builds one Python object per state through pandas
indexing and is ~0.4 s per scenario, the bulk of an import). Both give identical samples (tested).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from itertools import repeat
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

SOURCE_HZ = 10.0
#: Timesteps 0-49 are observed; the present is the last of them.
OBSERVED_TIMESTEPS = 50
#: AV2 object types -> agent types; types not listed are not road users.
AV2_AGENT_TYPES = {
    "vehicle": "vehicle",
    "bus": "vehicle",
    "pedestrian": "pedestrian",
    "cyclist": "cyclist",
    "motorcyclist": "cyclist",
}
#: Typical (length, width) in metres per AV2 object type (AV2 ships no box sizes); the vehicle
#: width is the paper's typical vehicle width.
AV2_SIZES_M = {
    "vehicle": (4.6, 1.77),
    "bus": (12.0, 2.55),
    "pedestrian": (0.6, 0.6),
    "cyclist": (1.8, 0.7),
    "motorcyclist": (2.1, 0.8),
}
#: Lane types kept: lanes vehicles drive on.
AV2_LANE_TYPES = ("VEHICLE", "BUS")
DEFAULT_CHUNK_SCENARIOS = 256


def scenario_dirs(src: str | Path) -> list[Path]:
    """The scenario folders of a split folder (or ``src`` itself when it is one), sorted by name."""
    src = Path(src)
    if not src.is_dir():
        raise DataError(f"{src}: not a folder of Argoverse 2 scenario folders")
    if any(src.glob("scenario_*.parquet")):
        return [src]
    dirs = sorted(d for d in src.iterdir() if d.is_dir() and not d.name.startswith("."))
    if not dirs:
        raise DataError(f"{src}: no scenario folders (expected <id>/scenario_<id>.parquet)")
    for directory in dirs:
        if not (directory / f"scenario_{directory.name}.parquet").is_file() and not any(
            directory.glob("scenario_*.parquet")
        ):
            raise DataError(f"{directory}: no scenario_<id>.parquet in this scenario folder")
    return dirs


def _single(directory: Path, pattern: str, what: str) -> Path:
    found = sorted(directory.glob(pattern))
    if len(found) != 1:
        raise DataError(f"{directory}: expected one {what} ({pattern}), found {len(found)}")
    return found[0]


def load_scenario_map(directory: Path) -> Any:
    """The scenario's ArgoverseStaticMap (av2's vector-map loader), failures naming the file."""
    from av2.map.map_api import ArgoverseStaticMap

    map_json = _single(directory, "log_map_archive_*.json", "map archive")
    try:
        return ArgoverseStaticMap.from_json(map_json)
    except KeyError as exc:
        raise DataError(f"{map_json}: missing field {exc}") from exc
    except (ValueError, OSError) as exc:
        raise DataError(f"{map_json}: not a readable AV2 map archive ({exc})") from exc


@dataclass
class TrackTable:
    """A scenario's tracks, one row per observed state (the layout of the scenario parquet)."""

    scenario_id: str
    focal_track_id: str
    city: str
    timestamps_ns: NDArray[np.float64]  # [n_timesteps]
    track_id: NDArray[np.str_]  # [R]
    object_type: NDArray[np.str_]  # [R]
    timestep: NDArray[np.int64]  # [R]
    xy: NDArray[np.float64]  # [R, 2]
    heading_rad: NDArray[np.float64]  # [R]


def load_scenario_av2(parquet: Path) -> TrackTable:
    """The tracks through av2's ``load_argoverse_scenario_parquet`` (one Python object per state)."""
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet

    try:
        scenario = load_argoverse_scenario_parquet(parquet)
    except KeyError as exc:
        raise DataError(f"{parquet}: missing column {exc}") from exc
    except ValueError as exc:  # unknown object type / category
        raise DataError(f"{parquet}: not a readable AV2 scenario ({exc})") from exc
    except OSError as exc:
        raise DataError(f"{parquet}: cannot read ({exc})") from exc
    states = [(t.track_id, t.object_type.value, s) for t in scenario.tracks for s in t.object_states]
    return TrackTable(
        scenario_id=str(scenario.scenario_id),
        focal_track_id=str(scenario.focal_track_id),
        city=str(scenario.city_name),
        timestamps_ns=np.asarray(scenario.timestamps_ns, dtype=np.float64),
        track_id=np.array([str(t) for t, _, _ in states], dtype=np.str_),
        object_type=np.array([k for _, k, _ in states], dtype=np.str_),
        timestep=np.array([s.timestep for _, _, s in states], dtype=np.int64),
        xy=np.array([s.position for _, _, s in states], dtype=np.float64).reshape(-1, 2),
        heading_rad=np.array([s.heading for _, _, s in states], dtype=np.float64),
    )


#: Columns of the AV2 scenario parquet this module reads (av2's serialisation schema).
SCENARIO_COLUMNS = (
    "track_id", "object_type", "timestep", "position_x", "position_y", "heading", "scenario_id",
    "focal_track_id", "city", "start_timestamp", "end_timestamp", "num_timestamps",
)  # fmt: skip


def load_scenario_fast(parquet: Path) -> TrackTable:
    """The same table as :func:`load_scenario_av2`, read column-wise (about 20x faster).

    av2's loader builds one ``ObjectState`` per row through pandas indexing; this reads the same
    columns of the same schema with pyarrow and checks object types against av2's ``ObjectType``.
    The tests check both give identical samples.
    """
    import pyarrow.parquet as pq
    from av2.datasets.motion_forecasting.data_schema import ObjectType

    try:
        schema_names = pq.read_schema(parquet).names
        missing = [c for c in SCENARIO_COLUMNS if c not in schema_names]
        if missing:
            raise DataError(f"{parquet}: missing column {missing[0]!r}")
        table = pq.read_table(parquet, columns=list(SCENARIO_COLUMNS))
    except OSError as exc:
        raise DataError(f"{parquet}: cannot read ({exc})") from exc
    if table.num_rows == 0:
        raise DataError(f"{parquet}: no track rows")
    columns = {name: table.column(name).to_numpy(zero_copy_only=False) for name in SCENARIO_COLUMNS}
    object_type = columns["object_type"].astype(np.str_)
    known = {t.value for t in ObjectType}
    unknown = sorted(set(np.unique(object_type).tolist()) - known)
    if unknown:
        raise DataError(f"{parquet}: column 'object_type' has unknown value {unknown[0]!r}")
    return TrackTable(
        scenario_id=str(columns["scenario_id"][0]),
        focal_track_id=str(columns["focal_track_id"][0]),
        city=str(columns["city"][0]),
        timestamps_ns=np.linspace(
            float(columns["start_timestamp"][0]), float(columns["end_timestamp"][0]), int(columns["num_timestamps"][0])
        ),
        track_id=columns["track_id"].astype(np.str_),
        object_type=object_type,
        timestep=columns["timestep"].astype(np.int64),
        xy=np.stack([columns["position_x"], columns["position_y"]], axis=-1).astype(np.float64),
        heading_rad=columns["heading"].astype(np.float64),
    )


LOADERS: dict[str, Callable[[Path], TrackTable]] = {"fast": load_scenario_fast, "av2": load_scenario_av2}


def road_map_from_av2(static_map: Any, map_id: str) -> tuple[RoadMap, int]:
    """The RoadMap of an AV2 local map: (map, successors outside the kept lanes dropped)."""
    segments = [s for s in static_map.vector_lane_segments.values() if s.lane_type.name in AV2_LANE_TYPES]
    segments.sort(key=lambda s: s.id)
    index = {s.id: i for i, s in enumerate(segments)}
    centerlines = [static_map.get_lane_segment_centerline(s.id)[:, :2] for s in segments]
    successors = [[index[x] for x in s.successors if x in index] for s in segments]
    dropped = sum(len(s.successors) for s in segments) - sum(len(x) for x in successors)
    polygons = []
    for area in static_map.vector_drivable_areas.values():
        polygon = shapely.Polygon(area.xyz[:, :2])
        polygons.append(polygon if polygon.is_valid else shapely.make_valid(polygon))
    road_map = RoadMap.from_lanes(
        map_id, centerlines, [str(s.id) for s in segments], successors, polygons, resample_spacing_m=1.0
    )
    return road_map, dropped


def scenario_tracks(table: TrackTable, map_id: str, config: SampleConfig) -> tuple[SceneTracks, int, int]:
    """The road users on the dataset clock aligned on the present: (tracks, focal agent, present frame).

    Vectorised over the rows. The focal agent is -1 when the scenario has no focal track.
    """
    step = round(SOURCE_HZ * config.dt_s)
    if abs(step / SOURCE_HZ - config.dt_s) > 1e-9:
        raise DataError(f"dt_s {config.dt_s} is not a multiple of the AV2 step 0.1 s")
    present_step = OBSERVED_TIMESTEPS - 1
    n_steps = len(table.timestamps_ns)
    first = present_step % step
    steps = np.arange(first, n_steps, step)
    present_frame = (present_step - first) // step
    ids, first_row, inverse = np.unique(table.track_id, return_index=True, return_inverse=True)
    track_type = table.object_type[first_row]
    keep = np.isin(track_type, list(AV2_AGENT_TYPES)) | (ids == table.focal_track_id)
    agent_of_track = np.where(keep, np.cumsum(keep) - 1, -1)
    kept_types = [t if t in AV2_AGENT_TYPES else "vehicle" for t in track_type[keep]]
    m, f = int(keep.sum()), len(steps)
    row_agent = agent_of_track[inverse]
    on_clock = (row_agent >= 0) & (table.timestep % step == first) & (table.timestep < n_steps)
    agent, frame = row_agent[on_clock], (table.timestep[on_clock] - first) // step
    xy = np.full((m, f, 2), np.nan)
    yaw = np.zeros((m, f))
    valid = np.zeros((m, f), dtype=bool)
    xy[agent, frame] = table.xy[on_clock]
    yaw[agent, frame] = table.heading_rad[on_clock]
    valid[agent, frame] = True
    focal_hits = np.flatnonzero(ids[keep] == table.focal_track_id)
    tracks = SceneTracks(
        scene_id=table.scenario_id,
        map_id=map_id,
        agent_ids=ids[keep].astype(np.str_),
        xy=xy,
        yaw_rad=yaw,
        valid=valid,
        agent_type=np.array([AGENT_TYPES[AV2_AGENT_TYPES[t]] for t in kept_types], dtype=np.int8),
        size_m=np.array([AV2_SIZES_M[t] for t in kept_types], dtype=np.float32).reshape(m, 2),
        frame_time_s=(table.timestamps_ns[steps] - table.timestamps_ns[0]) * 1e-9,
    )
    tracks.check()
    return tracks, int(focal_hits[0]) if len(focal_hits) else -1, present_frame


def scenario_sample(
    directory: Path, config: SampleConfig, split: str, loader: str = "fast"
) -> tuple[RoadMap, int, tuple[dict[str, NDArray], pd.DataFrame] | None, str]:
    """One scenario folder -> (map, dropped successors, (arrays, meta) or None, skip reason)."""
    if loader not in LOADERS:
        raise DataError(f"unknown AV2 loader {loader!r}; use one of {sorted(LOADERS)}")
    table = LOADERS[loader](_single(directory, "scenario_*.parquet", "scenario file"))
    static_map = load_scenario_map(directory)
    map_id = f"av2-{table.scenario_id}"
    road_map, dropped = road_map_from_av2(static_map, map_id)
    tracks, focal, present = scenario_tracks(table, map_id, config)
    if focal < 0:
        return road_map, dropped, None, "no focal track"
    if not tracks.valid[focal, present]:
        return road_map, dropped, None, "focal track not observed at the present"
    arrays, meta = build_samples(tracks, road_map, np.array([focal]), np.array([present]), config, split)
    meta["scenario_id"] = table.scenario_id
    meta["city"] = table.city
    return road_map, dropped, (arrays, meta), ""


def _scenario_results(
    dirs: Sequence[Path], config: SampleConfig, split: str, loader: str, jobs: int
) -> Iterator[tuple[RoadMap, int, tuple[dict[str, NDArray], pd.DataFrame] | None, str]]:
    """:func:`scenario_sample` of each folder, in order; in ``jobs`` worker processes when > 1."""
    if jobs <= 1:
        for directory in dirs:
            yield scenario_sample(directory, config, split, loader)
        return
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        yield from pool.map(_scenario_sample_for_pool, dirs, repeat(config), repeat(split), repeat(loader), chunksize=8)


def _scenario_sample_for_pool(
    directory: Path, config: SampleConfig, split: str, loader: str
) -> tuple[RoadMap, int, tuple[dict[str, NDArray], pd.DataFrame] | None, str]:
    road_map, dropped, built, reason = scenario_sample(directory, config, split, loader)
    return replace(road_map, _cache={}), dropped, built, reason  # query caches stay in the worker


def infer_split(src: Path) -> str:
    """The dataset split of an AV2 split folder from its name (train, val, test)."""
    name = Path(src).resolve().name
    if name in SPLITS:
        return name
    raise DataError(f"{src}: cannot tell the split from the folder name {name!r}; pass --split (one of {SPLITS})")


def import_av2(
    src: str | Path,
    out: str | Path,
    split: str | None = None,
    config: SampleConfig | None = None,
    strict: bool = False,
    limit: int | None = None,
    chunk_scenarios: int = DEFAULT_CHUNK_SCENARIOS,
    progress: Callable[[int], None] | None = None,
    loader: str = "fast",
    jobs: int = 1,
) -> ImportReport:
    """Import an AV2 motion-forecasting split folder into a new dataset directory ``out`` (:class:`AV2Source`)."""
    return AV2Source(src, split, config, strict, limit, chunk_scenarios, progress, loader, jobs).import_to(out)


@register_source("av2")
@dataclass
class AV2Source(Source):
    """An AV2 motion-forecasting split folder (of scenario folders) -> one sample per scenario (the focal track).

    Scenarios whose focal track cannot be a target are counted by reason, or raise with ``strict``.
    Samples stream to disk in chunks of ``chunk_scenarios``. ``loader``: "fast" (column-wise) or
    "av2" (av2's ``load_argoverse_scenario_parquet``); both give the same samples. ``jobs`` > 1
    loads and builds scenarios in that many worker processes (the output is the same, in order).
    ``split`` defaults to the folder's name. Counts: ``n_scenarios`` (read), ``dropped_successors``,
    ``incomplete_future`` (samples whose target future is cut short).
    """

    src: str | Path
    split: str | None = None
    config: SampleConfig | None = None
    strict: bool = False
    limit: int | None = None
    chunk_scenarios: int = DEFAULT_CHUNK_SCENARIOS
    progress: Callable[[int], None] | None = None
    loader: str = "fast"
    jobs: int = 1

    def write(self, out: Path) -> dict[str, int]:
        src, strict, loader = self.src, self.strict, self.loader
        config = self.config or SampleConfig()
        out = check_output_free(out)
        split = self.split or infer_split(Path(src))
        if split not in SPLITS:
            raise DataError(f"unknown split {split!r}; use one of {SPLITS}")
        dirs = scenario_dirs(src)
        if self.limit is not None:
            dirs = dirs[: self.limit]
        counts = {"n_scenarios": len(dirs), "dropped_successors": 0, "incomplete_future": 0}
        source = {
            "kind": "av2",
            "path": str(Path(src).resolve()),
            "scenarios": len(dirs),
            "present_timestep": OBSERVED_TIMESTEPS - 1,
            "loader": loader,
        }
        h = config.history_frames
        with DatasetWriter(out, config, source) as writer:
            chunk: list[tuple[dict[str, NDArray], pd.DataFrame]] = []

            def flush() -> None:
                if chunk:
                    arrays = {name: np.concatenate([c[0][name] for c in chunk]) for name in array_specs(config)}
                    writer.add(arrays, pd.concat([c[1] for c in chunk], ignore_index=True))
                    chunk.clear()

            results = _scenario_results(dirs, config, split, loader, self.jobs)
            for done, (directory, (road_map, dropped, built, reason)) in enumerate(
                zip(dirs, results, strict=True), start=1
            ):
                counts["dropped_successors"] += dropped
                if built is None:
                    if strict:
                        raise DataError(f"{directory}: {reason}")
                    writer.count_skip(reason)
                else:
                    writer.add_map(road_map)
                    arrays, _ = built
                    counts["incomplete_future"] += int(not arrays["fut_valid"][0, 0].all())
                    chunk.append(built)
                    if len(chunk) >= self.chunk_scenarios:
                        flush()
                if self.progress is not None:
                    self.progress(done)
            flush()
            writer.source["dropped_successors"] = counts["dropped_successors"]
            writer.source["incomplete_target_future"] = counts["incomplete_future"]
            writer.source["history_frames"] = h
            writer.close()
        return counts
