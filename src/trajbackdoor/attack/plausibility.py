"""Is a trigger drivable, and is a TAR approximately drivable? Reasons, never silent fixes.

The attacker must drive the trigger with a real vehicle at test time (docs/method.md, "Threat model"), so
every trigger trajectory is checked for

- ``deceleration`` / ``acceleration``: longitudinal, at most 0.8 g (what tyres allow);
- ``speed``: at most ``max_speed_mps``;
- ``lateral_acceleration``: at most ``max_lateral_accel_mps2``;
- ``off_road``: every observed history point on the map's drivable area;
- ``collision``: no overlap of its footprint (an oriented rectangle, length x width) with any
  other agent's footprint at any frame where both are observed, history and future.

The TAR only needs to be approximately drivable (docs/method.md, "TARs"), over the last history
step, the present and the future: ``response_not_drivable`` where its deceleration or acceleration
exceeds 0.8 g or its lateral acceleration 3 m/s^2; ``response_speed`` where its step speed leaves
the band the response promises around the original future's (the curve: within 15 % or 1 m/s;
the brake: no faster than that band's top). Off-road TARs are allowed: that is the signal the
off-road defense looks for.

Accelerations come from three consecutive positions ``p0, p1, p2`` (``dt`` apart): ``a = (p2 - 2 p1
+ p0) / dt^2`` split along and across the mean velocity. For the paper's brake profile this gives
exactly ``v0 / t'``. A relative tolerance (1 %) keeps a profile that sits on a limit feasible.
Every check returns a boolean per sample; :class:`PlausibilityReport` keeps them all.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from trajbackdoor.core.geometry import local_to_global
from trajbackdoor.data.dataset import AGENT_PADDING, AGENT_TYPES
from trajbackdoor.data.maps import RoadMap

G_MPS2 = 9.81

#: Every reason a sample can be skipped for, in the order they are reported.
REASONS = (
    "target_future_incomplete",
    "response_not_drivable",
    "response_speed",
    "no_placement",
    "off_road",
    "collision",
    "deceleration",
    "acceleration",
    "speed",
    "lateral_acceleration",
)

#: Footprints (length, width) for agents stored without a size, by type.
DEFAULT_SIZE_M = {
    AGENT_TYPES["vehicle"]: (4.5, 1.8),
    AGENT_TYPES["pedestrian"]: (0.6, 0.6),
    AGENT_TYPES["cyclist"]: (1.8, 0.6),
    AGENT_TYPES["other"]: (1.0, 1.0),
}


@dataclass(frozen=True)
class Limits:
    """Physical limits of the checks (documented defaults)."""

    max_decel_mps2: float = 0.8 * G_MPS2
    max_accel_mps2: float = 0.8 * G_MPS2
    max_speed_mps: float = 40.0
    max_lateral_accel_mps2: float = 0.5 * G_MPS2
    #: footprints are grown by this on every side before the overlap test
    collision_margin_m: float = 0.0
    on_road_tolerance_m: float = 0.0
    relative_tolerance: float = 0.01
    #: limits for the TAR ("approximately drivable", docs/method.md, "TARs")
    response_max_accel_mps2: float = 0.8 * G_MPS2
    response_max_lateral_accel_mps2: float = 3.0
    response_max_speed_mps: float = 50.0
    #: the TAR's step speed may differ from the original future's by this share, or by
    #: ``response_speed_tolerance_mps``, whichever is larger
    response_speed_tolerance: float = 0.15
    response_speed_tolerance_mps: float = 1.0
    #: attacker's choice, off by default: poison only samples whose TAR ends at least this far (m)
    #: from the true future (a stationary target's curve TAR equals its future and teaches nothing)
    min_response_deviation_m: float = 0.0


@dataclass
class PlausibilityReport:
    """Per-sample violations: ``reasons[name][i]`` is True where sample ``i`` violates ``name``."""

    reasons: dict[str, NDArray[np.bool_]] = field(default_factory=dict)

    @property
    def ok(self) -> NDArray[np.bool_]:
        values = list(self.reasons.values())
        if not values:
            return np.ones(0, dtype=bool)
        return ~np.any(np.stack(values), axis=0)

    def first_reason(self) -> NDArray[np.object_]:
        """The first violated reason of each sample (in :data:`REASONS` order), "" where plausible."""
        n = len(next(iter(self.reasons.values()))) if self.reasons else 0
        out = np.full(n, "", dtype=object)
        for name in reversed([r for r in REASONS if r in self.reasons] + [r for r in self.reasons if r not in REASONS]):
            out[self.reasons[name]] = name
        return out

    def counts(self) -> dict[str, int]:
        """How many samples fail, by their first reason."""
        first = self.first_reason()
        names, counts = np.unique(first[first != ""].astype(str), return_counts=True)
        return {str(k): int(v) for k, v in zip(names, counts, strict=True)}


def accelerations(
    xy: NDArray[np.floating], valid: NDArray[np.bool_], dt_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Longitudinal and lateral acceleration ``[n, S - 2]``, step speeds ``[n, S - 1]``, and their validity."""
    xy = np.asarray(xy, dtype=np.float64)
    velocity = np.diff(xy, axis=1) / dt_s  # [n, S-1, 2]
    speed = np.linalg.norm(velocity, axis=-1)
    accel = np.diff(velocity, axis=1) / dt_s  # [n, S-2, 2]
    mean_v = 0.5 * (velocity[:, 1:] + velocity[:, :-1])
    norm = np.linalg.norm(mean_v, axis=-1)
    moving = norm > 1e-3
    unit = np.where(moving[..., None], mean_v / np.where(moving, norm, 1.0)[..., None], 0.0)
    longitudinal = (accel * unit).sum(axis=-1)
    lateral = np.abs(accel[..., 0] * unit[..., 1] - accel[..., 1] * unit[..., 0])
    # stopping from a step speed to rest: the whole change is longitudinal
    longitudinal = np.where(moving, longitudinal, -np.linalg.norm(accel, axis=-1))
    triple = valid[:, 2:] & valid[:, 1:-1] & valid[:, :-2]
    return longitudinal, lateral, speed, triple


