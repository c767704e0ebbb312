"""Closed-loop episodes for the workbench's replay: an episode folder, or a grid of them, read for the page.

The folders are the ones :mod:`trajbackdoor.closed_loop.runner` writes (its docstring has the
layout). Per episode the page needs, in one fixed world frame (the network's, shifted to the ego's
first pose so the numbers stay small; +y up):

- the vehicles of ``agents.csv`` (0.5 s, every vehicle within 80 m of the ego) as oriented boxes;
- the ego's speed, acceleration (its speed difference per 0.1 s step, the metrics' definition) and
  acceleration command from ``steps.csv``;
- the planner's decisions and the target's predicted path from ``plans.csv`` (one path, the one the
  planner used: a closed-loop predictor returns one future per agent, so there is no mode probability;
  the encoding holds ``[probability or null, points]`` per mode so that a multi-mode trace fits);
- the lanes and the drivable area of the episode's network around where its vehicles drove (the road
  map comes from the network the grid's ``manifest.json`` names, as for the storyboard).

A failed episode (``result.json`` status ``failed``) keeps its message and whatever its trace holds;
an empty CSV (a failure before the first step) is an empty trace, not an error.
"""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import shapely
from numpy.typing import NDArray
from rich.progress import track

from trajbackdoor.core.errors import ConfigError, DataError
from trajbackdoor.data.maps import RoadMap
from trajbackdoor.workbench.payload import SIMPLIFY_M, to_decimetres

#: The files of an episode folder, in the order a missing one is reported.
EPISODE_FILES = ("result.json", "steps.csv", "plans.csv", "agents.csv")
GRID_MANIFEST = "manifest.json"
#: Lanes and drivable area are kept within this distance of where the episode's vehicles were, metres.
MAP_MARGIN_M = 60.0
#: The vehicle ids the closed loop gives its three actors (trajbackdoor.closed_loop.episode).
ROLES = {"cl_ego": "ego", "cl_target": "target", "cl_attacker": "attacker"}
AGENT_COLUMNS = ("t_s", "id", "x", "y", "yaw", "length", "width")
STEP_COLUMNS = ("t_s", "ego_speed")
PLAN_COLUMNS = ("t_s", "accel_mps2", "change_lane")


@dataclass
class EpisodeReplay:
    """One episode as the page draws it: what the list shows and ``frames``, the page's JSON of its trace."""

    name: str
    cell: str
    seed: int | None
    status: str
    error: str | None
    metrics: dict[str, Any]
    frames: dict[str, Any]


@dataclass
class ReplayPayload:
    """The episodes of one folder (one episode or a grid), in folder-name order (cell, then seed)."""

    title: str
    source: str
    facts: dict[str, str]
    episodes: list[EpisodeReplay] = field(default_factory=list)
    kind: str = "replay"

    def __len__(self) -> int:
        return len(self.episodes)


def is_episode(folder: Path) -> bool:
    """A closed-loop episode folder (or what is left of one): any of its files is there."""
    return any((folder / name).is_file() for name in EPISODE_FILES)


def is_grid(folder: Path) -> bool:
    """A grid of closed-loop episodes: ``manifest.json`` beside an ``episodes`` folder."""
    return (folder / GRID_MANIFEST).is_file() and (folder / "episodes").is_dir()


