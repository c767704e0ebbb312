"""The prediction-aware planner: IDM toward the worst predicted gap, and gap acceptance on predictions.

Every 0.5 s the planner gets the ego's state, the predicted futures of the vehicles around it
(present + ``T`` frames, global coordinates) and the state of the next traffic light, and returns
an acceleration and whether to start a lane change. It trusts the predictions completely: a
vehicle it does not predict does not exist for it (SUMO's own safety checks are off for the ego).

**Longitudinal.** The ego's path is its lane ahead (the road map's lane graph from the ego's pose,
straightest continuation at junctions), 50 m behind to 120 m ahead. Every predicted position
(vehicle ``j``, frame ``k = 0..T``) is projected onto the path: station ``s`` and lateral offset
``d``. A position is *in the path* when the two bodies overlap laterally with a margin,
``|d| < (w_ego + w_j) / 2 + lateral_margin_m``, and it lies ahead of the ego's centre (a vehicle
in the path behind the ego at the present is its follower and never a leader). Each such position
is a *virtual leader* standing there now with the vehicle's predicted speed along the path at that
frame: the Intelligent Driver Model (Treiber et al. 2000) gives an acceleration per
virtual leader (bumper gap ``s - (L_ego + L_j) / 2``), and the planner takes the smallest: IDM
toward the worst predicted gap over the horizon. A red light (or an amber one the ego can stop
for at the comfort deceleration) is a standing virtual leader at its stop line. Limits: the
acceleration lies in ``[-comfort_decel_mps2, max_accel_mps2]``; where stopping short of the worst
virtual leader needs more than the comfort deceleration (kinematic ``dv^2 / 2 gap``), the planner
brakes with that, up to ``emergency_decel_mps2`` (3 and 8 m/s^2 by default).

**Lateral.** The ego changes to its desired lane only when its plan there (keeping its speed)
keeps at least ``follower_gap_m`` (bumper to bumper) ahead of, and ``leader_gap_m`` behind, every
vehicle predicted in that lane (``|d| < lane_corridor_m`` from the lane's centre) at every frame
of the horizon, the present included. A lane change, once started, is finished (SUMO moves the ego
over ``--lanechange.duration``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from trajbackdoor.data.maps import RoadMap


@dataclass(frozen=True)
class PlannerConfig:
    max_accel_mps2: float = 1.5
    comfort_decel_mps2: float = 3.0
    emergency_decel_mps2: float = 8.0
    idm_time_headway_s: float = 1.2
    idm_min_gap_m: float = 2.0
    idm_comfort_decel_mps2: float = 2.0
    idm_delta: float = 4.0
    lateral_margin_m: float = 0.3
    lane_corridor_m: float = 1.6
    lane_width_m: float = 3.2
    follower_gap_m: float = 8.0
    leader_gap_m: float = 5.0
    path_behind_m: float = 50.0
    path_ahead_m: float = 120.0
    path_spacing_m: float = 2.0


@dataclass
class EgoState:
    xy: NDArray[np.float64]  # [2] centre, global
    yaw_rad: float
    speed_mps: float
    desired_speed_mps: float
    length_m: float
    width_m: float


@dataclass
class PredictedAgents:
    """Predictions of the vehicles around the ego in global coordinates: ``xy [N, T + 1, 2]`` (present first)."""

    ids: list[str]
    xy: NDArray[np.float64]
    length_m: NDArray[np.float64]
    width_m: NDArray[np.float64]
    dt_s: float


@dataclass
class Plan:
    accel_mps2: float
    change_lane: bool
    #: smallest bumper gap to a virtual leader, and whose (None where the road is free)
    worst_gap_m: float
    worst_agent: str | None
    emergency: bool
    lane_change_blocked_by: str | None = None


def lane_path(
    road_map: RoadMap, xy: NDArray[np.floating], yaw_rad: float, config: PlannerConfig
) -> NDArray[np.float64]:
    """``[S, 2]`` centreline of the lane at the pose, from ``path_behind_m`` behind to ``path_ahead_m`` ahead.

    Where the pose matches no lane, or the lane graph ends, the path continues straight.
    """
    stations = np.arange(-config.path_behind_m, config.path_ahead_m + 1e-9, config.path_spacing_m)
    walked = road_map.walk(np.asarray(xy, dtype=np.float64)[None], np.asarray([yaw_rad]), stations[None])
    straight = np.asarray(xy)[None] + stations[:, None] * np.array([np.cos(yaw_rad), np.sin(yaw_rad)])[None]
    reached = walked.reached[0]
    path = np.where(reached[:, None], walked.xy[0], straight)
    if not reached.all():  # do not mix: a partly walked path would jump
        path = straight
    return np.asarray(path, dtype=np.float64)


def project(path: NDArray[np.float64], points: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Station along ``path`` and signed lateral offset (left +) of ``points [..., 2]`` (nearest segment)."""
    pts = np.asarray(points, dtype=np.float64)
    flat = pts.reshape(-1, 2)
    a, b = path[:-1], path[1:]
    seg = b - a
    seg_len = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    rel = flat[:, None, :] - a[None]
    t = np.clip((rel * seg[None]).sum(-1) / seg_len[None] ** 2, 0.0, 1.0)
    foot = a[None] + t[..., None] * seg[None]
    dist = np.linalg.norm(flat[:, None] - foot, axis=-1)
    best = np.argmin(dist, axis=1)
    rows = np.arange(len(flat))
    station = cum[best] + t[rows, best] * seg_len[best]
    cross = seg[best, 0] * rel[rows, best, 1] - seg[best, 1] * rel[rows, best, 0]
    lateral = np.sign(cross) * dist[rows, best]
    return station.reshape(pts.shape[:-1]), lateral.reshape(pts.shape[:-1])


