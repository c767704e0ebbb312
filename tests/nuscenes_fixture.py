"""Write a small dataset in the nuScenes table format that nuscenes-devkit really loads.

What is written (``dataroot``):

- ``<version>/<table>.json`` -- the 13 tables ``NuScenes()`` loads, with the fields its reverse
  indexing and :class:`~nuscenes.prediction.PredictHelper` read;
- ``maps/<hash>.png`` -- the map mask the ``map`` table names (``NuScenes()`` checks it exists);
- ``maps/expansion/<location>.json`` -- a map expansion (v1.3): lane A (straight, heading
  ``LANE_YAW_RAD``), lane connector C (a 90 degree left arc) and lane B (straight), A -> C -> B in
  ``connectivity``, arcline paths, lane polygons and one drivable-area polygon around them;
- ``maps/prediction/prediction_scenes.json`` -- the challenge tokens per scene name.

Scene names come from the devkit's splits (``mini_train`` / ``mini_val`` by default), so
``get_prediction_challenge_split`` finds them. Every scene has the same agents (keyframes 0.5 s
apart, a little timestamp jitter), defined in :func:`agent_tracks`; positions are exact, so the
tests can compare against known values.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from nuscenes.map_expansion.arcline_path_utils import discretize_lane, pose_at_length
from PIL import Image

LOCATION = "boston-seaport"
LANE_START = (600.0, 1600.0)
LANE_YAW_RAD = 0.5
LANE_A_LENGTH_M = 100.0
CONNECTOR_RADIUS_M = 20.0
LANE_B_LENGTH_M = 60.0
SPEED_MPS = 8.0
DT_S = 0.5
START_US = 1_533_151_603_547_590
TABLES = (
    "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
    "sample_annotation", "sample_data", "scene", "sensor", "visibility",
)  # fmt: skip


def token(*parts: object) -> str:
    """A deterministic 32-hex token, like nuScenes tokens."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


@dataclass
class AgentTrack:
    name: str
    category: str
    frames: list[int]
    xy: np.ndarray  # [len(frames), 2]
    yaw_rad: np.ndarray
    size_wlh: tuple[float, float, float]


@dataclass
class FixtureScene:
    name: str
    token: str
    sample_tokens: list[str]
    agents: dict[str, AgentTrack]  # by name
    instance_tokens: dict[str, str]  # name -> instance token
    challenge: list[tuple[str, int]]  # (agent name, present frame)


@dataclass
class NuScenesFixture:
    dataroot: Path
    version: str
    scenes: list[FixtureScene]
    lane_tokens: dict[str, str]  # "A", "C", "B" -> token
    lane_points: dict[str, np.ndarray] = field(default_factory=dict)  # discretised by the devkit
    drivable_area: shapely.Polygon | None = None


def arcline_paths() -> dict[str, dict]:
    """The three arcline paths A (straight), C (left arc), B (straight), chained end to start."""
    a = {
        "start_pose": [*LANE_START, LANE_YAW_RAD],
        "shape": "LSL",
        "radius": 999.999,
        "segment_length": [0.0, LANE_A_LENGTH_M, 0.0],
    }
    a["end_pose"] = list(pose_at_length(a, LANE_A_LENGTH_M))
    arc = CONNECTOR_RADIUS_M * math.pi / 2
    c = {"start_pose": a["end_pose"], "shape": "LSL", "radius": CONNECTOR_RADIUS_M, "segment_length": [arc, 0.0, 0.0]}
    c["end_pose"] = list(pose_at_length(c, arc))
    b = {"start_pose": c["end_pose"], "shape": "LSL", "radius": 999.999, "segment_length": [0.0, LANE_B_LENGTH_M, 0.0]}
    b["end_pose"] = list(pose_at_length(b, LANE_B_LENGTH_M))
    return {"A": a, "C": c, "B": b}


