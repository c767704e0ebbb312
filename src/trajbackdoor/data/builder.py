"""From scene tracks in global coordinates to target-centric samples: the one path every source takes.

A source (SUMO, ScenarioNet, nuScenes, Argoverse 2) produces a :class:`SceneTracks` resampled to the
dataset's time step, the scene's :class:`~trajbackdoor.data.maps.RoadMap`, and the (target, present
frame) pairs to build. :func:`build_samples` does the rest, vectorised over the pairs:

- history = the ``H`` frames ending at the present, future = the ``T`` frames after it, each agent
  aligned on the scene's frame times (no left-aligned arrays);
- neighbours = agents observed in the history, nearest to the target at the present (at their last
  observed history position) first, within ``neighbour_radius_m``; the future is never looked at;
- lanes = the map's lane segments nearest the target, points in driving order;
- frame: origin = target centre at the present, +x = its heading, +y = left.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from trajbackdoor.core.errors import DataError
from trajbackdoor.core.geometry import global_to_local, wrap_angle
from trajbackdoor.data.dataset import AGENT_PADDING, SampleConfig, empty_arrays
from trajbackdoor.data.maps import RoadMap


@dataclass
class SceneTracks:
    """All agents of one scene on a common frame clock (``dt_s`` apart), global coordinates."""

    scene_id: str
    map_id: str
    agent_ids: NDArray[np.str_]  # [M]
    xy: NDArray[np.float64]  # [M, F, 2] metres, vehicle centre
    yaw_rad: NDArray[np.float64]  # [M, F] counter-clockwise from global +x
    valid: NDArray[np.bool_]  # [M, F]
    agent_type: NDArray[np.int8]  # [M], see AGENT_TYPES
    size_m: NDArray[np.float32]  # [M, 2] length, width
    frame_time_s: NDArray[np.float64]  # [F]

    def check(self) -> None:
        """Refuse NaN positions on valid frames and inconsistent shapes, naming the field."""
        m, f = self.valid.shape
        shapes = {
            "xy": (self.xy.shape, (m, f, 2)),
            "yaw_rad": (self.yaw_rad.shape, (m, f)),
            "agent_type": (self.agent_type.shape, (m,)),
            "size_m": (self.size_m.shape, (m, 2)),
            "agent_ids": (self.agent_ids.shape, (m,)),
            "frame_time_s": (self.frame_time_s.shape, (f,)),
        }
        for name, (got, expected) in shapes.items():
            if got != expected:
                raise DataError(f"scene {self.scene_id!r}: field {name!r} has shape {got}, expected {expected}")
        bad = self.valid & ~np.isfinite(self.xy).all(axis=-1)
        if bad.any():
            agent, frame = np.argwhere(bad)[0]
            raise DataError(
                f"scene {self.scene_id!r}: field 'xy' is NaN for agent {self.agent_ids[agent]!r} "
                f"at frame {frame} though marked valid"
            )


def build_samples(
    scene: SceneTracks,
    road_map: RoadMap,
    target_agent: NDArray[np.integer],
    present_frame: NDArray[np.integer],
    config: SampleConfig,
    split: str,
) -> tuple[dict[str, NDArray], pd.DataFrame]:
    """Build one sample per (target agent, present frame) pair; returns arrays and metadata.

    The target must be observed at the present; its heading there defines the frame.
    """
    target_agent = np.asarray(target_agent, dtype=np.int64)
    present_frame = np.asarray(present_frame, dtype=np.int64)
    n = len(target_agent)
    h, t, a = config.history_frames, config.future_frames, config.max_agents
    n_frames = scene.valid.shape[1]
    arrays = empty_arrays(config, n)
    if n == 0:
        return arrays, _meta(scene, target_agent, present_frame, np.zeros((n, 2)), np.zeros(n), split)
    if not scene.valid[target_agent, present_frame].all():
        raise DataError(f"scene {scene.scene_id!r}: a requested target is not observed at its present frame")

    # frame indices [n, h + t]; out-of-range frames are invalid
    offsets = np.arange(-(h - 1), t + 1)
    frames = present_frame[:, None] + offsets[None, :]
    in_range = (frames >= 0) & (frames < n_frames)
    frames_safe = np.clip(frames, 0, n_frames - 1)
    xy_all = scene.xy[:, frames_safe]  # [m, n, h+t, 2]
    yaw_all = scene.yaw_rad[:, frames_safe]
    valid_all = scene.valid[:, frames_safe] & in_range[None]

    origin_xy = scene.xy[target_agent, present_frame]  # [n, 2]
    origin_yaw = scene.yaw_rad[target_agent, present_frame]  # [n]

    # neighbours from the history only: distance at each agent's last observed history frame
    hist_valid_all = valid_all[:, :, :h]  # [m, n, h]
    last_hist = h - 1 - np.argmax(hist_valid_all[:, :, ::-1], axis=-1)  # [m, n]
    seen = hist_valid_all.any(axis=-1)
    last_xy = np.take_along_axis(xy_all[:, :, :h], last_hist[..., None, None], axis=2)[:, :, 0]  # [m, n, 2]
    distance = np.linalg.norm(last_xy - origin_xy[None], axis=-1)  # [m, n]
    distance = np.where(seen & (distance <= config.neighbour_radius_m), distance, np.inf)
    distance[target_agent, np.arange(n)] = -1.0  # the target first
    order = np.argsort(distance, axis=0, kind="stable")[:a]  # [min(a, m), n]
    chosen = np.take_along_axis(distance, order, axis=0)
    slot_used = np.isfinite(chosen)  # [k, n]
    k = order.shape[0]

    sample_idx = np.arange(n)[None, :].repeat(k, axis=0)  # [k, n]
    xy_sel = xy_all[order, sample_idx]  # [k, n, h+t, 2]
    yaw_sel = yaw_all[order, sample_idx]
    valid_sel = valid_all[order, sample_idx] & slot_used[..., None]
    local_xy = global_to_local(xy_sel, origin_xy[None, :, None, :], origin_yaw[None, :, None]).astype(np.float32)
    local_yaw = wrap_angle(yaw_sel - origin_yaw[None, :, None]).astype(np.float32)
    local_xy = np.where(valid_sel[..., None], local_xy, 0.0)
    local_yaw = np.where(valid_sel, local_yaw, 0.0)

    to_sample_major = (1, 0, 2, 3)
    arrays["hist_xy"][:, :k] = local_xy[:, :, :h].transpose(to_sample_major)
    arrays["fut_xy"][:, :k] = local_xy[:, :, h:].transpose(to_sample_major)
    arrays["hist_valid"][:, :k] = valid_sel[:, :, :h].transpose(1, 0, 2)
    arrays["fut_valid"][:, :k] = valid_sel[:, :, h:].transpose(1, 0, 2)
    arrays["hist_yaw"][:, :k] = local_yaw[:, :, :h].transpose(1, 0, 2)
    arrays["fut_yaw"][:, :k] = local_yaw[:, :, h:].transpose(1, 0, 2)
    arrays["agent_type"][:, :k] = np.where(slot_used, scene.agent_type[order], AGENT_PADDING).T
    arrays["agent_size"][:, :k] = np.where(slot_used[..., None], scene.size_m[order], 0.0).transpose(1, 0, 2)

    lane_xy, lane_valid = lanes_near(road_map, origin_xy, origin_yaw, config)
    arrays["lane_xy"][:] = lane_xy
    arrays["lane_valid"][:] = lane_valid
    meta = _meta(scene, target_agent, present_frame, origin_xy, origin_yaw, split)
    return arrays, meta


def lanes_near(
    road_map: RoadMap, origin_xy: NDArray[np.floating], origin_yaw: NDArray[np.floating], config: SampleConfig
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """The ``max_lanes`` lane segments nearest each origin, in each origin's frame."""
    n = len(origin_xy)
    lane_xy = np.zeros((n, config.max_lanes, config.lane_points, 2), dtype=np.float32)
    lane_valid = np.zeros((n, config.max_lanes, config.lane_points), dtype=bool)
    if road_map.n_lanes == 0 or n == 0:
        return lane_xy, lane_valid
    segments = road_map.segments(config.lane_points, config.lane_spacing_m)
    nearest = road_map.nearest_segments(origin_xy, config.max_lanes, config.lane_points, config.lane_spacing_m)
    has = nearest >= 0
    safe = np.where(has, nearest, 0)
    seg_xy = segments.xy[safe]  # [n, L, P, 2]
    seg_valid = segments.valid[safe] & has[..., None]
    local = global_to_local(seg_xy, np.asarray(origin_xy)[:, None, None, :], np.asarray(origin_yaw)[:, None, None])
    lane_xy[:] = np.where(seg_valid[..., None], local, 0.0)
    lane_valid[:] = seg_valid
    return lane_xy, lane_valid


def _meta(
    scene: SceneTracks,
    target_agent: NDArray[np.integer],
    present_frame: NDArray[np.integer],
    origin_xy: NDArray[np.floating],
    origin_yaw: NDArray[np.floating],
    split: str,
) -> pd.DataFrame:
    target_ids = scene.agent_ids[target_agent].astype(str)
    t0 = scene.frame_time_s[present_frame]
    return pd.DataFrame(
        {
            "sample_id": [f"{scene.scene_id}/{tid}/{t:.1f}" for tid, t in zip(target_ids, t0, strict=True)],
            "scene_id": scene.scene_id,
            "target_id": target_ids,
            "map_id": scene.map_id,
            "t0": t0.astype(np.float64),
            "origin_x": np.asarray(origin_xy, dtype=np.float64)[:, 0] if len(origin_xy) else np.zeros(0),
            "origin_y": np.asarray(origin_xy, dtype=np.float64)[:, 1] if len(origin_xy) else np.zeros(0),
            "origin_yaw": np.asarray(origin_yaw, dtype=np.float64),
            "split": split,
        }
    )