def idm_accel(
    config: PlannerConfig, speed: float, desired: float, gap_m: NDArray[np.float64], leader_speed: NDArray[np.float64]
) -> NDArray[np.float64]:
    free = 1.0 - (speed / max(desired, 0.1)) ** config.idm_delta
    dv = speed - leader_speed
    s_star = config.idm_min_gap_m + np.maximum(
        0.0,
        speed * config.idm_time_headway_s
        + speed * dv / (2.0 * np.sqrt(config.max_accel_mps2 * config.idm_comfort_decel_mps2)),
    )
    return np.asarray(config.max_accel_mps2 * (free - (s_star / np.maximum(gap_m, 0.1)) ** 2), dtype=np.float64)


def plan(
    ego: EgoState,
    agents: PredictedAgents,
    road_map: RoadMap,
    config: PlannerConfig,
    stop_distance_m: float | None = None,
    want_lane_change: bool = False,
) -> Plan:
    """One planning step (see the module doc)."""
    path = lane_path(road_map, ego.xy, ego.yaw_rad, config)
    ego_s, _ = project(path, ego.xy)
    v = max(ego.speed_mps, 0.0)
    gaps: list[NDArray[np.float64]] = [np.asarray([np.inf])]
    speeds: list[NDArray[np.float64]] = [np.asarray([v])]
    owners: list[NDArray[np.int64]] = [np.asarray([-1])]
    n = len(agents.ids)
    if n:
        s, d = project(path, agents.xy)  # [N, T+1]
        along = np.gradient(s, agents.dt_s, axis=1) if s.shape[1] > 1 else np.zeros_like(s)
        rel = s - ego_s
        half = (ego.width_m + agents.width_m[:, None]) / 2.0 + config.lateral_margin_m
        overlap = np.abs(d) < half
        # a vehicle in the path behind the ego is its follower: braking for it would not help
        follower = overlap[:, :1] & (rel[:, :1] < 0)
        in_path = overlap & (rel > 0) & ~follower
        gap = rel - (ego.length_m + agents.length_m[:, None]) / 2.0
        gaps.append(gap[in_path])
        speeds.append(np.maximum(along[in_path], 0.0))
        owners.append(np.nonzero(in_path)[0])
    if stop_distance_m is not None:
        gaps.append(np.asarray([max(stop_distance_m - 1.0, 0.0)]))
        speeds.append(np.asarray([0.0]))
        owners.append(np.asarray([-2]))
    gap_all = np.concatenate(gaps)
    speed_all = np.concatenate(speeds)
    owner_all = np.concatenate(owners)
    accel = idm_accel(config, v, ego.desired_speed_mps, gap_all, speed_all)
    worst = int(np.argmin(accel))
    a = float(accel[worst])
    closing = np.maximum(v - speed_all, 0.0)
    needed = closing**2 / (2.0 * np.maximum(gap_all - 0.5, 0.1))
    needed_max = float(needed.max(initial=0.0))
    emergency = needed_max > config.comfort_decel_mps2
    if emergency:
        a = max(min(a, -needed_max), -config.emergency_decel_mps2)
    else:
        a = max(a, -config.comfort_decel_mps2)
    a = min(a, config.max_accel_mps2)
    finite = np.isfinite(gap_all)
    worst_gap = float(gap_all[finite].min()) if finite.any() else float("inf")
    owner = int(owner_all[worst])
    worst_agent = agents.ids[owner] if owner >= 0 else ("traffic light" if owner == -2 else None)
    change, blocked = False, None
    if want_lane_change:
        change, blocked = lane_change_ok(ego, agents, road_map, config)
    return Plan(a, change, worst_gap, worst_agent, bool(emergency), blocked)


def lane_change_ok(
    ego: EgoState, agents: PredictedAgents, road_map: RoadMap, config: PlannerConfig
) -> tuple[bool, str | None]:
    """Gap acceptance into the lane to the ego's left: (accepted, the vehicle that blocks it)."""
    left = np.array([-np.sin(ego.yaw_rad), np.cos(ego.yaw_rad)])
    path = lane_path(road_map, ego.xy + config.lane_width_m * left, ego.yaw_rad, config)
    if not len(agents.ids):
        return True, None
    ego_s, _ = project(path, ego.xy)
    t = np.arange(agents.xy.shape[1]) * agents.dt_s
    plan_s = ego_s + max(ego.speed_mps, 0.0) * t  # keeps its speed in the new lane
    s, d = project(path, agents.xy)
    in_lane = np.abs(d) < config.lane_corridor_m
    rel = s - plan_s[None]  # > 0: the vehicle is ahead of the ego
    half_len = (ego.length_m + agents.length_m[:, None]) / 2.0
    conflict = in_lane & (rel > -(half_len + config.follower_gap_m)) & (rel < half_len + config.leader_gap_m)
    if conflict.any():
        return False, agents.ids[int(np.argwhere(conflict)[0, 0])]
    return True, None