def _chain_polyline() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, headings and stations of A + C + B discretised at 0.1 m (for placing agents)."""
    paths = arcline_paths()
    poses = np.array(discretize_lane([paths["A"], paths["C"], paths["B"]], 0.1))
    keep = np.concatenate([[True], np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1) > 1e-9])
    poses = poses[keep]
    station = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1))])
    return poses[:, :2], poses[:, 2], station


def along_lane(station_m: np.ndarray, lateral_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Global xy and yaw at stations along A -> C -> B, shifted ``lateral_m`` to the left."""
    points, yaw, station = _chain_polyline()
    x = np.interp(station_m, station, points[:, 0])
    y = np.interp(station_m, station, points[:, 1])
    heading = np.interp(station_m, station, np.unwrap(yaw))
    xy = np.stack([x - lateral_m * np.sin(heading), y + lateral_m * np.cos(heading)], axis=-1)
    return xy, heading


def agent_tracks(n_frames: int, extra_agents: int = 0) -> list[AgentTrack]:
    """The agents of every scene (frame f at time f * 0.5 s).

    - ``target``: a car on lane A at 8 m/s, every frame;
    - ``lead``: a car 20 m ahead on the lane at 8 m/s, missing at frame 3 (a gap);
    - ``early``: a car 3.5 m to the left, seen only in frames 0-5;
    - ``late``: a pedestrian 5 m to the right, seen only from frame 8 on;
    - ``cone``: a traffic cone beside the target (not a road user);
    - ``extra<i>``: more cars further back (benchmarks).
    """
    frames = np.arange(n_frames)
    t = frames * DT_S

    def car(name: str, start_m: float, lateral_m: float, keep: np.ndarray, category: str) -> AgentTrack:
        xy, yaw = along_lane(start_m + SPEED_MPS * t[keep], lateral_m)
        size = (1.9, 4.6, 1.7) if category.startswith("vehicle") else (0.7, 0.7, 1.8)
        return AgentTrack(name, category, frames[keep].tolist(), xy, yaw, size)

    tracks = [
        car("target", 10.0, 0.0, frames >= 0, "vehicle.car"),
        car("lead", 30.0, 0.0, frames != 3, "vehicle.car"),
        car("early", 5.0, 3.5, frames <= 5, "vehicle.car"),
        car("late", 12.0, -5.0, frames >= 8, "human.pedestrian.adult"),
    ]
    cone_xy, cone_yaw = along_lane(np.full(n_frames, 20.0), -2.5)
    tracks.append(AgentTrack("cone", "movable_object.trafficcone", frames.tolist(), cone_xy, cone_yaw, (0.4, 0.4, 0.8)))
    for i in range(extra_agents):
        tracks.append(car(f"extra{i}", -10.0 - 7.0 * i, 0.0 if i % 2 == 0 else 3.5, frames >= 0, "vehicle.car"))
    return tracks


def _quaternion(yaw_rad: float) -> list[float]:
    return [math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)]