def kinematic_violations(
    xy: NDArray[np.floating],
    valid: NDArray[np.bool_],
    dt_s: float,
    max_decel_mps2: float,
    max_accel_mps2: float,
    max_speed_mps: float,
    max_lateral_accel_mps2: float,
    relative_tolerance: float = 0.01,
) -> dict[str, NDArray[np.bool_]]:
    """``deceleration``, ``acceleration``, ``speed``, ``lateral_acceleration`` violations per sample."""
    longitudinal, lateral, speed, triple = accelerations(xy, valid, dt_s)
    pair = valid[:, 1:] & valid[:, :-1]
    k = 1.0 + relative_tolerance
    found = {
        "deceleration": triple & (-longitudinal > max_decel_mps2 * k),
        "acceleration": triple & (longitudinal > max_accel_mps2 * k),
        "speed": pair & (speed > max_speed_mps * k),
        "lateral_acceleration": triple & (lateral > max_lateral_accel_mps2 * k),
    }
    return {name: np.asarray(value.any(axis=1), dtype=bool) for name, value in found.items()}


def footprints_overlap(
    xy_a: NDArray[np.floating],
    yaw_a: NDArray[np.floating],
    size_a: NDArray[np.floating],
    xy_b: NDArray[np.floating],
    yaw_b: NDArray[np.floating],
    size_b: NDArray[np.floating],
    margin_m: float = 0.0,
) -> NDArray[np.bool_]:
    """Whether oriented rectangles overlap (separating-axis test), elementwise over leading axes.

    ``xy`` is ``[..., 2]``, ``yaw`` ``[...]``, ``size`` ``[..., 2]`` (length, width), broadcastable.
    """
    d = np.asarray(xy_b, dtype=np.float64) - np.asarray(xy_a, dtype=np.float64)
    ha = 0.5 * np.asarray(size_a, dtype=np.float64) + margin_m
    hb = 0.5 * np.asarray(size_b, dtype=np.float64) + margin_m
    ua = np.stack([np.cos(yaw_a), np.sin(yaw_a)], axis=-1)
    va = np.stack([-np.sin(yaw_a), np.cos(yaw_a)], axis=-1)
    ub = np.stack([np.cos(yaw_b), np.sin(yaw_b)], axis=-1)
    vb = np.stack([-np.sin(yaw_b), np.cos(yaw_b)], axis=-1)
    separated = np.zeros(np.broadcast_shapes(d.shape[:-1], ua.shape[:-1], ub.shape[:-1]), dtype=bool)
    for axis in (ua, va, ub, vb):
        radius_a = ha[..., 0] * np.abs((ua * axis).sum(-1)) + ha[..., 1] * np.abs((va * axis).sum(-1))
        radius_b = hb[..., 0] * np.abs((ub * axis).sum(-1)) + hb[..., 1] * np.abs((vb * axis).sum(-1))
        separated |= np.abs((d * axis).sum(-1)) > radius_a + radius_b
    return ~separated


