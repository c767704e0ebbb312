"""Datasets for the attack tests (test_triggers/responses/plausibility/poison), built once per session.

``functools.cache`` shares them between the test modules of one pytest process; they live in a
temporary directory removed at exit. Real inputs: the tiny SUMO preset and the 43 real nuScenes
samples (imported as a training split); plus a hand-built straight road for the bad-input cases
(maps without lanes or without drivable area).
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path

import numpy as np
import shapely

from trajbackdoor.data.builder import SceneTracks, build_samples
from trajbackdoor.data.dataset import AGENT_TYPES, DatasetWriter, SampleConfig
from trajbackdoor.data.maps import RoadMap

_ROOT = Path(tempfile.mkdtemp(prefix="trajbackdoor-attack-tests-"))
atexit.register(shutil.rmtree, _ROOT, True)


def scratch(name: str) -> Path:
    """A fresh path (not created) under the session's temporary directory."""
    path = Path(tempfile.mkdtemp(dir=_ROOT)) / name
    return path


@functools.cache
def tiny_sumo() -> Path:
    from trajbackdoor.data.sources.sumo import simulate_dataset, split_minutes

    return simulate_dataset(_ROOT / "sumo-tiny", network="grid", minutes=split_minutes("grid", preset="tiny"), seed=0)


@functools.cache
def nuscenes(src: Path) -> Path:
    from trajbackdoor.data.sources.scenarionet import import_scenarionet

    return import_scenarionet(src, _ROOT / "nuscenes", split="train").path


def straight_road(lanes: bool = True, drivable: bool = True) -> Path:
    """A hand-built straight road dataset (see :func:`_straight_road`), cached per variant."""
    return _straight_road(bool(lanes), bool(drivable))


@functools.cache
def _straight_road(lanes: bool, drivable: bool) -> Path:
    """Two same-direction lanes along +x (y = 0 and 3.5 m), 400 m; cars at constant speeds."""
    config = SampleConfig()
    centre = [np.array([[0.0, 0.0], [400.0, 0.0]]), np.array([[0.0, 3.5], [400.0, 3.5]])]
    area = shapely.box(-10.0, -1.75, 410.0, 5.25)
    road_map = RoadMap.from_lanes(
        f"straight-{lanes}-{drivable}",
        centre if lanes else [],
        ["a", "b"] if lanes else [],
        [[], []] if lanes else [],
        area if drivable else [],
    )
    n_frames = 80
    t = np.arange(n_frames) * config.dt_s
    start = np.array([60.0, 20.0, 100.0, 0.0])
    speed = np.array([10.0, 9.0, 11.0, 10.0])
    lane_y = np.array([0.0, 0.0, 3.5, 3.5])
    x = start[:, None] + speed[:, None] * t[None, :]
    xy = np.stack([x, np.broadcast_to(lane_y[:, None], x.shape)], axis=-1)
    scene = SceneTracks(
        scene_id=f"straight-{lanes}-{drivable}",
        map_id=road_map.map_id,
        agent_ids=np.array(["a", "b", "c", "d"]),
        xy=xy,
        yaw_rad=np.zeros(x.shape),
        valid=np.ones(x.shape, dtype=bool),
        agent_type=np.full(4, AGENT_TYPES["vehicle"], dtype=np.int8),
        size_m=np.tile(np.array([4.5, 1.8], dtype=np.float32), (4, 1)),
        frame_time_s=t,
    )
    path = _ROOT / f"straight-{lanes}-{drivable}"
    with DatasetWriter(path, config, {"kind": "hand-built straight road"}) as writer:
        writer.add_map(road_map)
        present = np.arange(4, n_frames - 12, 4)
        for split, agent in (("train", 0), ("train", 2), ("test", 1)):
            arrays, meta = build_samples(scene, road_map, np.full(len(present), agent), present, config, split)
            meta["sample_id"] = meta["sample_id"] + f"/{split}"
            writer.add(arrays, meta)
        writer.close()
    return path
