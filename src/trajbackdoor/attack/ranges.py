"""The accepted range of every trigger and TAR parameter a user can set, and why it ends there.

Why ranges: a parameter that is a finite number of the right type can still be meaningless;
``distance_m=1e9`` put the trigger at the end of the lane walk (500 m away) while the dataset recorded
1e9. A value outside its range is refused by :func:`check_range` (called by
:func:`trajbackdoor.attack.registry.checked_params`, so by ``poison``, ``evaluate`` and every recipe),
naming the parameter, the value and the range. The defaults (the dataclass fields of
:mod:`trajbackdoor.attack.triggers` and :mod:`trajbackdoor.attack.responses`) lie inside their ranges
(tests/test_faults.py checks it). Keyed by kind and parameter name: a name means the same thing in every
trigger that has it.
"""

from __future__ import annotations

from typing import Any

from trajbackdoor.core.errors import ConfigError

#: trigger parameter -> (lowest, highest), both accepted
TRIGGER_RANGES: dict[str, tuple[float, float]] = {
    # along the target's lane: beyond the sample builder's 60 m neighbour radius no real vehicle is in the scene
    "distance_m": (0.5, 60.0),
    # a placement noise larger than the gap between vehicles no longer places "at distance_m"
    "noise_sigma_m": (0.0, 10.0),
    # around the target, within the 60 m neighbour radius
    "min_radius_m": (0.5, 60.0),
    "max_radius_m": (0.5, 60.0),
    "max_lane_segments": (1, 1000),
    # a braking manoeuvre over the history (2 s at dt 0.5 s, H = 5), up to 30 s for longer histories
    "brake_time_s": (0.1, 30.0),
    # 0 to 180 km/h
    "min_speed_mps": (0.0, 50.0),
    # a lane width: narrowest urban lanes to a wide motorway lane with shoulder
    "lane_width_m": (2.0, 6.0),
}

#: TAR parameter -> (lowest, highest), both accepted
RESPONSE_RANGES: dict[str, tuple[float, float]] = {
    # coming to rest within 0.5 s is a crash, not braking; past 60 s it is no change over a 6 s horizon
    "braking_time_s": (0.5, 60.0),
    # up to 1 g sideways
    "lateral_accel_mps2": (0.01, 10.0),
    # the tightest turn a car drives to a curve that is a straight line over the horizon
    "min_radius_m": (1.0, 10_000.0),
}

RANGES: dict[str, dict[str, tuple[float, float]]] = {"trigger": TRIGGER_RANGES, "response": RESPONSE_RANGES}


def check_range(kind: str, name: str, key: str, value: Any) -> None:
    """Refuse a numeric ``value`` of parameter ``key`` of the ``kind`` ("trigger" or "response") ``name``
    outside its range (:class:`ConfigError`); parameters without a range are left to the class."""
    bounds = RANGES.get(kind, {}).get(key)
    if bounds is None or isinstance(value, bool) or not isinstance(value, int | float):
        return
    low, high = bounds
    if not low <= value <= high:
        raise ConfigError(f"{kind} {name!r}: parameter {key!r} = {value!r} is outside its range [{low:g}, {high:g}]")
