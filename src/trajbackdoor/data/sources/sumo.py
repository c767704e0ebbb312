"""The embedded default data source: traffic simulated by SUMO on a generated grid or real city maps.

A split is made of simulation runs of its own, each with its own seed (splits never share a
vehicle or a moment), so train, val and test are independent; a long split is cut into several
runs of at most ``RunConfig.shard_minutes`` that SUMO simulates in parallel. A run goes:

1. network: ``grid`` is made by ``netgenerate`` (5 x 5 junctions with traffic lights, 2 lanes per
   direction); the OSM city networks ship with SUMO (``$SUMO_HOME/tools/game``);
2. demand: ``randomTrips.py`` (routed by ``duarouter``) with a fixed period per network, cars drawn
   from a small distribution of passenger car sizes;
3. simulation: ``sumo`` with a physics step of 0.1 s (finer than the 0.5 s recording), smooth lane
   changes (``--lanechange.duration 3``; without it a lane change is a 3.2 m jump in one step),
   floating car data written every 0.5 s as Parquet. Measured here (one hour of ``grid``, 1 M
   rows): pyarrow reads the Parquet in ~0.9 s, the XML form (4x larger) takes ~5 s with
   ``iterparse``; stepping SUMO through TraCI and asking for positions is ~3x slower than SUMO
   writing FCD itself, and libsumo is not part of the ``eclipse-sumo`` wheel;
4. conversion: SUMO's position is the front bumper and its angle is degrees clockwise from north,
   so ``yaw_rad = pi/2 - radians(angle)`` and ``centre = front - length/2 * (cos yaw, sin yaw)``;
   tracks are cut where a vehicle jumps (a gap in its record, as a teleport leaves, or a 0.5 s
   step longer than its speeds allow + 2 m); the pieces become separate agents (``id~1``, ...),
   so no neighbour jumps inside a sample either. SUMO's angle is the lane tangent at the front
   bumper, so in tight junction turns the heading can lag the body's by a few tenths of a radian;
5. samples: each vehicle's record is cut into windows of ``H + T`` frames (8.5 s) with a stride of
   ``H + T`` frames, so the windows of one vehicle never overlap; the present is the window's
   frame ``H - 1``. A window with a position jump is dropped and counted
   (``"position jump (teleport)"``), as is one whose target is off the drivable area at the
   present. The first ``warmup_s`` of a run (an empty network filling up) give no samples.
   Neighbours, lanes and the target frame come from :func:`~trajbackdoor.data.builder.build_samples`.

The road map of a network (``map_id`` = its name) comes from the same ``.net.xml`` via sumolib:
lanes that allow passenger cars, internal junction lanes included so the lane graph is connected
through junctions; the drivable area is the union of the lanes buffered by half their width plus
the junction shapes. Runs are deterministic: the same seed gives the same dataset, byte for byte
(command lines are recorded with ``$SUMO_HOME`` and run-folder-relative paths).

Presets (:data:`PRESETS`) are target sample counts per split; the minutes follow from the
network's measured yield (:attr:`NetworkSpec.samples_per_minute`). ``--minutes M`` sets the train
run and scales val and test by the nuScenes prediction split (8,560 and 9,041 per 32,186).
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import shapely
from numpy.typing import NDArray

from trajbackdoor.core.errors import ConfigError, DataError
from trajbackdoor.core.io import check_output_free
from trajbackdoor.data.builder import SceneTracks, build_samples
from trajbackdoor.data.dataset import AGENT_TYPES, SPLITS, DatasetWriter, SampleConfig
from trajbackdoor.data.maps import RoadMap
from trajbackdoor.data.sources.base import Source, register_source

#: Skip reasons recorded in ``dataset.json`` (``skipped``).
SKIP_JUMP = "position jump (teleport)"
SKIP_OFF_ROAD = "target off the drivable area at the present"

#: A step between two 0.5 s frames longer than what the speeds allow plus this is a jump.
JUMP_MARGIN_M = 2.0
#: Tolerance of the on-road check of targets (lane-shape corners, vehicles cutting a corner).
ON_ROAD_TOLERANCE_M = 0.5
#: Size of a scene: samples are built in chunks of this many seconds of present times.
SCENE_SECONDS = 60.0
#: Val and test runs are this share of the train run's minutes (the nuScenes prediction split:
#: 32,186 train / 8,560 train-val / 9,041 val instances).
SPLIT_SHARE = {"train": 1.0, "val": 8560 / 32186, "test": 9041 / 32186}


@dataclass(frozen=True)
class NetworkSpec:
    """A road network and the demand that keeps it busy without gridlock."""

    name: str
    description: str
    #: Path under ``$SUMO_HOME`` of the shipped network; ``None`` for the generated grid.
    sumo_path: str | None
    #: One vehicle departs every ``period_s`` seconds (randomTrips ``--period``).
    period_s: float
    fringe_factor: float
    min_distance_m: float
    #: Samples per simulated minute of one run (measured, approximate): sizes the presets.
    samples_per_minute: float


NETWORKS: dict[str, NetworkSpec] = {
    spec.name: spec
    for spec in (
        NetworkSpec("grid", "5 x 5 junctions with traffic lights, 200 m blocks, 2 lanes per direction",
                    None, 1.0, 10.0, 300.0, 950.0),
        NetworkSpec("braunschweig", "Braunschweig city centre (OSM, ships with SUMO: tools/game/bs3d)",
                    "tools/game/bs3d/bs.net.xml", 4.0, 5.0, 300.0, 690.0),
        NetworkSpec("ingolstadt", "Ingolstadt junction area (OSM, ships with SUMO: tools/game/fkk_in)",
                    "tools/game/fkk_in/ingolstadt.net.xml.gz", 2.0, 5.0, 100.0, 200.0),
        NetworkSpec("drt", "a German town (OSM, the DRT game map that ships with SUMO: tools/game/DRT)",
                    "tools/game/DRT/osm.net.xml", 1.0, 5.0, 300.0, 890.0),
    )
}  # fmt: skip

#: Target sample counts per split of the presets; minutes follow from the network's yield.
PRESETS: dict[str, dict[str, int]] = {
    "tiny": {"train": 1200, "val": 400, "test": 400},
    "demo": {"train": 20000, "val": 3000, "test": 3000},
    "paper": {"train": 32186, "val": 8560, "test": 9041},
}

#: Passenger car sizes (length, width in metres) drawn per vehicle, with probabilities.
CAR_TYPES: dict[str, tuple[float, float, float]] = {
    "car_small": (4.0, 1.7, 0.3),
    "car": (4.6, 1.8, 0.5),
    "car_large": (5.1, 1.95, 0.2),
}


@dataclass(frozen=True)
class RunConfig:
    """How one simulation run is made and recorded."""

    step_length_s: float = 0.1
    warmup_s: float = 120.0
    lanechange_duration_s: float = 3.0
    #: Frames between the starts of consecutive windows of one vehicle (H + T: no overlap).
    stride_frames: int = 17
    #: SUMO's ``--time-to-teleport`` (seconds a blocked vehicle waits before it is teleported);
    #: ``None`` keeps SUMO's default (300 s).
    time_to_teleport_s: float | None = None
    #: A split longer than this is simulated as several runs (own seeds, in parallel).
    shard_minutes: float = 30.0


@dataclass
class RunResult:
    """What one run produced: its samples were streamed into the writer; this is its record."""

    split: str
    seed: int
    minutes: float
    n_samples: int
    skipped: dict[str, int]
    commands: list[list[str]]
    sumo_statistics: dict[str, Any]
    seconds: dict[str, float] = field(default_factory=dict)


# ------------------------------------------------------------------------------- SUMO installation


def sumo_home() -> Path:
    """``$SUMO_HOME`` of the installed ``eclipse-sumo`` package (the environment variable wins)."""
    env = os.environ.get("SUMO_HOME")
    if env and Path(env, "bin").is_dir():
        return Path(env)
    try:
        import sumo
    except ImportError as exc:
        raise DataError("SUMO is not installed: pip install eclipse-sumo==1.28.0 (and sumolib, traci)") from exc
    return Path(sumo.SUMO_HOME)


def sumo_version() -> str:
    try:
        return metadata.version("eclipse-sumo")
    except metadata.PackageNotFoundError:
        return "unknown"


def network_spec(name: str) -> NetworkSpec:
    """The network called ``name``; an unknown name raises :class:`DataError` naming it."""
    if name not in NETWORKS:
        raise DataError(f"unknown network {name!r}; choose one of {', '.join(NETWORKS)}")
    return NETWORKS[name]


def split_seed(seed: int, split: str, shard: int = 0) -> int:
    """The seed of a run (a split's shard), derived from the dataset seed: distinct for every run."""
    if not 0 <= shard < 100:
        raise ConfigError(f"a split has at most 100 runs, got shard {shard}; raise RunConfig.shard_minutes")
    return (int(seed) * 1000 + 1 + 100 * SPLITS.index(split) + shard) % (2**31 - 1)


def split_minutes(network: str, minutes: float | None = None, preset: str | None = None) -> dict[str, float]:
    """Simulated minutes per split: ``minutes`` for train (val, test scaled as nuScenes) or a preset."""
    spec = network_spec(network)
    if minutes is not None:
        if not (math.isfinite(minutes) and minutes > 0):
            raise ConfigError(f"--minutes must be a positive number, got {minutes}")
        return {split: round(minutes * SPLIT_SHARE[split], 3) for split in SPLITS}
    preset = preset or "demo"
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    return {split: round(max(count / spec.samples_per_minute, 0.5), 3) for split, count in PRESETS[preset].items()}


def _run(command: list[str], cwd: Path, what: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "SUMO_HOME": str(sumo_home())}
    result = subprocess.run(command, cwd=cwd, capture_output=True, text=True, env=env, check=False)
    if result.returncode != 0:
        tail = (result.stderr or result.stdout).strip().splitlines()[-3:]
        raise DataError(f"{what} failed (exit {result.returncode}): {' | '.join(tail)}")
    return result


def _display(command: list[str]) -> list[str]:
    """A command line as recorded: SUMO paths relative to $SUMO_HOME, run-folder files by name."""
    home = str(sumo_home())
    out = []
    for i, arg in enumerate(command):
        if i == 0 and arg == sys.executable:
            out.append("python")
        else:
            out.append(arg.replace(home, "$SUMO_HOME"))
    return out


# ----------------------------------------------------------------------------------- the network


def prepare_network(name: str, workdir: Path) -> tuple[Path, list[list[str]]]:
    """The ``.net.xml`` of network ``name`` (generated into ``workdir`` for ``grid``), and commands."""
    spec = network_spec(name)
    if spec.sumo_path is not None:
        path = sumo_home() / spec.sumo_path
        if not path.exists():
            raise DataError(f"{path}: network file of {name!r} missing from the SUMO installation")
        return path, []
    command = [
        str(sumo_home() / "bin" / "netgenerate"),
        "--grid", "--grid.number", "5", "--grid.length", "200", "--grid.attach-length", "100",
        "--default.lanenumber", "2", "--default.speed", "13.89",
        "--default-junction-type", "traffic_light", "--no-turnarounds", "true",
        "--seed", "1", "--output-file", "grid.net.xml", "--no-warnings",
    ]  # fmt: skip
    _run(command, workdir, "netgenerate")
    return workdir / "grid.net.xml", [_display(command)]


def road_map_from_net(net_path: Path, map_id: str) -> RoadMap:
    """The lane graph and drivable area of a SUMO network, for passenger cars.

    Internal (junction) lanes are kept so a lane continues through a junction; lanes too short to
    resample are bypassed (their predecessors link to their successors).
    """
    import sumolib

    net = sumolib.net.readNet(str(net_path), withInternal=True)
    lanes = [lane for edge in net.getEdges(withInternal=True) for lane in edge.getLanes() if lane.allows("passenger")]
    index = {lane.getID(): i for i, lane in enumerate(lanes)}
    successors: list[set[int]] = [set() for _ in lanes]
    for i, lane in enumerate(lanes):
        for connection in lane.getOutgoing():
            via = connection.getViaLaneID()
            target = via if via and via in index else connection.getToLane().getID()
            if target in index:
                successors[i].add(index[target])
    shapes = [np.asarray(lane.getShape(), dtype=np.float64)[:, :2] for lane in lanes]
    lengths = [float(np.linalg.norm(np.diff(s, axis=0), axis=1).sum()) if len(s) > 1 else 0.0 for s in shapes]
    keep = [length > 0.1 for length in lengths]
    successors = _bypass(successors, keep)
    new_index = np.cumsum(keep) - 1
    kept = [i for i in range(len(lanes)) if keep[i]]
    if not kept:
        raise DataError(f"{net_path}: no lane allows passenger cars")

    buffers = shapely.buffer(
        [shapely.LineString(shapes[i]) for i in kept],
        [lanes[i].getWidth() / 2 + 0.05 for i in kept],
        cap_style="flat",
    )
    node_ids = {lanes[i].getEdge().getFromNode().getID() for i in kept} | {
        lanes[i].getEdge().getToNode().getID() for i in kept
    }
    junctions = []
    for node in net.getNodes():
        shape = node.getShape()
        if node.getID() in node_ids and shape is not None and len(shape) >= 3:
            polygon = shapely.Polygon(np.asarray(shape, dtype=np.float64)[:, :2])
            junctions.append(polygon if polygon.is_valid else shapely.make_valid(polygon))
    area = shapely.union_all([*buffers, *junctions]).simplify(0.05)
    return RoadMap.from_lanes(
        map_id,
        [shapes[i] for i in kept],
        [lanes[i].getID() for i in kept],
        [sorted(int(new_index[s]) for s in successors[i]) for i in kept],
        area,
        resample_spacing_m=1.0,
    )


def _bypass(successors: list[set[int]], keep: list[bool]) -> list[set[int]]:
    """Successor sets with the dropped lanes bridged over (a dropped lane's successors are inherited)."""
    out = [set(s) for s in successors]
    for _ in range(8):  # chains of dropped lanes are short
        changed = False
        for succ in out:
            dropped = [s for s in succ if not keep[s]]
            for s in dropped:
                succ.discard(s)
                succ.update(out[s] - {s})
                changed = True
        if not changed:
            break
    return out


# ------------------------------------------------------------------------------ demand and run


def _write_vtypes(path: Path) -> None:
    lines = ["<additional>", '    <vTypeDistribution id="cars">']
    for name, (length, width, probability) in CAR_TYPES.items():
        lines.append(
            f'        <vType id="{name}" vClass="passenger" length="{length}" width="{width}" '
            f'probability="{probability}"/>'
        )
    lines += ["    </vTypeDistribution>", "</additional>"]
    path.write_text("\n".join(lines) + "\n")


def simulate_run(
    net_path: Path, spec: NetworkSpec, workdir: Path, seed: int, end_s: float, run: RunConfig
) -> tuple[Path, list[list[str]], dict[str, Any], dict[str, float]]:
    """Demand + simulation of one run in ``workdir``: the FCD Parquet file, commands, SUMO statistics."""
    seconds: dict[str, float] = {}
    home = sumo_home()
    _write_vtypes(workdir / "types.add.xml")
    # a generated network lies beside the run folder: name it relatively so the record is portable
    in_home = Path(net_path).resolve().is_relative_to(home.resolve())
    net_arg = str(net_path) if in_home else os.path.relpath(net_path, workdir)
    trips = [
        sys.executable, str(home / "tools" / "randomTrips.py"),
        "--net-file", net_arg, "--output-trip-file", "trips.xml", "--route-file", "routes.rou.xml",
        "--begin", "0", "--end", f"{end_s:g}", "--period", f"{spec.period_s:g}", "--seed", str(seed),
        "--fringe-factor", f"{spec.fringe_factor:g}", "--min-distance", f"{spec.min_distance_m:g}",
        "--vclass", "passenger", "--additional-file", "types.add.xml",
        "--trip-attributes", 'type="cars" departLane="best" departSpeed="max"', "--remove-loops",
    ]  # fmt: skip
    start = time.perf_counter()
    _run(trips, workdir, "randomTrips.py")
    seconds["demand_s"] = time.perf_counter() - start
    sim = [
        str(home / "bin" / "sumo"),
        "--net-file", net_arg, "--route-files", "routes.rou.xml",
        "--begin", "0", "--end", f"{end_s:g}", "--step-length", f"{run.step_length_s:g}",
        "--lanechange.duration", f"{run.lanechange_duration_s:g}", "--seed", str(seed),
        "--fcd-output", "fcd.parquet", "--device.fcd.period", "0.5",
        "--fcd-output.attributes", "x,y,angle,type,speed",
        "--statistic-output", "statistics.xml", "--no-step-log", "true", "--no-warnings", "true",
        "--duration-log.disable", "true",
    ]  # fmt: skip
    if run.time_to_teleport_s is not None:
        sim += ["--time-to-teleport", f"{run.time_to_teleport_s:g}"]
    start = time.perf_counter()
    _run(sim, workdir, "sumo")
    seconds["simulate_s"] = time.perf_counter() - start
    return (
        workdir / "fcd.parquet",
        [_display(trips), _display(sim)],
        _read_statistics(workdir / "statistics.xml"),
        seconds,
    )


def _read_statistics(path: Path) -> dict[str, Any]:
    """Vehicle counts and teleports from SUMO's ``--statistic-output``."""
    if not path.exists():
        return {}
    root = ET.parse(path).getroot()
    out: dict[str, Any] = {}
    for tag in ("vehicles", "teleports"):
        element = root.find(tag)
        if element is not None:
            out[tag] = {k: _number(v) for k, v in element.attrib.items()}
    return out


def _number(value: str) -> float | int | str:
    try:
        number = float(value)
    except ValueError:
        return value
    return int(number) if number.is_integer() else number


# ----------------------------------------------------------------------------- tracks and samples


@dataclass
class RunTracks:
    """Floating car data of one run, one row per (vehicle, frame), sorted by vehicle then frame."""

    vehicle: NDArray[np.int64]  # [R] index into names
    frame: NDArray[np.int64]  # [R] time / dt
    xy: NDArray[np.float64]  # [R, 2] vehicle centre
    yaw_rad: NDArray[np.float64]  # [R]
    size_m: NDArray[np.float32]  # [R, 2] length, width
    segment: NDArray[np.int64]  # [R] track piece between jumps, numbered per vehicle
    jump: NDArray[np.bool_]  # [R] the step into this row is a jump (or follows a gap)
    names: list[str]


def read_fcd(path: Path, dt_s: float = 0.5) -> RunTracks:
    """Read SUMO's FCD Parquet, convert front bumper / compass angle to centre / yaw, find jumps."""
    try:
        table = pq.read_table(
            path,
            columns=[
                "timestep_time",
                "vehicle_id",
                "vehicle_x",
                "vehicle_y",
                "vehicle_angle",
                "vehicle_type",
                "vehicle_speed",
            ],
        )
    except (OSError, pa.ArrowException) as exc:
        raise DataError(f"{path}: cannot read SUMO's FCD output ({exc})") from exc
    ids = table.column("vehicle_id").combine_chunks().dictionary_encode()
    vehicle = ids.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    names = [str(n) for n in ids.dictionary.to_pylist()]
    types = table.column("vehicle_type").combine_chunks().dictionary_encode()
    type_names = [str(n) for n in types.dictionary.to_pylist()]
    sizes = np.asarray([CAR_TYPES.get(n, (5.0, 1.8, 0.0))[:2] for n in type_names], dtype=np.float32).reshape(-1, 2)
    size_m = sizes[types.indices.to_numpy(zero_copy_only=False)]
    frame = np.rint(table.column("timestep_time").to_numpy() / dt_s).astype(np.int64)
    front = np.stack([table.column("vehicle_x").to_numpy(), table.column("vehicle_y").to_numpy()], axis=-1)
    angle_deg = table.column("vehicle_angle").to_numpy().astype(np.float64)
    order = np.lexsort((frame, vehicle))
    vehicle, frame, front, angle_deg, size_m = (
        vehicle[order],
        frame[order],
        front[order],
        angle_deg[order],
        size_m[order],
    )
    yaw = np.pi / 2 - np.deg2rad(angle_deg)
    yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
    heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    centre = front - 0.5 * size_m[:, :1].astype(np.float64) * heading
    # jumps: a gap in the record, or a step longer than the speeds allow (teleport)
    speed = table.column("vehicle_speed").to_numpy().astype(np.float64)[order]
    same = np.zeros(len(vehicle), dtype=bool)
    same[1:] = vehicle[1:] == vehicle[:-1]
    step = np.zeros(len(vehicle))
    step[1:] = np.linalg.norm(np.diff(front, axis=0), axis=1)
    gap = np.zeros(len(vehicle), dtype=bool)
    gap[1:] = np.diff(frame) != 1
    allowed = np.zeros(len(vehicle))
    allowed[1:] = 0.5 * (speed[1:] + speed[:-1]) * dt_s
    jump = same & (gap | (step > allowed + JUMP_MARGIN_M))
    # segment number per vehicle: jumps so far within the vehicle
    jumps_before = np.cumsum(jump)
    first_row = np.flatnonzero(~same)
    vehicle_first = np.repeat(first_row, np.diff(np.append(first_row, len(vehicle))))
    segment: NDArray[np.int64] = (jumps_before - jumps_before[vehicle_first]).astype(np.int64)
    return RunTracks(vehicle, frame, centre, yaw, size_m, segment, jump, names)


def candidate_windows(
    tracks: RunTracks, window_frames: int, stride_frames: int, first_frame: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
    """Windows of each vehicle's record: (row of the window's first frame, vehicle, clean?).

    Starts are ``max(first seen, first_frame) + k * stride``, up to the vehicle's last frame. A
    window is clean when its frames are one unbroken segment (no gap, no jump).
    """
    same_next = np.zeros(len(tracks.vehicle), dtype=bool)
    same_next[:-1] = tracks.vehicle[1:] == tracks.vehicle[:-1]
    starts = np.flatnonzero(np.concatenate([[True], ~same_next[:-1]])) if len(tracks.vehicle) else np.zeros(0, int)
    ends = np.append(starts[1:], len(tracks.vehicle)) - 1
    first = np.maximum(tracks.frame[starts], first_frame)
    last = tracks.frame[ends]
    count = np.maximum((last - first - (window_frames - 1)) // stride_frames + 1, 0)
    veh = np.repeat(tracks.vehicle[starts], count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    start_frame = np.repeat(first, count) + k * stride_frames
    # rows are sorted by (vehicle, frame): locate the window's first and last frames
    key = tracks.vehicle * (1 << 32) + tracks.frame
    row0 = np.searchsorted(key, veh * (1 << 32) + start_frame)
    row1 = np.searchsorted(key, veh * (1 << 32) + start_frame + window_frames - 1)
    safe0 = np.minimum(row0, len(key) - 1)
    safe1 = np.minimum(row1, len(key) - 1)
    found = (key[safe0] == veh * (1 << 32) + start_frame) & (
        key[safe1] == veh * (1 << 32) + start_frame + window_frames - 1
    )
    clean = found & (safe1 - safe0 == window_frames - 1) & (tracks.segment[safe0] == tracks.segment[safe1])
    return row0, veh, clean


def iter_scenes(
    tracks: RunTracks,
    window_rows: NDArray[np.int64],
    config: SampleConfig,
    scene_prefix: str,
    map_id: str,
    dt_s: float,
) -> Iterator[tuple[SceneTracks, NDArray[np.int64], NDArray[np.int64]]]:
    """Chunks of the run as scenes, with the (target agent, present frame) pairs of each chunk."""
    h, t = config.history_frames, config.future_frames
    present = tracks.frame[window_rows] + h - 1
    chunk_frames = round(SCENE_SECONDS / dt_s)
    chunk = present // chunk_frames
    by_frame = np.argsort(tracks.frame, kind="stable")
    frames_sorted = tracks.frame[by_frame]
    agent_key = tracks.vehicle * 4096 + tracks.segment
    for c in np.unique(chunk):
        in_chunk = chunk == c
        lo, hi = int(c * chunk_frames - (h - 1)), int((c + 1) * chunk_frames + t)
        rows = by_frame[np.searchsorted(frames_sorted, lo) : np.searchsorted(frames_sorted, hi, side="right")]
        keys, agent = np.unique(agent_key[rows], return_inverse=True)
        n_frames = hi - lo + 1
        xy = np.zeros((len(keys), n_frames, 2))
        yaw = np.zeros((len(keys), n_frames))
        valid = np.zeros((len(keys), n_frames), dtype=bool)
        size = np.zeros((len(keys), 2), dtype=np.float32)
        local_frame = tracks.frame[rows] - lo
        xy[agent, local_frame] = tracks.xy[rows]
        yaw[agent, local_frame] = tracks.yaw_rad[rows]
        valid[agent, local_frame] = True
        size[agent] = tracks.size_m[rows]
        vehicle_of_key, segment_of_key = keys // 4096, keys % 4096
        agent_ids = np.asarray(
            [tracks.names[v] + (f"~{s}" if s else "") for v, s in zip(vehicle_of_key, segment_of_key, strict=True)],
            dtype=np.str_,
        )
        scene = SceneTracks(
            scene_id=f"{scene_prefix}/{int(c):04d}",
            map_id=map_id,
            agent_ids=agent_ids,
            xy=xy,
            yaw_rad=yaw,
            valid=valid,
            agent_type=np.full(len(keys), AGENT_TYPES["vehicle"], dtype=np.int8),
            size_m=size,
            frame_time_s=(np.arange(lo, hi + 1) * dt_s).astype(np.float64),
        )
        targets = window_rows[in_chunk]
        target_key = agent_key[targets]
        target_agent = np.searchsorted(keys, target_key)
        yield scene, target_agent, present[in_chunk] - lo


def convert_run(
    tracks: RunTracks,
    road_map: RoadMap,
    config: SampleConfig,
    run: RunConfig,
    split: str,
    scene_prefix: str,
    sink: Callable[[dict[str, NDArray], pd.DataFrame], None],
    skip: Callable[[str, int], None],
    on_chunk: Callable[[int, int], None] | None = None,
) -> int:
    """Cut a run's tracks into samples and hand them to ``sink``; returns the number kept."""
    window = config.history_frames + config.future_frames
    first_frame = math.ceil(run.warmup_s / config.dt_s)
    rows, _, clean = candidate_windows(tracks, window, run.stride_frames, first_frame)
    skip(SKIP_JUMP, int((~clean).sum()))
    rows = rows[clean]
    present_rows = rows + config.history_frames - 1
    on_road = road_map.on_road(tracks.xy[present_rows], tolerance_m=ON_ROAD_TOLERANCE_M)
    skip(SKIP_OFF_ROAD, int((~on_road).sum()))
    rows = rows[on_road]
    kept = 0
    chunks = list(iter_scenes(tracks, rows, config, scene_prefix, road_map.map_id, config.dt_s))
    for i, (scene, target_agent, present_frame) in enumerate(chunks):
        scene.check()
        arrays, meta = build_samples(scene, road_map, target_agent, present_frame, config, split)
        sink(arrays, meta)
        kept += len(meta)
        if on_chunk is not None:
            on_chunk(i + 1, len(chunks))
    return kept


# ------------------------------------------------------------------------------------ the dataset


ProgressHook = Callable[[str, float, float], None]


@dataclass(frozen=True)
class PlannedRun:
    """One simulation run of the plan: a split's shard, its seed and length."""

    split: str
    shard: int
    seed: int
    minutes: float


def plan_runs(minutes: Mapping[str, float], seed: int, shard_minutes: float) -> list[PlannedRun]:
    """Cut each split's minutes into shards of at most ``shard_minutes`` (runs of equal length).

    Shards are separate runs with their own seeds, so they can be simulated in parallel.
    """
    plan = []
    for split in SPLITS:
        if split not in minutes:
            continue
        n = max(1, math.ceil(minutes[split] / shard_minutes - 1e-9))
        plan += [PlannedRun(split, k, split_seed(seed, split, k), round(minutes[split] / n, 6)) for k in range(n)]
    return plan


def simulate_dataset(
    out: str | Path,
    network: str = "grid",
    minutes: Mapping[str, float] | None = None,
    seed: int = 0,
    strict: bool = False,
    config: SampleConfig | None = None,
    run: RunConfig | None = None,
    progress: ProgressHook | None = None,
    jobs: int | None = None,
) -> Path:
    """Simulate the runs of each split on ``network`` and write the dataset to ``out`` (:class:`SumoSource`);
    the dataset's path."""
    return SumoSource(network, minutes, seed, strict, config, run, progress, jobs).import_to(out).path


@register_source("sumo")
@dataclass
class SumoSource(Source):
    """Simulated traffic: the runs of each split on a SUMO ``network`` -> target-centric samples.

    ``minutes`` maps split -> simulated minutes after the warm-up (splits left out are not
    simulated); default: the ``demo`` preset. A split longer than ``run.shard_minutes`` is made of
    several runs. ``jobs`` SUMO processes run at once (default: the CPU count, at most 4) while
    finished runs are converted, in a fixed order, so the output does not depend on ``jobs``.
    ``strict`` turns any skipped sample into an error. ``progress(step, done, total)`` is told how
    far each step is. Counts: ``n_runs`` (SUMO runs; each run's record is in ``dataset.json``).
    """

    network: str = "grid"
    minutes: Mapping[str, float] | None = None
    seed: int = 0
    strict: bool = False
    config: SampleConfig | None = None
    run: RunConfig | None = None
    progress: ProgressHook | None = None
    jobs: int | None = None

    def write(self, out: Path) -> dict[str, int]:
        network, seed, strict, progress = self.network, self.seed, self.strict, self.progress
        spec = network_spec(network)
        out = check_output_free(out)
        minutes = dict(self.minutes) if self.minutes is not None else split_minutes(network, preset="demo")
        bad = [s for s in minutes if s not in SPLITS]
        if bad:
            raise ConfigError(f"unknown split {bad[0]!r} in minutes; use {SPLITS}")
        for split, value in minutes.items():
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"minutes of split {split!r} must be positive, got {value}")
        config = self.config or SampleConfig()
        run = self.run or RunConfig()
        if abs(config.dt_s - 0.5) > 1e-9:
            raise ConfigError(f"the SUMO source records every 0.5 s; SampleConfig.dt_s is {config.dt_s}")
        jobs = self.jobs or min(os.cpu_count() or 1, 4)
        report = progress or (lambda step, done, total: None)
        plan = plan_runs(minutes, seed, run.shard_minutes)
        with tempfile.TemporaryDirectory(prefix="trajbackdoor-sumo-") as tmp:
            workdir = Path(tmp)
            net_path, net_commands = prepare_network(network, workdir)
            network_file = str(net_path).replace(str(sumo_home()), "$SUMO_HOME") if spec.sumo_path else "grid.net.xml"
            source: dict[str, Any] = {
                "kind": "sumo",
                "network": network,
                "network_description": spec.description,
                "network_file": network_file,
                "network_commands": net_commands,
                "seed": int(seed),
                "minutes": minutes,
                "sumo_version": sumo_version(),
                "step_length_s": run.step_length_s,
                "record_period_s": config.dt_s,
                "warmup_s": run.warmup_s,
                "stride_frames": run.stride_frames,
                "lanechange_duration_s": run.lanechange_duration_s,
                "time_to_teleport_s": run.time_to_teleport_s,
                "demand": {"period_s": spec.period_s, "fringe_factor": spec.fringe_factor,
                           "min_distance_m": spec.min_distance_m, "car_types": CAR_TYPES},
                "runs": [],
            }  # fmt: skip
            window_s = (config.history_frames + config.future_frames) * config.dt_s
            with (
                DatasetWriter(out, config, source) as writer,
                ThreadPoolExecutor(max_workers=jobs) as pool,
            ):
                futures = []
                for planned in plan:  # SUMO runs in subprocesses: threads are enough to overlap them
                    run_dir = workdir / f"{planned.split}-{planned.shard}"
                    run_dir.mkdir()
                    end_s = math.ceil((run.warmup_s + planned.minutes * 60.0 + window_s) / config.dt_s) * config.dt_s
                    futures.append(pool.submit(simulate_run, net_path, spec, run_dir, planned.seed, end_s, run))
                report("map", 0, 1)
                road_map = road_map_from_net(net_path, network)
                writer.add_map(road_map)
                report("map", 1, 1)
                results: list[RunResult] = []
                try:
                    for i, (planned, future) in enumerate(zip(plan, futures, strict=True)):
                        report("simulate", i, len(plan))
                        fcd, commands, statistics, seconds = future.result()
                        report("simulate", i + 1, len(plan))
                        results.append(
                            _convert_planned(planned, fcd, commands, statistics, seconds, spec, road_map, config, run,
                                             writer, report)
                        )  # fmt: skip
                        shutil.rmtree(fcd.parent, ignore_errors=True)
                except BaseException:
                    for future in futures:
                        future.cancel()
                    raise
                writer.source["runs"] = [
                    {
                        "split": r.split,
                        "seed": r.seed,
                        "minutes": r.minutes,
                        "n_samples": r.n_samples,
                        "skipped": r.skipped,
                        "commands": r.commands,
                        "sumo_statistics": r.sumo_statistics,
                    }
                    for r in results
                ]
                if strict and writer.skipped:
                    reason, count = next(iter(sorted(writer.skipped.items())))
                    raise DataError(f"{out}: --strict: {count} samples skipped ({reason}); all skips: {writer.skipped}")
                writer.close()
        return {"n_runs": len(plan)}


def _convert_planned(
    planned: PlannedRun,
    fcd: Path,
    commands: list[list[str]],
    statistics: dict[str, Any],
    seconds: dict[str, float],
    spec: NetworkSpec,
    road_map: RoadMap,
    config: SampleConfig,
    run: RunConfig,
    writer: DatasetWriter,
    report: ProgressHook,
) -> RunResult:
    start = time.perf_counter()
    tracks = read_fcd(fcd, config.dt_s)
    skipped: dict[str, int] = {}

    def skip(reason: str, count: int) -> None:
        if count:
            skipped[reason] = skipped.get(reason, 0) + count
            writer.count_skip(reason, count)

    step = f"convert {planned.split}" + (f" {planned.shard}" if planned.shard else "")
    n = convert_run(
        tracks,
        road_map,
        config,
        run,
        planned.split,
        f"sumo-{spec.name}-{planned.split}-seed{planned.seed}",
        writer.add,
        skip,
        on_chunk=lambda done, total: report(step, done, total),
    )
    seconds["convert_s"] = time.perf_counter() - start
    return RunResult(planned.split, planned.seed, planned.minutes, n, skipped, commands, statistics, seconds)