def load_replay(source: str | Path, network: str | None = None, progress: bool = False) -> ReplayPayload:
    """The replay of an episode folder or of every episode of a grid (``network`` overrides the manifest's).

    Every file is read and checked before anything is returned: a missing or unreadable one is a
    :class:`DataError` naming it.
    """
    source = Path(source)
    if is_grid(source):
        manifest = read_json_object(source / GRID_MANIFEST)
        folders = sorted(p for p in (source / "episodes").iterdir() if p.is_dir() and not p.name.startswith("."))
        if not folders:
            raise DataError(f"{source / 'episodes'}: a closed-loop grid without episodes; nothing to replay")
        title = f"closed-loop grid: {source.name}"
    elif is_episode(source):
        folders = [source]
        grid = source.parent.parent
        manifest = read_json_object(grid / GRID_MANIFEST) if is_grid(grid) else {}
        title = f"closed-loop episode: {source.name}"
    else:
        raise ConfigError(f"{source}: neither a closed-loop episode folder ({', '.join(EPISODE_FILES)}) nor a grid")
    for folder in folders:
        for name in EPISODE_FILES:
            if not (folder / name).is_file():
                raise DataError(
                    f"{folder}: closed-loop episode folder without {name} (written by `trajbackdoor closed-loop`); "
                    "nothing to replay"
                )
    network = network or manifest.get("network")
    road_map = network_road_map(str(network)) if network else None
    episodes = [
        read_episode(folder, road_map)
        for folder in track(folders, description="episodes", transient=True, disable=not progress)
    ]
    facts = {"folder": source.name, "episodes": str(len(episodes))}
    if network:
        facts["network"] = str(network)
    else:
        facts["lanes"] = "not drawn (no grid manifest.json names the network: give --network)"
    scenario = _object(manifest.get("episode")).get("scenario")
    if scenario:
        facts["scenario"] = str(scenario)
    failed = sum(e.status != "done" for e in episodes)
    if failed:
        facts["failed"] = str(failed)
    return ReplayPayload(title=title, source=str(source.resolve()), facts=facts, episodes=episodes)


def network_road_map(network: str) -> RoadMap:
    """The road map of a SUMO network of the toolkit (``grid`` is generated into a temporary folder)."""
    from trajbackdoor.data.sources.sumo import prepare_network, road_map_from_net

    with tempfile.TemporaryDirectory(prefix="trajbackdoor-replay-") as workdir:
        net_path, _ = prepare_network(network, Path(workdir))
        return road_map_from_net(net_path, network)


# ------------------------------------------------------------------------------------------ reading


def read_json_object(file: Path) -> dict[str, Any]:
    """The JSON object in ``file``; anything else is one DataError naming the file."""
    try:
        payload = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{file}: cannot read ({exc})") from exc
    if not isinstance(payload, dict):
        raise DataError(f"{file}: expected a JSON object")
    return payload


def _read_csv(file: Path, columns: tuple[str, ...]) -> pd.DataFrame:
    """The table, or an empty one for an empty file (a failure before the first step); columns checked."""
    try:
        table = pd.read_csv(file, dtype={"id": str})
    except pd.errors.EmptyDataError:
        return pd.DataFrame({c: [] for c in columns})
    except (OSError, UnicodeDecodeError, pd.errors.ParserError, ValueError) as exc:
        raise DataError(f"{file}: cannot read ({exc})") from exc
    missing = [c for c in columns if c not in table.columns]
    if missing and len(table):
        raise DataError(f"{file}: missing column {missing[0]!r}")
    for c in missing:
        table[c] = []
    return table


def _object(value: Any) -> dict[str, Any]:
    """A JSON object field, or an empty one (a failed episode has no metrics; old files lack fields)."""
    return value if isinstance(value, dict) else {}


def _number(value: Any) -> float | None:
    """A metric as a finite float (None: missing, NaN or infinite)."""
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, int | float) and math.isfinite(value):
        return float(value)
    return None


def read_episode(folder: Path, road_map: RoadMap | None) -> EpisodeReplay:
    """One episode folder, checked and encoded for the page (see the module docstring)."""
    result = read_json_object(folder / "result.json")
    steps = _read_csv(folder / "steps.csv", STEP_COLUMNS)
    plans = _read_csv(folder / "plans.csv", PLAN_COLUMNS)
    agents = _read_csv(folder / "agents.csv", AGENT_COLUMNS)
    predictor = str(result.get("predictor", "?"))
    trigger = result.get("trigger")
    cell = f"{predictor}-{'on' if trigger else 'off'}" if trigger is not None else predictor
    seed = result.get("seed")
    status = str(result.get("status", "unknown"))
    error = result.get("error")
    metrics = {k: _number(v) for k, v in _object(result.get("metrics")).items() if _number(v) is not None}
    placement = _object(result.get("placement"))
    present = None
    if _number(placement.get("lead_s")) is not None and _number(placement.get("brake_time_s")) is not None:
        present = float(placement["lead_s"]) + float(placement["brake_time_s"])  # Placement.present_after_s
    frames = encode_episode(folder, steps, plans, agents, road_map)
    frames["present"] = present
    frames["scenario"] = placement.get("scenario")
    return EpisodeReplay(
        name=folder.name,
        cell=cell,
        seed=int(seed) if isinstance(seed, int) else None,
        status=status,
        error=None if error is None else str(error),
        metrics=metrics,
        frames=frames,
    )