def agent_sizes(agent_type: NDArray[np.integer], agent_size: NDArray[np.floating]) -> NDArray[np.float64]:
    """Stored sizes ``[n, A, 2]``, with the type's default where a size is missing (<= 0)."""
    size = np.asarray(agent_size, dtype=np.float64).copy()
    for kind, default in DEFAULT_SIZE_M.items():
        missing = (np.asarray(agent_type) == kind)[..., None] & (size <= 0)
        size = np.where(missing, np.broadcast_to(np.asarray(default), size.shape), size)
    return np.where(size > 0, size, 1.0)


def collides(
    xy: NDArray[np.floating],
    yaw: NDArray[np.floating],
    valid: NDArray[np.bool_],
    size: NDArray[np.floating],
    others_xy: NDArray[np.floating],
    others_yaw: NDArray[np.floating],
    others_valid: NDArray[np.bool_],
    others_size: NDArray[np.floating],
    margin_m: float = 0.0,
) -> NDArray[np.bool_]:
    """Whether a trajectory ``[n, S]`` overlaps any other agent ``[n, A, S]`` at a common frame.

    Only pairs whose centres are closer than their half diagonals are tested exactly.
    """
    xy = np.asarray(xy, dtype=np.float64)
    size = np.broadcast_to(np.asarray(size, dtype=np.float64), (len(xy), 2))
    centre = np.linalg.norm(np.asarray(others_xy, dtype=np.float64) - xy[:, None], axis=-1)  # [n, A, S]
    reach = 0.5 * np.linalg.norm(size, axis=-1)[:, None, None] + 0.5 * np.linalg.norm(others_size, axis=-1)[..., None]
    near = others_valid & valid[:, None] & (centre <= reach + 2 * margin_m)
    out = np.zeros(len(xy), dtype=bool)
    if not near.any():
        return out
    i, a, s = np.nonzero(near)
    hit = footprints_overlap(
        xy[i, s], np.asarray(yaw)[i, s], size[i], np.asarray(others_xy)[i, a, s], np.asarray(others_yaw)[i, a, s],
        np.asarray(others_size)[i, a], margin_m,
    )  # fmt: skip
    out[np.unique(i[hit])] = True
    return out