def write_nuscenes_fixture(
    root: Path,
    version: str = "v1.0-mini",
    scene_names: Sequence[str] = ("scene-0061", "scene-0553", "scene-0103"),
    n_frames: int = 20,
    challenge: Sequence[tuple[str, int]] = (("target", 6), ("target", 7), ("lead", 6)),
    extra_agents: int = 0,
    omit_table: str | None = None,
    omit_connectivity_of: str | None = None,
    bad_instance_token: bool = False,
) -> NuScenesFixture:
    """Write the dataset under ``root`` (the dataroot); the ``omit_*`` / ``bad_*`` options break it."""
    root.mkdir(parents=True, exist_ok=True)
    tables: dict[str, list[dict]] = {name: [] for name in TABLES}
    tables["attribute"].append({"token": token("attr", "moving"), "name": "vehicle.moving", "description": ""})
    tables["visibility"].append({"token": "4", "level": "v80-100", "description": "visibility of whole object"})
    sensor = token("sensor", "LIDAR_TOP")
    tables["sensor"].append({"token": sensor, "channel": "LIDAR_TOP", "modality": "lidar"})
    calibrated = token("calibrated", "LIDAR_TOP")
    tables["calibrated_sensor"].append(
        {
            "token": calibrated,
            "sensor_token": sensor,
            "translation": [0.9, 0.0, 1.8],
            "rotation": [1.0, 0.0, 0.0, 0.0],
            "camera_intrinsic": [],
        }
    )
    log = token("log", LOCATION)
    tables["log"].append(
        {"token": log, "logfile": "fixture", "vehicle": "n015", "date_captured": "2018-08-01", "location": LOCATION}
    )
    mask_name = f"maps/{token('mask', LOCATION)}.png"
    tables["map"].append(
        {"token": token("map", LOCATION), "log_tokens": [log], "category": "semantic_prior", "filename": mask_name}
    )
    (root / "maps").mkdir(exist_ok=True)
    Image.new("L", (4, 4)).save(root / mask_name)

    categories: dict[str, str] = {}
    scenes: list[FixtureScene] = []
    prediction: dict[str, list[str]] = {}
    tracks = agent_tracks(n_frames, extra_agents)
    for scene_index, name in enumerate(scene_names):
        scene_token = token("scene", name)
        samples = [token("sample", name, f) for f in range(n_frames)]
        jitter_us = [int(20_000 * math.sin(3.0 * f + scene_index)) for f in range(n_frames)]
        times = [START_US + scene_index * 60_000_000 + f * 500_000 + jitter_us[f] for f in range(n_frames)]
        for f, sample in enumerate(samples):
            tables["sample"].append(
                {
                    "token": sample,
                    "timestamp": times[f],
                    "prev": samples[f - 1] if f > 0 else "",
                    "next": samples[f + 1] if f + 1 < n_frames else "",
                    "scene_token": scene_token,
                }
            )
            ego = token("ego", name, f)
            tables["ego_pose"].append(
                {"token": ego, "timestamp": times[f], "rotation": [1.0, 0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0]}
            )
            data = token("sample_data", name, f)
            tables["sample_data"].append(
                {
                    "token": data,
                    "sample_token": sample,
                    "ego_pose_token": ego,
                    "calibrated_sensor_token": calibrated,
                    "timestamp": times[f],
                    "fileformat": "pcd",
                    "is_key_frame": True,
                    "height": 0,
                    "width": 0,
                    "filename": f"samples/LIDAR_TOP/{data}.pcd.bin",
                    "prev": token("sample_data", name, f - 1) if f > 0 else "",
                    "next": token("sample_data", name, f + 1) if f + 1 < n_frames else "",
                }
            )
        tables["scene"].append(
            {
                "token": scene_token,
                "log_token": log,
                "nbr_samples": n_frames,
                "first_sample_token": samples[0],
                "last_sample_token": samples[-1],
                "name": name,
                "description": "fixture scene",
            }
        )
        instances: dict[str, str] = {}
        for track in tracks:
            if track.category not in categories:
                categories[track.category] = token("category", track.category)
                tables["category"].append(
                    {"token": categories[track.category], "name": track.category, "description": ""}
                )
            instance = token("instance", name, track.name)
            instances[track.name] = instance
            ann_tokens = [token("ann", name, track.name, f) for f in track.frames]
            for k, f in enumerate(track.frames):
                tables["sample_annotation"].append(
                    {
                        "token": ann_tokens[k],
                        "sample_token": samples[f],
                        "instance_token": instance,
                        "visibility_token": "4",
                        "attribute_tokens": [],
                        "translation": [float(track.xy[k, 0]), float(track.xy[k, 1]), 1.0],
                        "size": list(track.size_wlh),
                        "rotation": _quaternion(float(track.yaw_rad[k])),
                        "prev": ann_tokens[k - 1] if k > 0 else "",
                        "next": ann_tokens[k + 1] if k + 1 < len(ann_tokens) else "",
                        "num_lidar_pts": 10,
                        "num_radar_pts": 0,
                    }
                )
            tables["instance"].append(
                {
                    "token": instance,
                    "category_token": categories[track.category],
                    "nbr_annotations": len(ann_tokens),
                    "first_annotation_token": ann_tokens[0],
                    "last_annotation_token": ann_tokens[-1],
                }
            )
        prediction[name] = [f"{instances[agent]}_{samples[frame]}" for agent, frame in challenge]
        scenes.append(FixtureScene(name, scene_token, samples, {t.name: t for t in tracks}, instances, list(challenge)))
    if bad_instance_token:
        first = scene_names[0]
        prediction[first].append(f"{token('no such instance')}_{token('sample', first, 6)}")

    table_root = root / version
    table_root.mkdir(exist_ok=True)
    for name, records in tables.items():
        if name != omit_table:
            (table_root / f"{name}.json").write_text(json.dumps(records))
    (root / "maps" / "prediction").mkdir(exist_ok=True)
    (root / "maps" / "prediction" / "prediction_scenes.json").write_text(json.dumps(prediction))
    fixture = NuScenesFixture(root, version, scenes, {k: token("lane", k) for k in "ACB"})
    _write_map(root, fixture, omit_connectivity_of)
    return fixture