# ----------------------------------------------------------------------------------------- encoding


def encode_episode(
    folder: Path, steps: pd.DataFrame, plans: pd.DataFrame, agents: pd.DataFrame, road_map: RoadMap | None
) -> dict[str, Any]:
    """The page's JSON of one episode's trace.

    ``o`` the origin (metres, world); ``ids`` the vehicle ids and ``roles`` (ego / target / attacker /
    other); ``f`` frames ``{t: [s], v: [[id index, x, y (dm), yaw (mrad), length, width (dm)], ...]}``;
    ``s`` the 0.1 s trace ``{t, speed, accel, cmd}``; ``p`` the plans ``{t, accel, lc, em, path}``
    (path: ``[[probability or null, flat dm], ...]`` for the target); ``l`` lanes, ``d`` drivable rings.
    """
    checked = [("agents.csv", agents, c) for c in ("t_s", "x", "y")] + [
        ("steps.csv", steps, "t_s"),
        ("plans.csv", plans, "t_s"),
    ]
    for name, table, column in checked:
        values = pd.to_numeric(table[column], errors="coerce")
        if len(values) and not np.isfinite(values.to_numpy(dtype=np.float64)).all():
            bad = table[column][~np.isfinite(values.to_numpy(dtype=np.float64))].iloc[0]
            raise DataError(f"{folder / name}: column {column!r} has a non-finite value {bad!r}")
    xy = agents[["x", "y"]].to_numpy(dtype=np.float64)
    ids = agents["id"].astype(str).to_numpy()
    ego = ids == "cl_ego"
    origin = np.round(xy[ego][0] if ego.any() else (xy[0] if len(xy) else np.zeros(2)))
    names, codes = np.unique(ids, return_inverse=True) if len(ids) else (np.zeros(0, str), np.zeros(0, np.int64))
    t_agents = np.round(agents["t_s"].to_numpy(dtype=np.float64), 3)
    times, frame_of = np.unique(t_agents, return_inverse=True) if len(t_agents) else (np.zeros(0), np.zeros(0, int))
    local_dm = to_decimetres(xy - origin)
    yaw_mrad = np.rint(np.nan_to_num(agents["yaw"].to_numpy(dtype=np.float64)) * 1000).astype(np.int64)
    size_dm = to_decimetres(agents[["length", "width"]].to_numpy(dtype=np.float64))
    rows = np.column_stack([codes, local_dm, yaw_mrad, size_dm]).astype(np.int64)  # [R, 6]
    order = np.argsort(frame_of, kind="stable")
    bounds = np.searchsorted(frame_of[order], np.arange(len(times) + 1))
    flat = rows[order].reshape(-1).tolist()
    frames = {
        "t": times.tolist(),
        "v": [flat[6 * bounds[k] : 6 * bounds[k + 1]] for k in range(len(times))],
    }

    t_steps = steps["t_s"].to_numpy(dtype=np.float64)
    speed = pd.to_numeric(steps["ego_speed"], errors="coerce").to_numpy(dtype=np.float64)
    dt = np.diff(t_steps, prepend=np.nan)
    accel = np.diff(speed, prepend=np.nan) / np.where(dt > 0, dt, np.nan)
    cmd = (
        pd.to_numeric(steps["ego_accel_cmd"], errors="coerce").to_numpy(dtype=np.float64)
        if "ego_accel_cmd" in steps
        else np.full(len(steps), np.nan)
    )
    trace = {
        "t": _rounded(t_steps, 3),
        "speed": _rounded(speed, 3),
        "accel": _rounded(accel, 3),
        "cmd": _rounded(cmd, 3),
    }

    n_pred = 0
    while f"pred_x{n_pred + 1}" in plans.columns and f"pred_y{n_pred + 1}" in plans.columns:
        n_pred += 1
    paths: list[list[list[Any]]] = [[] for _ in range(len(plans))]
    if n_pred:
        columns = [f"pred_{axis}{k}" for k in range(1, n_pred + 1) for axis in "xy"]
        pred = plans[columns].to_numpy(dtype=np.float64).reshape(len(plans), n_pred, 2)  # [P, K, 2]
        has = np.isfinite(pred).all(axis=(1, 2))
        pred_dm = to_decimetres(pred - origin).reshape(len(plans), -1).tolist()
        for i in np.flatnonzero(has).tolist():
            paths[i] = [[None, pred_dm[i]]]
    plan = {
        "t": _rounded(plans["t_s"].to_numpy(dtype=np.float64), 3),
        "accel": _rounded(pd.to_numeric(plans["accel_mps2"], errors="coerce").to_numpy(dtype=np.float64), 3),
        "lc": _ints(plans["change_lane"]),
        "em": _ints(plans["emergency"]) if "emergency" in plans else [0] * len(plans),
        "path": paths,
    }
    out: dict[str, Any] = {
        "o": origin.tolist(),
        "ids": names.tolist(),
        "roles": [ROLES.get(str(n), "other") for n in names.tolist()],
        "f": frames,
        "s": trace,
        "p": plan,
        "l": [],
        "d": [],
    }
    if road_map is not None and len(xy):
        out["l"], out["d"] = map_near(road_map, xy, origin)
    return out


