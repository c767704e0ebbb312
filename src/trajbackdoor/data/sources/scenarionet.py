"""ScenarioNet scenario files -> target-centric samples (nuScenes, Waymo, AV2, nuPlan via ScenarioNet).

A ScenarioNet scenario is a pickled dict (``id``, ``metadata``, ``tracks``, ``map_features``, ...)
sampled at 10 Hz, global coordinates. Pickles can run arbitrary code, so they are read with
:class:`RestrictedUnpickler`, which builds only numpy arrays, dtypes and plain builtins; any other
global is refused with a :class:`~trajbackdoor.core.errors.DataError` naming the file and the global.

Import, per scenario file:

- the targets are the scenario's ``tracks_to_predict`` (of the requested agent types);
- 10 Hz is subsampled to the dataset step (2 Hz: every 5th index) aligned on the present index, so
  the present is a frame exactly (history 0, 5, ..., 20 and future 25, ..., 80 for nuScenes);
- the road map of a scenario is its ``LANE_*`` features with ``exit_lanes`` / ``entry_lanes`` as
  lane links; the drivable area is the union of the lane polygons, a buffered centreline where a
  lane (e.g. a nuScenes lane connector) has no polygon, and -- where the file has it -- the
  drivable-area outline that ScenarioNet's nuScenes converter writes as closed ``boundary_<n>``
  road lines (exterior and hole rings, filled even-odd). Lanes alone miss kerbside parking,
  driveways and the parts of junctions between connectors: on the 43 nuScenes samples only 83 %
  of the target positions lie on the lane area, 100 % with the outline.

Every file has a coordinate frame of its own (the nuScenes converter shifts each scenario to its
own origin: two files of one scene differ by a translation), so every file gets its own map
(``map_id`` = dataset/map/scenario id), and ``origin_x``/``origin_y`` are in that map's frame.
Files of one scene (nuScenes: ``scene-0103_<instance>_<sample>``) share a ``scene_id``, so a split
by scene keeps overlapping windows together. ``sample_id`` is the scenario id plus the
target id, which is unique where ``scene_id/target/t0`` is not (every nuScenes scenario has its
present at 2.0 s).
"""

from __future__ import annotations

import io
import pickle
import re
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import shapely
from numpy.typing import NDArray

from trajbackdoor.core.errors import DataError
from trajbackdoor.core.io import check_output_free
from trajbackdoor.data.builder import SceneTracks, build_samples
from trajbackdoor.data.dataset import AGENT_TYPES, DatasetWriter, SampleConfig
from trajbackdoor.data.maps import RoadMap
from trajbackdoor.data.sources.base import ImportReport, Source, register_source

#: The present index of a 10 Hz scenario with 2 s of history, used when its metadata has no
#: ``current_time_index`` (the nuScenes conversion has none).
DEFAULT_PRESENT_INDEX = 20
#: Half width of the strip drawn around a lane centreline that has no polygon (nuScenes lane
#: connectors inside junctions); nuScenes lanes are about 3.5 m wide.
FALLBACK_LANE_HALF_WIDTH_M = 1.75
#: ScenarioNet object types -> the dataset's agent types; anything else is "other".
SCENARIONET_AGENT_TYPES = {"VEHICLE": "vehicle", "PEDESTRIAN": "pedestrian", "CYCLIST": "cyclist"}
#: ScenarioNet database files that sit beside the scenarios and are not scenarios.
NON_SCENARIO_FILES = {"dataset_summary.pkl", "dataset_mapping.pkl"}

# ------------------------------------------------------------------------------ restricted pickles

