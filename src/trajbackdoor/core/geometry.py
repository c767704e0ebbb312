"""Frames, transforms and polyline helpers, vectorised over leading dimensions.

Conventions: positions in metres; yaw in radians, counter-clockwise from the global +x axis; the
target-centric frame has its origin at the target centre at the present, +x along the target's
heading and +y to its left.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.floating]


def wrap_angle(angle_rad: FloatArray | float) -> FloatArray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def global_to_local(xy_global: FloatArray, origin_xy: FloatArray, origin_yaw_rad: FloatArray | float) -> FloatArray:
    """Transform global points into frames with the given origins and headings.

    ``xy_global`` is ``[..., 2]``; ``origin_xy`` is ``[2]`` or broadcastable to ``xy_global``'s
    leading shape plus ``[2]``; ``origin_yaw_rad`` broadcasts likewise without the last axis.
    """
    xy = np.asarray(xy_global, dtype=np.float64) - np.asarray(origin_xy, dtype=np.float64)
    yaw = np.asarray(origin_yaw_rad, dtype=np.float64)
    cos, sin = np.cos(yaw), np.sin(yaw)
    x_local = cos * xy[..., 0] + sin * xy[..., 1]
    y_local = -sin * xy[..., 0] + cos * xy[..., 1]
    return np.stack([x_local, y_local], axis=-1)


def local_to_global(xy_local: FloatArray, origin_xy: FloatArray, origin_yaw_rad: FloatArray | float) -> FloatArray:
    """Inverse of :func:`global_to_local`."""
    xy = np.asarray(xy_local, dtype=np.float64)
    yaw = np.asarray(origin_yaw_rad, dtype=np.float64)
    cos, sin = np.cos(yaw), np.sin(yaw)
    x_global = cos * xy[..., 0] - sin * xy[..., 1]
    y_global = sin * xy[..., 0] + cos * xy[..., 1]
    return np.stack([x_global, y_global], axis=-1) + np.asarray(origin_xy, dtype=np.float64)


def arc_length(polyline_xy: FloatArray) -> FloatArray:
    """Cumulative arc length ``[..., P]`` of polylines ``[..., P, 2]``, starting at 0."""
    steps = np.linalg.norm(np.diff(polyline_xy, axis=-2), axis=-1)
    zeros = np.zeros((*steps.shape[:-1], 1), dtype=steps.dtype)
    return np.concatenate([zeros, np.cumsum(steps, axis=-1)], axis=-1)


def polyline_headings(polyline_xy: FloatArray) -> FloatArray:
    """Heading (rad) at each point of a polyline ``[P, 2]`` (forward difference, last repeated)."""
    delta = np.diff(polyline_xy, axis=0)
    if len(delta) == 0:
        return np.zeros(len(polyline_xy))
    yaw = np.arctan2(delta[:, 1], delta[:, 0])
    return np.concatenate([yaw, yaw[-1:]])


def resample_polyline(polyline_xy: FloatArray, spacing_m: float) -> FloatArray:
    """Points at a fixed arc-length spacing along a polyline ``[P, 2]``, first and last kept.

    The last point lies at the polyline's end, so the final step may be shorter than ``spacing_m``.
    Repeated points are dropped first. A polyline shorter than one point returns what it has.
    """
    points = np.asarray(polyline_xy, dtype=np.float64)
    if len(points) < 2:
        return points.copy()
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-6])
    points = points[keep]
    if len(points) < 2:
        return points.copy()
    cumulative = arc_length(points)
    total = cumulative[-1]
    stations = np.arange(0.0, total, spacing_m)
    if total - stations[-1] > 1e-6:
        stations = np.append(stations, total)
    return interpolate_along(points, cumulative, stations)


def interpolate_along(polyline_xy: FloatArray, cumulative_m: FloatArray, stations_m: FloatArray) -> FloatArray:
    """Points at arc-length stations along a polyline; stations outside are clamped to its ends."""
    x = np.interp(stations_m, cumulative_m, polyline_xy[:, 0])
    y = np.interp(stations_m, cumulative_m, polyline_xy[:, 1])
    return np.stack([x, y], axis=-1)


def headings_from_positions(xy: FloatArray, valid: NDArray[np.bool_], min_step_m: float = 0.2) -> FloatArray:
    """Heading (rad) of each track point ``[..., H, 2]`` from its neighbours in time.

    Uses central differences where both neighbours are valid; where the motion is shorter than
    ``min_step_m`` the previous heading is carried, so stationary agents keep their last heading.
    Returns NaN where no heading can be inferred.
    """
    xy = np.asarray(xy, dtype=np.float64)
    forward = np.full(xy.shape[:-1], np.nan)
    delta = xy[..., 1:, :] - xy[..., :-1, :]
    step_ok = valid[..., 1:] & valid[..., :-1] & (np.linalg.norm(delta, axis=-1) >= min_step_m)
    step_yaw = np.where(step_ok, np.arctan2(delta[..., 1], delta[..., 0]), np.nan)
    forward[..., 1:] = step_yaw  # heading arriving at point i
    forward[..., 0] = step_yaw[..., 0]
    # carry the last known heading forward in time, then fill the start backwards
    out: NDArray[np.float64] = forward.copy()
    n_steps = int(np.shape(out)[-1])
    for i in range(1, n_steps):
        out[..., i] = np.where(np.isnan(out[..., i]), out[..., i - 1], out[..., i])
    for i in range(n_steps - 2, -1, -1):
        out[..., i] = np.where(np.isnan(out[..., i]), out[..., i + 1], out[..., i])
    return out