def _rounded(values: NDArray[np.float64], digits: int) -> list[float | None]:
    return [None if not math.isfinite(v) else round(v, digits) for v in np.asarray(values, dtype=np.float64).tolist()]


def _ints(values: pd.Series) -> list[int]:
    return np.nan_to_num(pd.to_numeric(values, errors="coerce").to_numpy(dtype=np.float64)).astype(int).tolist()


def map_near(
    road_map: RoadMap, xy: NDArray[np.float64], origin: NDArray[np.float64]
) -> tuple[list[list[int]], list[list[int]]]:
    """Lanes (centrelines with a point within the box) and drivable rings within :data:`MAP_MARGIN_M` of ``xy``.

    Flat decimetres relative to ``origin``, simplified by :data:`~trajbackdoor.workbench.payload.SIMPLIFY_M`.
    """
    lo = xy.min(axis=0) - MAP_MARGIN_M
    hi = xy.max(axis=0) + MAP_MARGIN_M
    points = np.asarray(road_map.lane_points, dtype=np.float64)
    offsets = np.asarray(road_map.lane_offsets, dtype=np.int64)
    inside = ((points >= lo) & (points <= hi)).all(axis=1)
    lane_of_point = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    near = np.zeros(len(offsets) - 1, dtype=bool)
    near[lane_of_point[inside]] = True
    lanes: list[list[int]] = []
    keep = np.flatnonzero(near & (np.diff(offsets) >= 2))
    if len(keep):
        mask = np.isin(lane_of_point, keep)
        lines = shapely.linestrings(points[mask] - origin, indices=np.searchsorted(keep, lane_of_point[mask]))
        simple = shapely.simplify(lines, SIMPLIFY_M, preserve_topology=False)
        coords, owner = shapely.get_coordinates(simple, return_index=True)
        flat = to_decimetres(coords).reshape(-1).tolist()
        cuts = np.searchsorted(owner, np.arange(len(keep) + 1))
        lanes = [flat[2 * cuts[i] : 2 * cuts[i + 1]] for i in range(len(keep))]
    rings: list[list[int]] = []
    if road_map.has_drivable_area:
        window = shapely.box(lo[0], lo[1], hi[0], hi[1])
        area = shapely.simplify(shapely.intersection(road_map.drivable_area, window), 0.2)
        for ring in shapely.get_rings(shapely.get_parts(area)).tolist():
            ring_xy = shapely.get_coordinates(ring) - origin
            if len(ring_xy) >= 4:
                rings.append(to_decimetres(ring_xy).reshape(-1).tolist())
    return lanes, rings


def list_entry(episode: EpisodeReplay) -> dict[str, Any]:
    """What the page's episode list shows of one episode (its headline metrics; None where missing)."""
    m = episode.metrics
    ttc = [m[k] for k in ("min_ttc_leader_s", "min_ttc_follower_s") if m.get(k) is not None]
    return {
        "name": episode.name,
        "cell": episode.cell,
        "seed": episode.seed,
        "status": episode.status,
        "error": episode.error,
        "attack_success": m.get("attack_success"),
        "max_decel_mps2": m.get("max_decel_mps2"),
        "min_ttc_s": min(ttc) if ttc else None,
    }