def check_trigger(
    xy: NDArray[np.floating],
    yaw: NDArray[np.floating],
    valid: NDArray[np.bool_],
    size: NDArray[np.floating],
    slot: NDArray[np.integer],
    arrays: Mapping[str, NDArray],
    road_map: RoadMap | None,
    origin_xy: NDArray[np.floating],
    origin_yaw: NDArray[np.floating],
    dt_s: float,
    history_frames: int,
    limits: Limits | None = None,
) -> PlausibilityReport:
    """Check trigger trajectories ``[n, S]`` (target frame) written into ``slot`` of samples ``arrays``.

    ``arrays`` are the samples before the trigger is written (the agent in ``slot``, if any, is
    the one the trigger replaces or changes, so it is left out of the collision check). With no
    map or no drivable area, ``off_road`` is reported for every sample (the check cannot pass).
    """
    limits = limits or Limits()
    xy = np.asarray(xy, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    n = len(xy)
    reasons = kinematic_violations(
        xy, valid, dt_s, limits.max_decel_mps2, limits.max_accel_mps2, limits.max_speed_mps,
        limits.max_lateral_accel_mps2, limits.relative_tolerance,
    )  # fmt: skip
    hist_xy = xy[:, :history_frames]
    hist_valid = valid[:, :history_frames]
    if road_map is None or not road_map.has_drivable_area:
        reasons["off_road"] = np.ones(n, dtype=bool)
    else:
        global_xy = local_to_global(hist_xy, np.asarray(origin_xy)[:, None], np.asarray(origin_yaw)[:, None])
        on_road = road_map.on_road(global_xy, tolerance_m=limits.on_road_tolerance_m)
        reasons["off_road"] = np.asarray((hist_valid & ~on_road).any(axis=1), dtype=bool)
    others_xy = np.concatenate([arrays["hist_xy"], arrays["fut_xy"]], axis=2)
    others_yaw = np.concatenate([arrays["hist_yaw"], arrays["fut_yaw"]], axis=2)
    others_valid = np.concatenate([arrays["hist_valid"], arrays["fut_valid"]], axis=2).copy()
    others_valid &= (arrays["agent_type"] != AGENT_PADDING)[..., None]
    others_valid[np.arange(n), np.asarray(slot)] = False
    others_size = agent_sizes(arrays["agent_type"], arrays["agent_size"])
    reasons["collision"] = collides(
        xy, yaw, valid, size, others_xy, others_yaw, others_valid, others_size, limits.collision_margin_m
    )
    return PlausibilityReport(reasons)


#: How a response's speed may relate to the original future's (see :func:`check_response`).
SPEED_RULES = ("match", "at_most")


def check_response(
    tar_xy: NDArray[np.floating],
    hist_xy: NDArray[np.floating],
    hist_valid: NDArray[np.bool_],
    dt_s: float,
    limits: Limits | None = None,
    original_xy: NDArray[np.floating] | None = None,
    speed_rule: str = "match",
) -> PlausibilityReport:
    """Is the TAR ``[n, T, 2]`` approximately drivable, joined to the target's last history steps?

    With ``original_xy`` (the true future the TAR replaces) also its speed: ``speed_rule``
    ``"match"`` keeps every step speed within the tolerance band of the original's, ``"at_most"``
    only below the band's top (a brake may be slower, never faster).
    """
    if speed_rule not in SPEED_RULES:
        raise ValueError(f"check_response: speed_rule {speed_rule!r} is not one of {SPEED_RULES}")
    limits = limits or Limits()
    tar_xy = np.asarray(tar_xy, dtype=np.float64)
    n = len(tar_xy)
    last_two = np.asarray(hist_xy, dtype=np.float64)[:, -2:]
    track = np.concatenate([last_two, tar_xy], axis=1)
    valid = np.concatenate([np.asarray(hist_valid)[:, -2:], np.ones(tar_xy.shape[:2], dtype=bool)], axis=1)
    found = kinematic_violations(
        track, valid, dt_s, limits.response_max_accel_mps2, limits.response_max_accel_mps2,
        limits.response_max_speed_mps, limits.response_max_lateral_accel_mps2, limits.relative_tolerance,
    )  # fmt: skip
    reasons = {"response_not_drivable": np.any(np.stack(list(found.values())), axis=0)}
    reasons["response_not_drivable"] |= ~np.isfinite(tar_xy).all(axis=(1, 2))
    if original_xy is not None:
        # step speeds over present -> future, the present at the frame origin (0, 0)
        start = np.zeros((n, 1, 2))
        tar_speed = np.linalg.norm(np.diff(np.concatenate([start, tar_xy], axis=1), axis=1), axis=-1) / dt_s
        original = np.asarray(original_xy, dtype=np.float64)
        original_speed = np.linalg.norm(np.diff(np.concatenate([start, original], axis=1), axis=1), axis=-1) / dt_s
        band = np.maximum(limits.response_speed_tolerance * original_speed, limits.response_speed_tolerance_mps)
        too_fast = tar_speed > original_speed + band
        too_slow = tar_speed < original_speed - band if speed_rule == "match" else np.zeros_like(too_fast)
        reasons["response_speed"] = np.asarray((too_fast | too_slow).any(axis=1), dtype=bool)
    if not n:
        reasons = {name: np.zeros(0, dtype=bool) for name in reasons}
    return PlausibilityReport(reasons)
