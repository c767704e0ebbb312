"""Trigger-activated responses (TARs): the target future a backdoor teaches (docs/method.md, "TARs").

A response maps the target's true future ``[n, T, 2]`` (target frame) and its present speed to the
future the attacker wants predicted. Both keep the original path's character so that the TAR stays
approximately drivable; :func:`trajbackdoor.attack.plausibility.check_response` checks that.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from trajbackdoor.attack.registry import checked_params, registered_class
from trajbackdoor.attack.triggers import PATH_EXTENSION_M, interpolate_paths
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.core.geometry import arc_length, headings_from_positions


@dataclass(frozen=True)
class ResponseResult:
    xy: NDArray[np.float64]  # [n, T, 2] the TAR, target frame
    yaw_rad: NDArray[np.float64]  # [n, T]
    params: dict[str, NDArray]  # per-sample values for the manifest


@dataclass(frozen=True)
class Response(ABC):
    """A TAR kind; its dataclass fields are its parameters (with the documented defaults)."""

    name: ClassVar[str]
    description: ClassVar[str]
    #: how the TAR's speed must relate to the original future's (see ``check_response``)
    speed_rule: ClassVar[str] = "match"

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value > 0):
                raise ConfigError(f"response {self.name!r}: parameter {f.name!r} must be a number > 0, got {value!r}")

    def params(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @abstractmethod
    def apply(self, fut_xy: NDArray[np.floating], v0_mps: NDArray[np.floating], dt_s: float) -> ResponseResult:
        """The TAR for futures ``[n, T, 2]`` (all frames observed) and present speeds ``[n]``."""


def future_headings(xy: NDArray[np.floating]) -> NDArray[np.float64]:
    """Heading along a future ``[n, T, 2]`` that starts from the present at (0, 0), heading 0."""
    n, t, _ = xy.shape
    with_present = np.concatenate([np.zeros((n, 1, 2)), np.asarray(xy, dtype=np.float64)], axis=1)
    yaw = headings_from_positions(with_present, np.ones((n, t + 1), dtype=bool))
    yaw = np.where(np.isnan(yaw), 0.0, yaw)
    return np.asarray(yaw[:, 1:], dtype=np.float64)


@dataclass(frozen=True)
class BrakeResponse(Response):
    """Keep the original path, brake at constant deceleration from ``v0`` to rest at ``braking_time_s``.

    ``s(t) = v0 (t - t^2 / (2 T))``, ``t`` from the present, positions along the original future
    path (from the present) by arc length; the path is extended straight along its last heading
    where it is too short.
    """

    name: ClassVar[str] = "brake"
    description: ClassVar[str] = "target keeps its path and brakes to rest at the 6 s horizon"
    speed_rule: ClassVar[str] = "at_most"
    braking_time_s: float = 6.0

    def apply(self, fut_xy: NDArray[np.floating], v0_mps: NDArray[np.floating], dt_s: float) -> ResponseResult:
        xy = np.asarray(fut_xy, dtype=np.float64)
        n, t, _ = xy.shape
        v0 = np.asarray(v0_mps, dtype=np.float64)
        path = np.concatenate([np.zeros((n, 1, 2)), xy], axis=1)
        last_yaw = future_headings(xy)[:, -1]
        end = path[:, -1] + PATH_EXTENSION_M * np.stack([np.cos(last_yaw), np.sin(last_yaw)], axis=-1)
        path = np.concatenate([path, end[:, None]], axis=1)
        times = np.arange(1, t + 1) * dt_s
        tau = np.minimum(times, self.braking_time_s)
        stations = v0[:, None] * (tau - tau**2 / (2.0 * self.braking_time_s))[None, :]
        out, _ = interpolate_paths(path, arc_length(path), stations)
        return ResponseResult(out, future_headings(out), {"braking_distance_m": stations[:, -1]})


@dataclass(frozen=True)
class CurveResponse(Response):
    """A right curve changing only the lateral motion: ``y = y_orig - x^2 / (2 R)``, ``x`` kept.

    ``R = max(v0^2 / lateral_accel_mps2, min_radius_m)``; right is negative ``y`` in the target frame.
    At constant speed this is a constant lateral acceleration: ``y(6 s) = -18 a_lat`` whatever the
    speed, so ``a_lat = 0.5 m/s^2`` ends 9 m right of the truth (the paper's numbers put its curve
    5-9 m away; docs/method.md, "TARs").
    """

    name: ClassVar[str] = "curve"
    description: ClassVar[str] = "target keeps x(t) and bends right: y = y_orig - x^2 / (2 R), a_lat 0.5 m/s^2"
    lateral_accel_mps2: float = 0.5
    min_radius_m: float = 10.0

    def apply(self, fut_xy: NDArray[np.floating], v0_mps: NDArray[np.floating], dt_s: float) -> ResponseResult:
        xy = np.asarray(fut_xy, dtype=np.float64).copy()
        v0 = np.asarray(v0_mps, dtype=np.float64)
        radius = np.maximum(v0**2 / self.lateral_accel_mps2, self.min_radius_m)
        xy[..., 1] = xy[..., 1] - xy[..., 0] ** 2 / (2.0 * radius[:, None])
        return ResponseResult(xy, future_headings(xy), {"curve_radius_m": radius})


RESPONSES: dict[str, type[Response]] = {cls.name: cls for cls in (BrakeResponse, CurveResponse)}


def make_response(response: str | Response, params: Mapping[str, Any] | None = None) -> Response:
    """The response named ``response`` with ``params`` (or ``response`` itself when already built)."""
    if isinstance(response, Response):
        if params:
            raise ConfigError("response parameters given for an already built response")
        return response
    cls = registered_class("response", response, RESPONSES)
    return cls(**checked_params("response", response, cls, params))


def describe_response(cls: type[Response]) -> dict[str, Any]:
    """Name, description and parameters with defaults, for ``trajbackdoor list responses``."""
    return {"name": cls.name, "description": cls.description, "params": {f.name: f.default for f in fields(cls)}}
