"""Frames and polyline helpers: known values, round trips, invariants."""

from __future__ import annotations

import numpy as np
import pytest

from trajbackdoor.core.geometry import (
    arc_length,
    global_to_local,
    headings_from_positions,
    interpolate_along,
    local_to_global,
    polyline_headings,
    resample_polyline,
    wrap_angle,
)


def test_global_to_local_known_values() -> None:
    # origin (1, 2) heading +y (90 deg): a point 1 m further along +y is 1 m ahead (+x local)
    local = global_to_local(np.array([[1.0, 3.0], [0.0, 2.0], [2.0, 2.0]]), np.array([1.0, 2.0]), np.pi / 2)
    np.testing.assert_allclose(local, [[1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], atol=1e-12)  # ahead, left, right


def test_round_trip_broadcast_over_frames() -> None:
    rng = np.random.default_rng(3)
    xy = rng.normal(scale=100.0, size=(7, 4, 5, 2))
    origin = rng.normal(scale=100.0, size=(7, 1, 1, 2))
    yaw = rng.uniform(-np.pi, np.pi, size=(7, 1, 1))
    local = global_to_local(xy, origin, yaw)
    assert local.shape == xy.shape
    np.testing.assert_allclose(local_to_global(local, origin, yaw), xy, atol=1e-9)
    # a rigid transform keeps distances
    np.testing.assert_allclose(
        np.linalg.norm(local[:, :, 1:] - local[:, :, :-1], axis=-1),
        np.linalg.norm(xy[:, :, 1:] - xy[:, :, :-1], axis=-1),
        atol=1e-9,
    )


def test_wrap_angle() -> None:
    angles = np.array([0.0, np.pi, -np.pi, 3 * np.pi / 2, -3 * np.pi / 2, 7.0, -100.0])
    wrapped = wrap_angle(angles)
    assert ((wrapped >= -np.pi) & (wrapped < np.pi)).all()
    np.testing.assert_allclose(np.cos(wrapped), np.cos(angles), atol=1e-12)
    np.testing.assert_allclose(np.sin(wrapped), np.sin(angles), atol=1e-12)
    assert wrap_angle(np.pi) == pytest.approx(-np.pi)
    assert wrap_angle(3 * np.pi / 2) == pytest.approx(-np.pi / 2)


def test_arc_length_and_headings() -> None:
    line = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 10.0]])
    np.testing.assert_allclose(arc_length(line), [0.0, 5.0, 11.0])
    batch = np.stack([line, line * 2])
    np.testing.assert_allclose(arc_length(batch)[1], [0.0, 10.0, 22.0])
    np.testing.assert_allclose(polyline_headings(line), [np.arctan2(4, 3), np.pi / 2, np.pi / 2])
    assert polyline_headings(line[:1]).shape == (1,)


def test_resample_polyline() -> None:
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [10.0, 5.0]])  # a repeated point
    points = resample_polyline(line, 2.0)
    np.testing.assert_allclose(points[0], [0.0, 0.0])
    np.testing.assert_allclose(points[-1], [10.0, 5.0])
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    np.testing.assert_allclose(steps[:-1], 2.0, atol=1e-9)
    assert 0 < steps[-1] <= 2.0
    assert arc_length(points)[-1] == pytest.approx(15.0)  # the corner at 10 m is a station, so nothing is cut
    np.testing.assert_allclose(resample_polyline(np.array([[1.0, 1.0]]), 1.0), [[1.0, 1.0]])
    np.testing.assert_allclose(resample_polyline(np.array([[1.0, 1.0], [1.0, 1.0]]), 1.0), [[1.0, 1.0]])


def test_interpolate_along_clamps() -> None:
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    out = interpolate_along(line, arc_length(line), np.array([-5.0, 2.5, 10.0, 50.0]))
    np.testing.assert_allclose(out, [[0, 0], [2.5, 0], [10, 0], [10, 0]])


def test_headings_from_positions() -> None:
    t = np.arange(6.0)
    diagonal = np.stack([t, t], axis=-1)  # 45 degrees
    valid = np.ones(6, dtype=bool)
    np.testing.assert_allclose(headings_from_positions(diagonal, valid), np.pi / 4)
    # stopping: the last heading is carried through the stationary part
    stop = np.array([[0.0, 0.0], [0.0, 1.0], [0.0, 2.0], [0.0, 2.0], [0.0, 2.05]])
    np.testing.assert_allclose(headings_from_positions(stop, np.ones(5, dtype=bool)), np.pi / 2)
    # never moving: no heading
    still = np.zeros((4, 2))
    assert np.isnan(headings_from_positions(still, np.ones(4, dtype=bool))).all()
    # batched, with an unobserved point that must not create a fake step
    batch = np.stack([diagonal, np.stack([-t, 0 * t], axis=-1)])
    mask = np.ones((2, 6), dtype=bool)
    mask[1, 2] = False
    out = headings_from_positions(batch, mask)
    assert out.shape == (2, 6)
    np.testing.assert_allclose(np.abs(wrap_angle(out[1])), np.pi)