def _write_map(root: Path, fixture: NuScenesFixture, omit_connectivity_of: str | None) -> None:
    paths = arcline_paths()
    layers: dict[str, object] = {
        name: []
        for name in (
            "polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
            "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light", "lane_connector",
        )
    }  # fmt: skip
    nodes: list[dict] = layers["node"]  # type: ignore[assignment]
    polygons: list[dict] = layers["polygon"]  # type: ignore[assignment]

    def add_polygon(name: str, polygon: shapely.Polygon) -> str:
        node_tokens = []
        for k, (x, y) in enumerate(list(polygon.exterior.coords)[:-1]):
            node_tokens.append(token("node", name, k))
            nodes.append({"token": node_tokens[-1], "x": float(x), "y": float(y)})
        polygons.append({"token": token("polygon", name), "exterior_node_tokens": node_tokens, "holes": []})
        return token("polygon", name)

    lanes = fixture.lane_tokens
    for key in "ACB":
        points = np.array(discretize_lane([paths[key]], 0.5))[:, :2]
        fixture.lane_points[key] = points
        lane_polygon = shapely.LineString(points).buffer(1.75, cap_style="flat")
        polygon_token = add_polygon(f"lane-{key}", lane_polygon)
        if key == "C":
            layers["lane_connector"].append({"token": lanes[key], "polygon_token": polygon_token})  # type: ignore[attr-defined]
        else:
            layers["lane"].append(  # type: ignore[attr-defined]
                {
                    "token": lanes[key],
                    "polygon_token": polygon_token,
                    "lane_type": "CAR",
                    "from_edge_line_token": "",
                    "to_edge_line_token": "",
                    "left_lane_divider_segments": [],
                    "right_lane_divider_segments": [],
                }
            )
    chain = np.concatenate([fixture.lane_points[k] for k in "ACB"])
    area = shapely.LineString(chain).buffer(8.0).simplify(0.2)
    fixture.drivable_area = area
    layers["drivable_area"].append(  # type: ignore[attr-defined]
        {"token": token("drivable", 0), "polygon_tokens": [add_polygon("drivable", area)]}
    )
    connectivity = {
        lanes["A"]: {"incoming": [], "outgoing": [lanes["C"]]},
        lanes["C"]: {"incoming": [lanes["A"]], "outgoing": [lanes["B"]]},
        # a dangling outgoing token (released maps have them): dropped and counted
        lanes["B"]: {"incoming": [lanes["C"]], "outgoing": [token("lane", "outside")]},
    }
    if omit_connectivity_of is not None:
        del connectivity[lanes[omit_connectivity_of]]
    layers["arcline_path_3"] = {lanes[k]: [paths[k]] for k in "ACB"}
    layers["connectivity"] = connectivity
    layers["version"] = "1.3"
    layers["canvas_edge"] = [2979.5, 2118.1]
    (root / "maps" / "expansion").mkdir(parents=True, exist_ok=True)
    (root / "maps" / "expansion" / f"{LOCATION}.json").write_text(json.dumps(layers))
