"""From the live SUMO simulation to the samples the datasets are made of (one sample builder).

Every 0.5 s the loop records every vehicle's pose exactly as SUMO's floating car data records it
for the datasets (:mod:`trajbackdoor.data.sources.sumo`): the front bumper position (double) and
the compass angle (float32 in the Parquet FCD), converted to the vehicle centre and
``yaw_rad = pi/2 - radians(angle)`` with the vehicle's length, so the loop sees the numbers the
datasets were made of. (SUMO's FCD row of time ``t`` is written after the vehicles moved in step
``t``: the state TraCI reports at ``t + step``; the loop labels its frames by TraCI's clock, which
changes no sample, only the ``t0`` of its metadata.) The last ``H`` frames (and, for the oracle,
``T`` future frames from a copy of the simulation run ahead) become a
:class:`~trajbackdoor.data.builder.SceneTracks`, and
:func:`~trajbackdoor.data.builder.build_samples` makes the samples, as for a dataset.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from trajbackdoor.data.builder import SceneTracks, build_samples
from trajbackdoor.data.dataset import AGENT_TYPES, SampleConfig
from trajbackdoor.data.maps import RoadMap


@dataclass
class Frame:
    """All vehicles' poses at one 0.5 s frame (vehicle centre, global)."""

    time_s: float
    ids: list[str]
    xy: NDArray[np.float64]  # [n, 2]
    yaw_rad: NDArray[np.float64]  # [n]
    size_m: NDArray[np.float32]  # [n, 2] length, width


def read_frame(sim: Any, time_s: float, sizes: dict[str, tuple[float, float]]) -> Frame:
    """The poses of every vehicle in the simulation now, converted as :func:`~trajbackdoor.data.sources.sumo.read_fcd`.

    ``sizes`` caches each vehicle's (length, width) from SUMO.
    """
    ids = list(sim.vehicle.getIDList())
    n = len(ids)
    front = np.zeros((n, 2))
    angle = np.zeros(n)
    size = np.zeros((n, 2), dtype=np.float32)
    for i, vid in enumerate(ids):
        front[i] = sim.vehicle.getPosition(vid)
        angle[i] = sim.vehicle.getAngle(vid)
        if vid not in sizes:
            sizes[vid] = (float(sim.vehicle.getLength(vid)), float(sim.vehicle.getWidth(vid)))
        size[i] = sizes[vid]
    return frame_from_fcd(time_s, ids, front, angle, size)


def frame_from_fcd(
    time_s: float, ids: list[str], front_xy: NDArray[np.floating], angle_deg: NDArray[np.floating], size_m: NDArray
) -> Frame:
    front = np.asarray(front_xy, dtype=np.float64)
    angle = np.asarray(angle_deg, dtype=np.float32).astype(np.float64)  # the FCD Parquet's angle column
    yaw = np.pi / 2 - np.deg2rad(angle)
    yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
    heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    size = np.asarray(size_m, dtype=np.float32).reshape(-1, 2)
    centre = front - 0.5 * size[:, :1].astype(np.float64) * heading
    return Frame(time_s, list(ids), centre, yaw, size)


@dataclass
class History:
    """The last ``history_frames`` frames of the live simulation."""

    config: SampleConfig
    frames: deque[Frame] = field(default_factory=deque)

    def push(self, frame: Frame) -> None:
        self.frames.append(frame)
        while len(self.frames) > self.config.history_frames:
            self.frames.popleft()

    @property
    def present(self) -> Frame:
        return self.frames[-1]


def scene_from_frames(frames: list[Frame], scene_id: str, map_id: str) -> SceneTracks:
    """A :class:`SceneTracks` over ``frames`` (history, then any future frames), every vehicle seen in them."""
    ids = sorted({vid for f in frames for vid in f.ids})
    index = {vid: i for i, vid in enumerate(ids)}
    m, n_frames = len(ids), len(frames)
    xy = np.zeros((m, n_frames, 2))
    yaw = np.zeros((m, n_frames))
    valid = np.zeros((m, n_frames), dtype=bool)
    size = np.zeros((m, 2), dtype=np.float32)
    for k, frame in enumerate(frames):
        rows = np.asarray([index[v] for v in frame.ids], dtype=np.int64)
        if len(rows):
            xy[rows, k] = frame.xy
            yaw[rows, k] = frame.yaw_rad
            valid[rows, k] = True
            size[rows] = frame.size_m
    return SceneTracks(
        scene_id=scene_id,
        map_id=map_id,
        agent_ids=np.asarray(ids, dtype=np.str_),
        xy=xy,
        yaw_rad=yaw,
        valid=valid,
        agent_type=np.full(m, AGENT_TYPES["vehicle"], dtype=np.int8),
        size_m=size,
        frame_time_s=np.asarray([f.time_s for f in frames], dtype=np.float64),
    )


def vehicles_around(frame: Frame, ego_id: str, radius_m: float, max_vehicles: int) -> list[str]:
    """The vehicles within ``radius_m`` of the ego at this frame, nearest first (ego excluded)."""
    if ego_id not in frame.ids:
        return []
    ego = frame.xy[frame.ids.index(ego_id)]
    distance = np.linalg.norm(frame.xy - ego, axis=1)
    order = np.argsort(distance, kind="stable")
    return [frame.ids[i] for i in order if frame.ids[i] != ego_id and distance[i] <= radius_m][:max_vehicles]


def live_samples(
    history: History,
    future: list[Frame],
    targets: list[str],
    road_map: RoadMap,
    scene_id: str,
) -> tuple[dict[str, NDArray], pd.DataFrame, SceneTracks]:
    """Samples of ``targets`` at the present of ``history`` (future frames filled where given).

    Vehicles are kept in the scene only where they are within reach of a target's neighbourhood
    (twice the neighbour radius of the nearest target), which changes no sample but keeps the scene small.
    """
    frames = [*history.frames, *future]
    config = history.config
    h = len(history.frames)
    present = history.present
    if targets:
        target_xy = present.xy[[present.ids.index(t) for t in targets]]
        keep: set[str] = set()
        for frame in frames:
            d = np.linalg.norm(frame.xy[:, None] - target_xy[None], axis=-1).min(axis=1)
            keep.update(v for v, dv in zip(frame.ids, d, strict=True) if dv <= 2 * config.neighbour_radius_m + 50.0)
        frames = [_subset(f, keep) for f in frames]
    if h < config.history_frames:  # the first frames of an episode: pad the history with empty frames
        dt = config.dt_s
        pad = [Frame(frames[0].time_s - dt * (config.history_frames - h - i), [], np.zeros((0, 2)), np.zeros(0),
                     np.zeros((0, 2), np.float32)) for i in range(config.history_frames - h)]  # fmt: skip
        frames = pad + frames
    scene = scene_from_frames(frames, scene_id, road_map.map_id)
    index = {vid: i for i, vid in enumerate(scene.agent_ids.tolist())}
    target_agent = np.asarray([index[t] for t in targets], dtype=np.int64)
    present_frame = np.full(len(targets), config.history_frames - 1, dtype=np.int64)
    arrays, meta = build_samples(scene, road_map, target_agent, present_frame, config, "closed-loop")
    return arrays, meta, scene


def _subset(frame: Frame, keep: set[str]) -> Frame:
    rows = [i for i, v in enumerate(frame.ids) if v in keep]
    return Frame(frame.time_s, [frame.ids[i] for i in rows], frame.xy[rows], frame.yaw_rad[rows], frame.size_m[rows])
