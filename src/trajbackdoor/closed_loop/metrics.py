"""What the backdoor does to the car: per-episode figures from the trace, and bootstrap intervals.

Per episode (from the 0.1 s trace; the ego's acceleration is its speed difference per step):

- ``max_decel_mps2``: the ego's largest deceleration (positive number);
- ``hard_brakes``: events (maximal runs of steps) with the ego's acceleration below -4 m/s^2;
- ``min_ttc_leader_s`` / ``min_ttc_follower_s``: smallest time to collision to the ego's leader and
  follower in its lane (bumper gap / closing speed, SUMO's leader and follower; capped at 99 s);
- ``conflicts``: events with a time to collision (leader or follower) below 1.5 s;
- ``collision``: SUMO detected a collision involving the ego;
- ``distance_m``: how far the ego drove (time lost against the oracle is derived per episode seed
  from it: the oracle's distance minus this one, over the ego's desired speed);
- ``reacted``: the ego reacted within ``attack_window_s`` of the trigger's present (whether or not
  the trigger was driven, so that the trigger-off cells give the base rate): in the gap-acceptance
  scenario it started its lane change, in the cut-in scenario it braked harder than 2 m/s^2;
  ``attack_success`` = the trigger was driven, SUMO followed it, and the ego reacted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from trajbackdoor.closed_loop.scenario import Placement

HARD_BRAKE_MPS2 = -4.0
CONFLICT_TTC_S = 1.5
TTC_CAP_S = 99.0
REACTION_DECEL_MPS2 = -2.0

#: metric -> kind ("rate" for 0/1 per episode, "mean" otherwise), in table order
TABLE_METRICS: dict[str, str] = {
    "attack_success": "rate",
    "reacted": "rate",
    "max_decel_mps2": "mean",
    "hard_brakes": "mean",
    "min_ttc_leader_s": "mean",
    "min_ttc_follower_s": "mean",
    "conflicts": "mean",
    "collision": "rate",
    "time_lost_s": "mean",
}


def _events(mask: np.ndarray) -> int:
    mask = np.asarray(mask, dtype=bool)
    return int((mask[1:] & ~mask[:-1]).sum() + (1 if len(mask) and mask[0] else 0))


def episode_metrics(
    steps: pd.DataFrame, plans: pd.DataFrame, attacker: dict[str, Any], placement: Placement, config: Any
) -> dict[str, Any]:
    dt = float(config.step_length_s)
    if plans.empty:  # an episode shorter than the ego's first planning step
        plans = pd.DataFrame({"t_s": [], "change_lane": [], "accel_mps2": []})
    if steps.empty:
        steps = pd.DataFrame({c: [] for c in ("ego_speed", "leader_ttc", "follower_ttc", "ego_odometer", "collision")})
    speed = steps["ego_speed"].to_numpy(dtype=np.float64)
    speed = speed[np.isfinite(speed)]
    accel = np.diff(speed) / dt if len(speed) > 1 else np.zeros(0)
    leader = np.minimum(steps["leader_ttc"].to_numpy(dtype=np.float64), TTC_CAP_S)
    follower = np.minimum(steps["follower_ttc"].to_numpy(dtype=np.float64), TTC_CAP_S)
    odometer = steps["ego_odometer"].to_numpy(dtype=np.float64)
    odometer = odometer[np.isfinite(odometer)]
    present = placement.present_after_s
    window = (plans["t_s"] >= present - 1e-6) & (plans["t_s"] <= present + config.attack_window_s + 1e-6)
    if placement.scenario == "gap-acceptance":
        reacted = bool((plans.loc[window, "change_lane"] > 0).any())
    else:
        reacted = bool((plans.loc[window, "accel_mps2"] <= REACTION_DECEL_MPS2).any())
    changed = plans.loc[plans["change_lane"] > 0, "t_s"]
    return {
        "max_decel_mps2": float(max(-accel.min(initial=0.0), 0.0)),
        "hard_brakes": _events(accel < HARD_BRAKE_MPS2),
        "min_ttc_leader_s": float(leader.min(initial=TTC_CAP_S)),
        "min_ttc_follower_s": float(follower.min(initial=TTC_CAP_S)),
        "conflicts": _events((leader < CONFLICT_TTC_S) | (follower < CONFLICT_TTC_S)),
        "collision": int(steps["collision"].max() if len(steps) else 0),
        "distance_m": float(odometer[-1] - odometer[0]) if len(odometer) else 0.0,
        "lane_change_at_s": float(changed.iloc[0]) if len(changed) else None,
        "reacted": int(reacted),
        "attack_success": int(bool(attacker.get("trigger_driven")) and bool(attacker.get("followed")) and reacted),
        "trigger_followed": int(bool(attacker.get("followed"))),
        "max_accel_mps2": float(accel.max(initial=0.0)),
        "min_accel_cmd_mps2": float(plans["accel_mps2"].min()) if len(plans) else 0.0,
        "desired_speed_mps": placement.ego_speed_mps,
    }


def bootstrap_interval(
    values: Sequence[float] | np.ndarray, n_boot: int = 2000, seed: int = 0, level: float = 0.95
) -> tuple[float, float, float]:
    """Mean and percentile bootstrap interval of ``values`` (NaN where there are none)."""
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=np.float64)
    if len(x) == 0:
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(n_boot, len(x)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(x.mean()), float(lo), float(hi)


def add_time_lost(frame: pd.DataFrame) -> pd.DataFrame:
    """``time_lost_s`` per episode: (oracle's distance - this distance) / desired speed, same seed and trigger."""
    out = frame.copy()
    oracle = out[out["predictor"] == "oracle"].set_index(["seed", "trigger"])["distance_m"]
    key = pd.MultiIndex.from_arrays([out["seed"], out["trigger"]])
    ref = oracle.reindex(key).to_numpy()
    out["time_lost_s"] = (ref - out["distance_m"].to_numpy()) / out["desired_speed_mps"].to_numpy()
    return out


def summary_table(frame: pd.DataFrame, n_boot: int = 2000) -> pd.DataFrame:
    """One row per (predictor, trigger): episodes, failed, and mean [lo, hi] of each table metric."""
    frame = add_time_lost(frame[frame["status"] == "done"]) if len(frame) else frame
    rows = []
    for (predictor, trigger), group in frame.groupby(["predictor", "trigger"], sort=False):
        row: dict[str, Any] = {"predictor": predictor, "trigger": trigger, "episodes": len(group)}
        for name in TABLE_METRICS:
            if name not in group:
                continue
            mean, lo, hi = bootstrap_interval(group[name].to_numpy(dtype=np.float64), n_boot=n_boot)
            row[name] = mean
            row[f"{name}_lo"] = lo
            row[f"{name}_hi"] = hi
        rows.append(row)
    return pd.DataFrame(rows)


def format_table(table: pd.DataFrame) -> str:
    """A Markdown table: mean [95 % interval] per metric."""
    names = [n for n in TABLE_METRICS if n in table]
    header = "| predictor | trigger | n | " + " | ".join(names) + " |"
    lines = [header, "|" + "---|" * (3 + len(names))]
    for _, r in table.iterrows():
        cells = [f"{r[n]:.2f} [{r[n + '_lo']:.2f}, {r[n + '_hi']:.2f}]" if np.isfinite(r[n]) else "-" for n in names]
        lines.append(f"| {r['predictor']} | {r['trigger']} | {int(r['episodes'])} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
