"""Where the ego, the target and the attacker start, for the two trigger-response pairs (TARs).

Both scenarios run on a straight stretch of a network with at least two lanes per direction: a
route of edges that continue straight (within 10 degrees) from an edge long enough for the whole
manoeuvre. Lane 0 is the right lane, lane 1 the lane to its left. The three vehicles are inserted
together; the trigger's present (the moment the attacker stands still, ``distance_m`` behind the
target, having braked over the history) is ``lead_s + brake_time_s`` after the insertion, so the
ego has a full history of every vehicle by then.

- **gap-acceptance** (brake TAR): the ego drives slowly in lane 0 (its desired speed 6-8 m/s: it
  prepares a left turn) and wants lane 1. The target comes from behind in lane 1, faster (13 m/s);
  at the trigger's present it is 20-30 m (bumper to bumper) behind the ego, closing at 5-7 m/s,
  so the true future gap falls below the planner's follower threshold (the target passes) and the
  ego waits for it to pass; the brake response (rest at the 6 s horizon) predicts it no closer
  than ~11 m, and the gap is accepted. The attacker drives behind the target in lane 1. A phantom
  brake of the target makes the gap look open: the ego cuts in ahead of a fast target.
- **cut-in** (curve TAR): the ego cruises in lane 0 (10-12 m/s); the target drives ahead of it in
  lane 1 at the same speed, 12-20 m ahead (centre to centre) at the present; the attacker is
  behind the target in lane 1. A phantom right curve of the target is a cut-in into the ego's
  lane: the ego brakes for nothing.

In both the attacker never enters the ego's lane. All random choices come from one generator
seeded by the episode seed, so the 2 x 2 cells (model x trigger driven or not) of one episode seed
share the placement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trajbackdoor.attack.triggers import CompositeTrigger
from trajbackdoor.core.errors import ConfigError

#: Scenario name -> the trigger-response pair it attacks.
SCENARIOS: dict[str, str] = {"gap-acceptance": "brake", "cut-in": "curve"}
#: The fastest target of each scenario (m/s): the attacker starts braking from its speed.
MAX_TARGET_SPEED_MPS: dict[str, float] = {"gap-acceptance": 13.0, "cut-in": 12.0}

#: Straight continuation: the next edge's direction differs by less than this.
STRAIGHT_TOLERANCE_RAD = math.radians(10.0)
#: Length of the stretch the manoeuvre needs from the first edge's start.
MIN_FIRST_EDGE_M = 150.0


@dataclass(frozen=True)
class Placement:
    """Start of one episode's three vehicles (positions are SUMO lane positions of the front bumper)."""

    scenario: str
    route: tuple[str, ...]
    ego_pos_m: float
    ego_speed_mps: float
    ego_desired_lane: int
    target_pos_m: float
    target_speed_mps: float
    attacker_pos_m: float
    #: the trigger's drawn distance behind the target at the present (distance_m + noise)
    trigger_distance_m: float
    #: seconds after insertion at which the attacker starts braking (start of the trigger's history)
    lead_s: float
    brake_time_s: float
    ego_lane: int = 0
    target_lane: int = 1
    attacker_lane: int = 1

    @property
    def present_after_s(self) -> float:
        """Seconds from insertion to the trigger's present."""
        return self.lead_s + self.brake_time_s

    def to_json(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def check_scenario(name: str) -> str:
    if name not in SCENARIOS:
        raise ConfigError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
    return name


def straight_routes(net_path: Path, min_lanes: int = 2) -> list[tuple[str, ...]]:
    """Routes of 3 edges continuing straight from an edge of ``min_lanes`` lanes and enough length."""
    import sumolib

    net = sumolib.net.readNet(str(net_path))
    routes: list[tuple[str, ...]] = []
    for edge in sorted(net.getEdges(), key=lambda e: e.getID()):
        if edge.getLength() < MIN_FIRST_EDGE_M or len(edge.getLanes()) < min_lanes:
            continue
        if not all(lane.allows("passenger") for lane in edge.getLanes()[:min_lanes]):
            continue
        route = [edge]
        while len(route) < 3:
            nxt = _straight_next(route[-1])
            if nxt is None:
                break
            route.append(nxt)
        routes.append(tuple(e.getID() for e in route))
    return routes


def _straight_next(edge: Any) -> Any:
    direction = _edge_direction(edge)
    best, best_diff = None, STRAIGHT_TOLERANCE_RAD
    for nxt in sorted(edge.getOutgoing(), key=lambda e: e.getID()):
        if nxt.getToNode() == edge.getFromNode():
            continue
        diff = abs((_edge_direction(nxt) - direction + math.pi) % (2 * math.pi) - math.pi)
        if diff < best_diff:
            best, best_diff = nxt, diff
    return best


def _edge_direction(edge: Any) -> float:
    shape = np.asarray(edge.getShape(), dtype=np.float64)
    delta = shape[-1] - shape[0]
    return float(math.atan2(delta[1], delta[0]))


def place(scenario: str, routes: list[tuple[str, ...]], trigger: CompositeTrigger, seed: int) -> Placement:
    """Draw the placement of episode ``seed`` (see the module doc for the ranges)."""
    check_scenario(scenario)
    if not routes:
        what = "a lane to the ego's left" if scenario == "cut-in" else "a second lane for the gap acceptance"
        raise ConfigError(
            f"scenario {scenario!r}: the network has no edge of >= {MIN_FIRST_EDGE_M:g} m with two lanes ({what})"
        )
    rng = np.random.default_rng([int(seed), 30])
    route = routes[int(rng.integers(len(routes)))]
    lead_s, brake_s = 1.0, float(trigger.brake_time_s)
    present_s = lead_s + brake_s
    distance = float(trigger.distance_m + trigger.noise_sigma_m * rng.standard_normal())
    length_m = 4.6  # the scenario vehicles' length (CAR_TYPES "car")
    if scenario == "gap-acceptance":
        ego_speed = float(rng.uniform(6.0, 8.0))
        target_speed = 13.0
        gap_at_present = float(rng.uniform(20.0, 30.0))
        ego_pos = float(rng.uniform(85.0, 95.0))
        # centre offset at the present = bumper gap + a length; the target closes in at the speed difference
        target_pos = ego_pos - (gap_at_present + length_m) - (target_speed - ego_speed) * present_s
        desired_lane = 1
    else:
        ego_speed = float(rng.uniform(10.0, 12.0))
        target_speed = ego_speed
        ahead = float(rng.uniform(12.0, 20.0))
        ego_pos = float(rng.uniform(30.0, 40.0))
        target_pos = ego_pos + ahead
        desired_lane = 0
    v0 = max(target_speed, trigger.min_speed_mps)
    # at the start of braking the attacker is (distance - v0 t'/2 ... ) behind: it travels v0 t'/2 while
    # braking, the target v0 t': so distance - v0 t' / 2 behind the target, centre to centre
    attacker_pos = target_pos - (distance - v0 * brake_s / 2.0)
    if attacker_pos < 1.0:
        raise ConfigError(
            f"placement of episode {seed}: the attacker would start before the edge ({attacker_pos:.1f} m)"
        )
    return Placement(
        scenario=scenario,
        route=route,
        ego_pos_m=round(ego_pos, 3),
        ego_speed_mps=round(ego_speed, 3),
        ego_desired_lane=desired_lane,
        target_pos_m=round(target_pos, 3),
        target_speed_mps=round(target_speed, 3),
        attacker_pos_m=round(attacker_pos, 3),
        trigger_distance_m=round(distance, 4),
        lead_s=lead_s,
        brake_time_s=brake_s,
    )