#: The only globals a scenario pickle may name: numpy array/dtype/scalar reconstruction and inert
#: builtins (containers and number types; ``defaultdict(int)`` appears in ScenarioNet summaries).
_NUMPY_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}
_BUILTINS = ("int", "float", "complex", "bool", "str", "bytes", "bytearray", "list", "dict", "set", "frozenset")
ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    _NUMPY_GLOBALS
    | {("collections", "defaultdict"), ("collections", "OrderedDict")}
    | {("builtins", name) for name in (*_BUILTINS, "tuple", "slice", "range")}
)


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that builds numpy arrays and builtins only, and refuses every other global."""

    def __init__(self, file: io.BufferedIOBase, source: str):
        super().__init__(file)
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in ALLOWED_GLOBALS or (module.startswith("numpy.dtypes") and name.endswith("DType")):
            return super().find_class(module, name)
        raise DataError(
            f"{self.source}: refuses to load global '{module}.{name}' (scenario pickles may contain only "
            "numpy arrays and builtins)"
        )


def load_scenario_pickle(path: str | Path) -> dict[str, Any]:
    """Read one ScenarioNet pickle safely; a corrupt, truncated or hostile file raises DataError."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            payload = RestrictedUnpickler(f, str(path)).load()
    except DataError:
        raise
    except OSError as exc:
        raise DataError(f"{path}: cannot read scenario file ({exc})") from exc
    except Exception as exc:  # pickle raises many types for truncated or corrupt input
        raise DataError(f"{path}: corrupt or truncated scenario pickle ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict):
        raise DataError(f"{path}: expected a ScenarioNet scenario dict, got {type(payload).__name__}")
    return payload


# ------------------------------------------------------------------------------ parsing


@dataclass
class LaneFeature:
    """One ``LANE_*`` map feature in global coordinates."""

    lane_id: str
    polyline_xy: NDArray[np.float64]  # [n, 2], driving order
    polygon_xy: NDArray[np.float64] | None  # [m, 2] or None
    exit_lanes: tuple[str, ...]
    entry_lanes: tuple[str, ...]


@dataclass
class Scenario:
    """The parts of one scenario file the import needs, already resampled to the dataset step."""

    path: Path
    scenario_id: str
    scene_id: str
    map_name: str
    dataset_name: str
    tracks: SceneTracks  # map_id filled in per scene
    target_ids: list[str]  # tracks_to_predict, in file order
    present_frame: int  # index of the present in the resampled frames
    lanes: dict[str, LaneFeature]
    #: closed drivable-area outline rings (nuScenes converter's ``boundary_<n>``), global coordinates
    outline_rings: list[NDArray[np.float64]] = field(default_factory=list)


def _field(container: Any, key: str, where: str, path: Path) -> Any:
    if not isinstance(container, Mapping) or key not in container:
        raise DataError(f"{path}: missing field '{where}{key}'")
    return container[key]


def _array(value: Any, where: str, path: Path, ndim: int, last: int | None = None) -> NDArray[np.float64]:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{path}: field '{where}' is not numeric ({exc})") from exc
    if array.ndim != ndim or (last is not None and array.shape[-1] < last):
        raise DataError(f"{path}: field '{where}' has shape {array.shape}, expected {ndim} dims")
    return array


def _per_step(values: NDArray[np.float64], n_steps: int) -> NDArray[np.float64]:
    """A per-step size array of ``n_steps`` (a single value repeated; missing steps NaN)."""
    if len(values) == 1:
        return np.full(n_steps, values[0])
    out = np.full(n_steps, np.nan)
    out[: min(len(values), n_steps)] = values[:n_steps]
    return out


def _median_over_valid(values: list[NDArray[np.float64]], valid: list[NDArray[np.bool_]]) -> NDArray[np.float64]:
    """Per-track median over the valid, finite steps (boxes of nuScenes vary a little in time); 0 where none."""
    stacked = np.where(np.stack(valid), np.stack(values), np.nan)
    has = np.isfinite(stacked).any(axis=1)
    out = np.zeros(len(stacked))
    if has.any():
        out[has] = np.nanmedian(stacked[has], axis=1)
    return out


def scene_id_of(scenario_id: str, dataset_name: str) -> str:
    """The scene a scenario belongs to: nuScenes prediction scenarios are ``<scene>_<instance>_<sample>``."""
    if dataset_name.lower().startswith("nuscenes"):
        match = re.match(r"^(scene-\d+)(?:_|$)", scenario_id)
        if match:
            return match.group(1)
    return scenario_id


def parse_scenario(
    path: str | Path,
    payload: Mapping[str, Any],
    dt_s: float,
    present_index: int | None = None,
) -> Scenario:
    """Turn a loaded scenario dict into tracks on the dataset clock, targets and lane features.

    Raises :class:`DataError` naming the file and the field that is missing or inconsistent, and
    the track and index of a NaN position or heading on a valid frame.
    """
    path = Path(path)
    metadata = _field(payload, "metadata", "", path)
    tracks = _field(payload, "tracks", "", path)
    map_features = _field(payload, "map_features", "", path)
    if not isinstance(metadata, Mapping):
        raise DataError(f"{path}: field 'metadata' is not a dict")
    scenario_id = str(
        payload.get("id", metadata.get("scenario_id", path.stem)) if isinstance(metadata, Mapping) else ""
    )
    sample_rate_s = float(_field(metadata, "sample_rate", "metadata/", path))
    tracks_to_predict = _field(metadata, "tracks_to_predict", "metadata/", path)
    dataset_name = str(metadata.get("dataset", "unknown"))
    map_name = str(metadata.get("map", dataset_name))
    if not isinstance(tracks, Mapping) or not tracks:
        raise DataError(f"{path}: field 'tracks' is empty or not a dict")
    if not isinstance(tracks_to_predict, Mapping):
        raise DataError(f"{path}: field 'metadata/tracks_to_predict' is not a dict")

    step_ratio = dt_s / sample_rate_s
    step = round(step_ratio)
    if step < 1 or abs(step - step_ratio) > 1e-6:
        raise DataError(
            f"{path}: field 'metadata/sample_rate' is {sample_rate_s} s; the dataset step {dt_s} s is not a multiple"
        )

    ids = [str(track_id) for track_id in tracks]
    positions, headings, valids, lengths, widths, types = [], [], [], [], [], []
    n_steps: int | None = None
    for track_id, track in zip(ids, tracks.values(), strict=True):
        where = f"tracks/{track_id}/"
        state = _field(track, "state", where, path)
        position = _array(_field(state, "position", where + "state/", path), where + "state/position", path, 2, 2)
        heading = _array(_field(state, "heading", where + "state/", path), where + "state/heading", path, 1)
        valid = _array(_field(state, "valid", where + "state/", path), where + "state/valid", path, 1) > 0.5
        length = np.asarray(_field(state, "length", where + "state/", path), dtype=np.float64).reshape(-1)
        width = np.asarray(_field(state, "width", where + "state/", path), dtype=np.float64).reshape(-1)
        n_steps = len(valid) if n_steps is None else n_steps
        for name, array in (("position", position), ("heading", heading), ("valid", valid)):
            if len(array) != n_steps:
                raise DataError(f"{path}: field '{where}state/{name}' has {len(array)} steps, expected {n_steps}")
        bad = valid & ~np.isfinite(position[:, :2]).all(axis=1)
        if bad.any():
            index = int(np.flatnonzero(bad)[0])
            raise DataError(
                f"{path}: field '{where}state/position' is {position[index, :2].tolist()} at index {index}, "
                "a valid step (NaN or infinite)"
            )
        bad = valid & ~np.isfinite(heading)
        if bad.any():
            index = int(np.flatnonzero(bad)[0])
            raise DataError(f"{path}: field '{where}state/heading' is {heading[index]} at index {index}, a valid step")
        positions.append(np.where(valid[:, None], position[:, :2], 0.0))
        headings.append(np.where(valid, heading, 0.0))
        valids.append(valid)
        lengths.append(_per_step(length, n_steps))
        widths.append(_per_step(width, n_steps))
        kind = SCENARIONET_AGENT_TYPES.get(str(_field(track, "type", where, path)), "other")
        types.append(AGENT_TYPES[kind])
    assert n_steps is not None

    if present_index is None:
        present_index = int(metadata.get("current_time_index", DEFAULT_PRESENT_INDEX))
    if not 0 <= present_index < n_steps:
        raise DataError(f"{path}: present index {present_index} outside the scenario's {n_steps} steps")
    # frames aligned on the present: ..., present - step, present, present + step, ...
    first = present_index % step
    raw_index = np.arange(first, n_steps, step)
    present_frame = int(np.flatnonzero(raw_index == present_index)[0])
    ts = metadata.get("ts")
    time_s: NDArray[np.float64] = (
        np.asarray(ts, dtype=np.float64)[raw_index]
        if ts is not None and len(ts) == n_steps
        else raw_index.astype(np.float64) * sample_rate_s
    )

    scene_id = scene_id_of(scenario_id, dataset_name)
    scene = SceneTracks(
        scene_id=scene_id,
        map_id="",
        agent_ids=np.asarray(ids, dtype=np.str_),
        xy=np.stack(positions)[:, raw_index],
        yaw_rad=np.stack(headings)[:, raw_index],
        valid=np.stack(valids)[:, raw_index],
        agent_type=np.asarray(types, dtype=np.int8),
        size_m=np.stack([_median_over_valid(lengths, valids), _median_over_valid(widths, valids)], axis=-1).astype(
            np.float32
        ),
        frame_time_s=time_s,
    )
    target_ids = [str(t) for t in tracks_to_predict]
    for target in target_ids:
        if target not in tracks:
            raise DataError(f"{path}: field 'metadata/tracks_to_predict' names track {target!r}, not in 'tracks'")
    if not isinstance(map_features, Mapping):
        raise DataError(f"{path}: field 'map_features' is not a dict")
    return Scenario(
        path=path,
        scenario_id=scenario_id,
        scene_id=scene_id,
        map_name=map_name,
        dataset_name=dataset_name,
        tracks=scene,
        target_ids=target_ids,
        present_frame=present_frame,
        lanes=parse_lanes(path, map_features),
        outline_rings=parse_outline_rings(map_features),
    )


def parse_lanes(path: Path, map_features: Mapping[str, Any]) -> dict[str, LaneFeature]:
    """The ``LANE_*`` features of a scenario, global coordinates."""
    lanes: dict[str, LaneFeature] = {}
    for feature_id, feature in map_features.items():
        if not isinstance(feature, Mapping) or not str(feature.get("type", "")).startswith("LANE"):
            continue
        where = f"map_features/{feature_id}/"
        polyline = _array(_field(feature, "polyline", where, path), where + "polyline", path, 2, 2)[:, :2]
        if not np.isfinite(polyline).all():
            raise DataError(f"{path}: field '{where}polyline' has NaN or infinite points")
        polygon = feature.get("polygon")
        polygon_xy = None
        if polygon is not None and len(polygon) >= 3:
            polygon_xy = _array(polygon, where + "polygon", path, 2, 2)[:, :2]
            if not np.isfinite(polygon_xy).all():
                polygon_xy = None
        lanes[str(feature_id)] = LaneFeature(
            lane_id=str(feature_id),
            polyline_xy=polyline,
            polygon_xy=polygon_xy,
            exit_lanes=tuple(str(x) for x in feature.get("exit_lanes", ()) or ()),
            entry_lanes=tuple(str(x) for x in feature.get("entry_lanes", ()) or ()),
        )
    return lanes


def parse_outline_rings(map_features: Mapping[str, Any]) -> list[NDArray[np.float64]]:
    """Closed ``boundary_<n>`` polylines: the drivable-area outline of ScenarioNet's nuScenes converter."""
    rings = []
    for feature_id, feature in map_features.items():
        if not str(feature_id).startswith("boundary_") or not isinstance(feature, Mapping):
            continue
        polyline = feature.get("polyline")
        if polyline is None:
            continue
        ring = np.asarray(polyline, dtype=np.float64)
        if ring.ndim != 2 or len(ring) < 4 or not np.isfinite(ring).all():
            continue
        ring = ring[:, :2]
        if np.linalg.norm(ring[0] - ring[-1]) < 1e-6:
            rings.append(ring)
    return rings


# ------------------------------------------------------------------------------ maps


#: The drivable-area outline is clipped to the scenario's tracks and lanes plus this margin (rings can span a
#: whole city map; clipping first keeps the even-odd fill fast).
OUTLINE_MARGIN_M = 100.0


def outline_area(ring_sets: Iterable[Sequence[NDArray[np.float64]]], window: shapely.Geometry) -> shapely.Geometry:
    """Union over ring sets of each set filled even-odd (shell minus holes), within ``window``.

    Each set (one file's rings) is filled on its own, as a hole ring must meet its shell; identical
    sets are filled once.
    """
    areas: dict[bytes, shapely.Geometry] = {}
    for rings in ring_sets:
        if not rings:
            continue
        key = b"".join(sorted(np.round(r, 3).tobytes() for r in rings))
        if key in areas:
            continue
        polygons = shapely.make_valid(np.asarray([shapely.Polygon(r) for r in rings], dtype=object))
        filled: shapely.Geometry = shapely.Polygon()
        for piece in shapely.intersection(polygons, window):
            if not piece.is_empty:
                filled = shapely.symmetric_difference(filled, piece)
        areas[key] = filled
    return shapely.union_all(list(areas.values())) if areas else shapely.Polygon()


def build_road_map(
    map_id: str, lanes: Mapping[str, LaneFeature], outline: shapely.Geometry | None = None
) -> tuple[RoadMap, int]:
    """A RoadMap from lane features: exit/entry links as successors, drivable = union of lane areas.

    ``outline`` (a drivable-area polygon, see :func:`outline_area`) joins the union when given.

    Returns the map and the number of degenerate lanes (fewer than two distinct points) dropped.
    """
    usable = [
        lane
        for lane_id, lane in sorted(lanes.items())
        if len(lane.polyline_xy) >= 2 and np.linalg.norm(np.diff(lane.polyline_xy, axis=0), axis=1).sum() > 1e-3
    ]
    index = {lane.lane_id: i for i, lane in enumerate(usable)}
    successors: list[set[int]] = [set() for _ in usable]
    for i, lane in enumerate(usable):
        successors[i].update(index[s] for s in lane.exit_lanes if s in index and index[s] != i)
        for entry in lane.entry_lanes:
            if entry in index and index[entry] != i:
                successors[index[entry]].add(i)
    polygons = [
        shapely.make_valid(shapely.Polygon(lane.polygon_xy))
        if lane.polygon_xy is not None
        else shapely.buffer(shapely.LineString(lane.polyline_xy), FALLBACK_LANE_HALF_WIDTH_M)
        for lane in usable
    ]
    pieces = np.asarray([p for p in polygons if not p.is_empty], dtype=object)
    if outline is not None and not outline.is_empty:
        # lanes inside the outline add nothing; leaving them out makes the union several times faster
        shapely.prepare(outline)
        outside = pieces[~shapely.contains(outline, pieces)] if len(pieces) else pieces
        pieces = np.concatenate([np.asarray([outline], dtype=object), outside])
    area = shapely.union_all(pieces) if len(pieces) else shapely.Polygon()
    road_map = RoadMap.from_lanes(
        map_id,
        [lane.polyline_xy for lane in usable],
        [lane.lane_id for lane in usable],
        [sorted(s) for s in successors],
        area,
    )
    return road_map, len(lanes) - len(usable)


# ------------------------------------------------------------------------------ import


def scenario_files(src: str | Path) -> list[Path]:
    """The scenario pickles under ``src`` (a file or a folder, searched recursively), sorted."""
    src = Path(src)
    if src.is_file():
        return [src]
    if not src.is_dir():
        raise DataError(f"{src}: no such file or folder")
    files = sorted(p for p in src.rglob("*.pkl") if p.name not in NON_SCENARIO_FILES)
    if not files:
        raise DataError(f"{src}: no ScenarioNet scenario files (*.pkl) found")
    return files


def import_scenarionet(
    src: str | Path,
    out: str | Path,
    split: str = "val",
    config: SampleConfig | None = None,
    strict: bool = False,
    limit: int | None = None,
    target_types: Sequence[str] = ("vehicle",),
    present_index: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> ImportReport:
    """Import ScenarioNet scenario files into a new dataset directory ``out`` (:class:`ScenarioNetSource`)."""
    source = ScenarioNetSource(src, split, config, strict, limit, tuple(target_types), present_index, progress)
    return source.import_to(out)


@register_source("scenarionet")
@dataclass
class ScenarioNetSource(Source):
    """ScenarioNet scenario files (a file, or a folder searched recursively) -> samples of one ``split``.

    A skipped target (not observed at the present, no future, type not selected) is counted by
    reason, or raises :class:`DataError` with ``strict``. Bad files raise DataError and leave
    nothing at ``out``. ``progress`` is called with the number of files done so far. Counts:
    ``n_files`` (read), ``n_scenes`` (distinct scene ids), ``dropped_lanes``.
    """

    src: str | Path
    split: str = "val"
    config: SampleConfig | None = None
    strict: bool = False
    limit: int | None = None
    target_types: Sequence[str] = ("vehicle",)
    present_index: int | None = None
    progress: Callable[[int], None] | None = None

    def write(self, out: Path) -> dict[str, int]:
        src, split, strict = self.src, self.split, self.strict
        target_types, present_index = self.target_types, self.present_index
        config = self.config or SampleConfig()
        out = check_output_free(out)
        files = scenario_files(src)[: self.limit] if self.limit else scenario_files(src)
        unknown = set(target_types) - set(AGENT_TYPES)
        if unknown:
            raise DataError(f"unknown target type {sorted(unknown)[0]!r}; use some of {sorted(AGENT_TYPES)}")
        wanted_types = {AGENT_TYPES[t] for t in target_types}
        counts = {"n_files": len(files), "n_scenes": 0, "dropped_lanes": 0}
        source = {
            "kind": "scenarionet",
            "path": str(Path(src).resolve()),
            "files": len(files),
            "split": split,
            "present_index": present_index if present_index is not None else "metadata or 20",
            "target_types": list(target_types),
        }

        def scenarios() -> Iterator[Scenario]:
            for done, path in enumerate(files, start=1):
                yield parse_scenario(path, load_scenario_pickle(path), config.dt_s, present_index)
                if self.progress is not None:
                    self.progress(done)

        scenes: set[str] = set()
        with DatasetWriter(out, config, source) as writer:
            for scenario in scenarios():
                map_id = f"{scenario.dataset_name}/{scenario.map_name}/{scenario.scenario_id}"
                road_map, dropped = build_road_map(map_id, scenario.lanes, _scenario_outline(scenario))
                counts["dropped_lanes"] += dropped
                writer.add_map(road_map)
                arrays, meta = _scenario_samples(scenario, road_map, config, split, wanted_types, writer, strict)
                writer.add(arrays, meta)
                scenes.add(scenario.scene_id)
                counts["n_scenes"] = len(scenes)
            writer.source["dropped_lanes"] = counts["dropped_lanes"]
            writer.close()
        return counts


def _scenario_outline(scenario: Scenario) -> shapely.Geometry:
    """The scenario's drivable-area outline, clipped to its tracks and lanes plus a margin."""
    seen = scenario.tracks.xy[scenario.tracks.valid]
    points = np.concatenate([seen, *(lane.polyline_xy for lane in scenario.lanes.values())])
    low, high = points.min(axis=0) - OUTLINE_MARGIN_M, points.max(axis=0) + OUTLINE_MARGIN_M
    return outline_area([scenario.outline_rings], shapely.box(low[0], low[1], high[0], high[1]))


def _scenario_samples(
    scenario: Scenario,
    road_map: RoadMap,
    config: SampleConfig,
    split: str,
    wanted_types: set[int],
    writer: DatasetWriter,
    strict: bool,
) -> tuple[dict[str, NDArray], pd.DataFrame]:
    tracks = scenario.tracks
    tracks.map_id = road_map.map_id
    index_of = {agent_id: i for i, agent_id in enumerate(tracks.agent_ids.tolist())}
    present = scenario.present_frame
    chosen: list[int] = []
    if not scenario.target_ids:
        if strict:
            raise DataError(f"{scenario.path}: field 'metadata/tracks_to_predict' is empty (--strict)")
        writer.count_skip("scenario has no track to predict")
    for target in scenario.target_ids:
        agent = index_of[target]
        reason = None
        if int(tracks.agent_type[agent]) not in wanted_types:
            reason = "target type not selected"
        elif not tracks.valid[agent, present]:
            reason = "target not observed at the present"
        elif not tracks.valid[agent, present + 1 : present + 1 + config.future_frames].any():
            reason = "target has no future"
        if reason is None:
            chosen.append(agent)
            continue
        if strict:
            raise DataError(f"{scenario.path}: target {target!r} skipped: {reason} (--strict)")
        writer.count_skip(reason)
    target_agent = np.asarray(chosen, dtype=np.int64)
    arrays, meta = build_samples(
        tracks, road_map, target_agent, np.full(len(chosen), present, dtype=np.int64), config, split
    )
    meta["sample_id"] = [f"{scenario.scenario_id}/{t}" for t in meta["target_id"]]
    meta["scenario_id"] = scenario.scenario_id
    meta["source_file"] = scenario.path.name
    return arrays, meta
