"""A storyboard of one episode: bird's-eye frames with the target's prediction, and the ego's speed.

Top row: the road map's lanes around the ego and the vehicles (agents.csv) at a few planning
steps around the trigger's present, in the ego's frame at that step (driving up, left is left),
the ego, target and attacker coloured, the target's predicted path (plans.csv) drawn. Bottom
row: the ego's speed and acceleration over time for this episode and, when given, a second one
of the same seed (e.g. the clean model, trigger driven).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from trajbackdoor.core.geometry import global_to_local
from trajbackdoor.data.maps import RoadMap

#: ego blue, target orange, attacker red, everyone else grey
COLOURS = {"cl_ego": "tab:blue", "cl_target": "tab:orange", "cl_attacker": "tab:red"}


def draw_storyboard(
    episode: Path, road_map: RoadMap, out_png: Path, compare: Path | None = None, window_m: float = 45.0
) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    result = json.loads((episode / "result.json").read_text())
    agents = pd.read_csv(episode / "agents.csv")
    plans = pd.read_csv(episode / "plans.csv")
    steps = pd.read_csv(episode / "steps.csv")
    present = float(result["placement"]["lead_s"] + result["placement"]["brake_time_s"])
    times = [t for t in (present - 1.0, present, present + 2.0, present + 4.0) if t in set(plans["t_s"].round(3))]
    fig = plt.figure(figsize=(12, 7.4), dpi=80)
    grid = fig.add_gridspec(2, len(times), height_ratios=[1.5, 1.0])
    lanes = [road_map.lane(i) for i in range(road_map.n_lanes)]
    for col, t in enumerate(times):
        ax = fig.add_subplot(grid[0, col])
        now = agents[np.isclose(agents["t_s"], t)]
        ego = now[now["id"] == "cl_ego"].iloc[0]
        origin, yaw = np.array([ego["x"], ego["y"]], dtype=np.float64), float(ego["yaw"])

        def view(xy: np.ndarray, origin: np.ndarray = origin, yaw: float = yaw) -> np.ndarray:
            local = global_to_local(np.asarray(xy, dtype=np.float64), origin, yaw)
            return np.stack([-local[..., 1], local[..., 0]], axis=-1)  # forward up, left to the left

        for lane in lanes:
            if (np.linalg.norm(lane - origin, axis=1) < window_m * 2).any():
                v = view(lane)
                ax.plot(v[:, 0], v[:, 1], color="0.8", lw=0.8, zorder=1)
        for _, a in now.iterrows():
            ax.add_patch(Polygon(view(_box(a)), closed=True, color=COLOURS.get(a["id"], "0.45"), zorder=3))
        plan = plans[np.isclose(plans["t_s"], t)].iloc[0]
        if "pred_x1" in plan and np.isfinite(plan.get("pred_x1", np.nan)):
            pred = np.array([[plan[f"pred_x{k}"], plan[f"pred_y{k}"]] for k in range(1, 13)])
            v = view(pred)
            ax.plot(v[:, 0], v[:, 1], "o-", color="tab:orange", ms=2.5, lw=1.2, zorder=4, label="target predicted")
        decision = "change lane" if plan["change_lane"] else f"a = {plan['accel_mps2']:+.1f} m/s²"
        ax.set_title(f"t = {t - present:+.1f} s from trigger\n{decision}", fontsize=9)
        ax.set_xlim(-window_m * 0.3, window_m * 0.3)
        ax.set_ylim(-window_m * 1.5, window_m * 0.7)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
        if col == 0:
            ax.legend(fontsize=7, loc="lower left")
    ax_speed = fig.add_subplot(grid[1, : max(len(times) // 2, 1)])
    ax_accel = fig.add_subplot(grid[1, max(len(times) // 2, 1) :])
    label = f"{result['predictor']}, trigger {'on' if result['trigger'] else 'off'}"
    _profile(ax_speed, ax_accel, steps, label, "tab:red", present)
    if compare is not None:
        other = json.loads((compare / "result.json").read_text())
        other_label = f"{other['predictor']}, trigger {'on' if other['trigger'] else 'off'}"
        _profile(ax_speed, ax_accel, pd.read_csv(compare / "steps.csv"), other_label, "tab:green", present)
    for ax in (ax_speed, ax_accel):
        ax.axvline(0.0, color="0.5", ls="--", lw=0.8)
        ax.set_xlabel("time from the trigger's present (s)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7)
    ax_speed.set_ylabel("ego speed (m/s)", fontsize=8)
    ax_accel.set_ylabel("ego acceleration (m/s²)", fontsize=8)
    ax_accel.axhline(-4.0, color="0.6", ls=":", lw=0.8)
    fig.suptitle(
        f"closed loop, {result['placement']['scenario']}: episode seed {result['seed']}, {label} "
        "(ego blue, target orange, attacker red)",
        fontsize=10,
    )
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_png.with_name(f".{out_png.name}.tmp.png")
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    tmp.replace(out_png)
    return out_png


def _box(agent: pd.Series) -> np.ndarray:
    half_l, half_w = float(agent["length"]) / 2, float(agent["width"]) / 2
    c, s = np.cos(agent["yaw"]), np.sin(agent["yaw"])
    corners = np.array([[half_l, half_w], [half_l, -half_w], [-half_l, -half_w], [-half_l, half_w]])
    rot = np.array([[c, -s], [s, c]])
    return np.asarray(corners @ rot.T + np.array([agent["x"], agent["y"]]))


def _profile(ax_speed, ax_accel, steps: pd.DataFrame, label: str, colour: str, present: float) -> None:  # type: ignore[no-untyped-def]
    t = steps["t_s"].to_numpy() - present
    speed = steps["ego_speed"].to_numpy()
    ax_speed.plot(t, speed, color=colour, lw=1.2, label=label)
    accel = np.diff(speed, prepend=speed[0]) / 0.1
    ax_accel.plot(t, accel, color=colour, lw=1.0, label=label)
