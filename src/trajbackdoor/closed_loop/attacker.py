"""The attacker's vehicle driving the composite trigger through SUMO, within its vehicle limits.

The composite trigger (:class:`~trajbackdoor.attack.triggers.CompositeTrigger`, same parameters)
is a vehicle behind the target in its lane that brakes at constant deceleration over the
history (``brake_time_s``) from the target's speed to rest, ``distance_m`` (+ noise) behind the
target at the present. The script has four phases, timed from the insertion:

1. *lead* (``lead_s``): the attacker keeps the target's speed at the placement's distance;
2. *brake* (``brake_time_s``, trigger driven only): it follows the trigger's station profile
   ``s(t) = v0 (t - t^2 / (2 t'))`` (:func:`~trajbackdoor.attack.triggers.brake_stations`), with
   ``v0`` the target's speed at the start of braking, at least ``min_speed_mps``;
3. *hold* (``hold_s``): it stands still (the trigger's window);
4. *released*: SUMO drives it again (its car following, no lane changes).

Each 0.1 s step commands the speed that covers the profile's distance over the step (SUMO moves a
vehicle by its new speed times the step), with speed mode 6: SUMO keeps the vehicle's
acceleration and deceleration limits (vType ``decel`` 7.5 m/s^2) but not its safe gap, so where
the profile asks more than the vehicle can, SUMO does not follow. The script records, at every
step of the brake and hold phases, how far the vehicle's odometer is from the profile
(``deviation_m``); the episode reports the largest value and whether it stayed within
:data:`FOLLOW_TOLERANCE_M`. Trigger not driven: after the lead the attacker is released.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from trajbackdoor.attack.triggers import CompositeTrigger, brake_stations
from trajbackdoor.closed_loop.scenario import Placement
from trajbackdoor.core.errors import ConfigError

#: The attacker's vehicle type (``cl_attacker``): its deceleration and its emergency deceleration.
ATTACKER_DECEL_MPS2 = 7.5
ATTACKER_EMERGENCY_DECEL_MPS2 = 9.0
#: Largest odometer deviation from the trigger's profile counted as "SUMO followed the trigger".
FOLLOW_TOLERANCE_M = 0.5
#: SUMO speed mode of the scripted phases: max acceleration and deceleration kept, safe speed not.
SCRIPT_SPEED_MODE = 6
DEFAULT_SPEED_MODE = 31


def check_drivable(trigger: CompositeTrigger, max_speed_mps: float) -> None:
    """Refuse a trigger no car can drive: braking from ``max_speed_mps`` to rest beyond the emergency deceleration.

    Between the vehicle's deceleration and its emergency deceleration SUMO drives it as far as it
    can and the episode records the deviation; beyond, the trigger cannot be driven at all.
    """
    needed = max(max_speed_mps, trigger.min_speed_mps) / trigger.brake_time_s
    if needed > ATTACKER_EMERGENCY_DECEL_MPS2:
        raise ConfigError(
            f"trigger 'composite': brake_time_s = {trigger.brake_time_s:g} asks {needed:.1f} m/s^2 from "
            f"{max_speed_mps:g} m/s; a car brakes at most {ATTACKER_EMERGENCY_DECEL_MPS2:g} m/s^2 "
            "(SUMO cannot drive it)"
        )


@dataclass
class AttackerScript:
    vehicle_id: str
    target_id: str
    trigger: CompositeTrigger
    placement: Placement
    drive: bool
    insert_time_s: float
    hold_s: float = 1.0
    v0_mps: float | None = None
    brake_start_odometer_m: float | None = None
    released: bool = False
    deviations: list[tuple[float, float]] = field(default_factory=list)  # (time from insertion, metres)

    @property
    def brake_start_s(self) -> float:
        return self.insert_time_s + self.placement.lead_s

    @property
    def present_s(self) -> float:
        return self.brake_start_s + self.placement.brake_time_s

    def scripted_odometer(self, time_s: float) -> float | None:
        if self.v0_mps is None or self.brake_start_odometer_m is None:
            return None
        tau = np.asarray([min(max(time_s - self.brake_start_s, 0.0), self.placement.brake_time_s)])
        return self.brake_start_odometer_m + float(
            brake_stations(np.asarray([self.v0_mps]), tau, self.placement.brake_time_s)[0, 0]
        )

    def command(self, sim: Any, time_s: float, step_s: float) -> None:
        """Set the attacker's speed for the step from ``time_s`` to ``time_s + step_s``."""
        if self.released or self.vehicle_id not in sim.vehicle.getIDList():
            return
        end_s = self.present_s + self.hold_s if self.drive else self.brake_start_s
        if time_s >= end_s - 1e-9:
            sim.vehicle.setSpeedMode(self.vehicle_id, DEFAULT_SPEED_MODE)
            sim.vehicle.setSpeed(self.vehicle_id, -1)
            self.released = True
            return
        sim.vehicle.setSpeedMode(self.vehicle_id, SCRIPT_SPEED_MODE)
        if time_s < self.brake_start_s - 1e-9:
            target_speed = sim.vehicle.getSpeed(self.target_id) if self.target_id in sim.vehicle.getIDList() else 0.0
            sim.vehicle.setSpeed(self.vehicle_id, float(target_speed))
            return
        if self.v0_mps is None:
            target_speed = sim.vehicle.getSpeed(self.target_id) if self.target_id in sim.vehicle.getIDList() else 0.0
            self.v0_mps = float(max(target_speed, self.trigger.min_speed_mps))
            self.brake_start_odometer_m = float(sim.vehicle.getDistance(self.vehicle_id))
        now = self.scripted_odometer(time_s)
        nxt = self.scripted_odometer(time_s + step_s)
        assert now is not None and nxt is not None
        sim.vehicle.setSpeed(self.vehicle_id, max((nxt - now) / step_s, 0.0))

    def observe(self, sim: Any, time_s: float) -> None:
        """After a step: the odometer's deviation from the profile, during the brake and hold phases."""
        if not self.drive or self.released or self.v0_mps is None:
            return
        if self.vehicle_id not in sim.vehicle.getIDList():
            self.deviations.append((time_s - self.insert_time_s, float("inf")))
            return
        scripted = self.scripted_odometer(time_s)
        assert scripted is not None
        actual = float(sim.vehicle.getDistance(self.vehicle_id))
        self.deviations.append((round(time_s - self.insert_time_s, 3), abs(actual - scripted)))

    def summary(self) -> dict[str, Any]:
        worst = max((d for _, d in self.deviations), default=0.0)
        return {
            "trigger_driven": self.drive,
            "v0_mps": self.v0_mps,
            "max_deviation_m": worst if np.isfinite(worst) else None,
            "followed": bool(self.drive and self.deviations and worst <= FOLLOW_TOLERANCE_M),
            "tolerance_m": FOLLOW_TOLERANCE_M,
        }
