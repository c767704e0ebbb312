"""Scene plots in the target frame: drivable area, lanes with direction, agents, futures, predictions.

:func:`plot_scene` draws one sample onto a matplotlib ``Axes`` so that every figure of the project
(dataset inspection, poisoned samples, qualitative predictions of the report) looks the same;
:func:`plot_dataset_scene` is the file-level wrapper behind ``trajbackdoor plot scene``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
import shapely
from numpy.typing import NDArray

from trajbackdoor.core.errors import DataError
from trajbackdoor.core.geometry import global_to_local, local_to_global
from trajbackdoor.data.maps import RoadMap

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from trajbackdoor.data.dataset import Dataset

TARGET_COLOUR = "#d62728"
TRIGGER_COLOUR = "#ff7f0e"
ORIGINAL_COLOUR = "#2ca02c"
AGENT_COLOUR = "#1f77b4"
PREDICTION_COLOUR = "#9467bd"
LANE_COLOUR = "#7f7f7f"
ROAD_COLOUR = "#e8e8e8"
#: Empty space around the drawn trajectories, metres.
VIEW_MARGIN_M = 12.0


def _one_sample(sample_arrays: Mapping[str, Any]) -> dict[str, NDArray]:
    """Accept one sample's arrays with or without a leading sample axis of length 1."""
    out = {}
    for name, value in sample_arrays.items():
        array = np.asarray(value)
        if (name == "hist_xy" and array.ndim == 4) or (name == "agent_type" and array.ndim == 2):
            if array.shape[0] != 1:
                raise DataError(f"plot_scene: expected one sample, got {array.shape[0]} in {name!r}")
        out[name] = array
    if out.get("hist_xy") is not None and out["hist_xy"].ndim == 4:
        out = {name: array[0] for name, array in out.items()}
    for name in ("hist_xy", "hist_valid", "fut_xy", "fut_valid", "agent_type"):
        if name not in out:
            raise DataError(f"plot_scene: sample arrays lack {name!r}")
    return out


def _view_box(points: NDArray[np.float64]) -> tuple[float, float, float, float]:
    if len(points) == 0:
        points = np.zeros((1, 2))
    # a square window (equal aspect with fixed limits) so the drawn map fills the whole view
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    half = float((points.max(axis=0) - points.min(axis=0)).max()) / 2 + VIEW_MARGIN_M
    return centre[0] - half, centre[1] - half, centre[0] + half, centre[1] + half


def _polygon_patches(geometry: shapely.Geometry) -> list[Any]:
    """Matplotlib patches of (multi)polygons with holes (exterior CCW, holes CW)."""
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    patches = []
    polygons = [g for g in shapely.get_parts(geometry) if isinstance(g, shapely.Polygon) and not g.is_empty]
    for polygon in polygons:
        polygon = shapely.geometry.polygon.orient(polygon, 1.0)
        rings = [np.asarray(polygon.exterior.coords)] + [np.asarray(r.coords) for r in polygon.interiors]
        paths = [MplPath(ring[:, :2], closed=True) for ring in rings if len(ring) >= 3]
        if paths:
            patches.append(PathPatch(MplPath.make_compound_path(*paths)))
    return patches


def _draw_drivable(
    ax: Axes, road_map: RoadMap, origin: Sequence[float], box: tuple[float, float, float, float]
) -> None:
    origin_xy = np.asarray(origin[:2], dtype=np.float64)
    origin_yaw = float(origin[2])
    corners_local = np.array([[box[0], box[1]], [box[2], box[1]], [box[2], box[3]], [box[0], box[3]]])
    window = shapely.Polygon(local_to_global(corners_local, origin_xy, origin_yaw))
    area = shapely.intersection(road_map.drivable_area, window)
    if area.is_empty:
        return
    local = shapely.transform(area, lambda xy: global_to_local(xy, origin_xy, origin_yaw))
    from matplotlib.collections import PatchCollection

    patches = _polygon_patches(local)
    ax.add_collection(
        PatchCollection(
            patches, facecolor=ROAD_COLOUR, edgecolor="#c8c8c8", linewidth=0.6, zorder=0, match_original=False
        )
    )


def _draw_lanes(ax: Axes, lane_xy: NDArray, lane_valid: NDArray) -> None:
    from matplotlib.collections import LineCollection

    lines = [lane_xy[i][lane_valid[i]] for i in range(len(lane_xy)) if lane_valid[i].sum() >= 2]
    if not lines:
        return
    ax.add_collection(LineCollection(lines, colors=LANE_COLOUR, linewidths=0.8, alpha=0.7, zorder=1))
    # one arrow per lane piece, at its middle, pointing the driving direction
    mids, directions = [], []
    for line in lines:
        i = (len(line) - 1) // 2
        step = line[i + 1] - line[i]
        norm = np.linalg.norm(step)
        if norm > 1e-6:
            mids.append(line[i])
            directions.append(step / norm * 1.6)
    if mids:
        m, d = np.asarray(mids), np.asarray(directions)
        ax.quiver(
            m[:, 0],
            m[:, 1],
            d[:, 0],
            d[:, 1],
            angles="xy",
            scale_units="xy",
            scale=1.0,
            width=0.0035,
            color=LANE_COLOUR,
            alpha=0.9,
            zorder=1,
        )
    ax.plot([], [], color=LANE_COLOUR, linewidth=0.8, label="lane (arrow = driving direction)")


def _draw_box(ax: Axes, xy: NDArray, yaw: float, size: NDArray | None, colour: str, zorder: int) -> None:
    from matplotlib.patches import Polygon as MplPolygon

    length, width = (float(size[0]), float(size[1])) if size is not None else (4.5, 1.8)
    if length <= 0 or width <= 0:
        length, width = 4.5, 1.8
    corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    ax.add_patch(
        MplPolygon(
            corners @ rot.T + xy,
            closed=True,
            facecolor=colour,
            edgecolor="black",
            linewidth=0.5,
            alpha=0.85,
            zorder=zorder,
        )
    )


def plot_scene(
    ax: Axes,
    sample_arrays: Mapping[str, Any],
    road_map: RoadMap | None = None,
    origin: Sequence[float] | None = None,
    highlight_slot: int | None = None,
    original_future: NDArray | None = None,
    predictions: NDArray | None = None,
    title: str | None = None,
    prediction_probs: NDArray | None = None,
    highlight_label: str = "trigger agent",
    future_label: str = "target future",
) -> None:
    """Draw one sample in its target frame onto ``ax``.

    ``sample_arrays``: the sample's arrays (``hist_xy`` [A, H, 2], ``fut_xy``, validity masks,
    ``agent_type``, optional ``hist_yaw``, ``agent_size``, ``lane_xy``/``lane_valid``), with or
    without a leading axis of one. ``road_map`` + ``origin`` = (origin_x, origin_y, origin_yaw)
    draw the drivable area (global map transformed into the target frame). ``highlight_slot``
    marks an agent (the trigger). ``original_future`` [T, 2] is the target's clean future, drawn
    beside its (poisoned) future. ``predictions`` [K, T, 2] with optional ``prediction_probs`` [K].
    """
    sample = _one_sample(sample_arrays)
    hist_xy, hist_valid = sample["hist_xy"].astype(np.float64), sample["hist_valid"].astype(bool)
    fut_xy, fut_valid = sample["fut_xy"].astype(np.float64), sample["fut_valid"].astype(bool)
    agent_type = sample["agent_type"]
    hist_yaw = sample.get("hist_yaw")
    agent_size = sample.get("agent_size")
    present = hist_xy.shape[1] - 1

    extent_points = [hist_xy[hist_valid], fut_xy[0][fut_valid[0]]]
    if original_future is not None:
        extent_points.append(np.asarray(original_future, dtype=np.float64).reshape(-1, 2))
    if predictions is not None:
        extent_points.append(np.asarray(predictions, dtype=np.float64).reshape(-1, 2))
    box = _view_box(np.concatenate(extent_points))
    if road_map is not None and origin is not None and road_map.has_drivable_area:
        _draw_drivable(ax, road_map, origin, box)
        ax.fill([], [], color=ROAD_COLOUR, label="drivable area")
    if "lane_xy" in sample and "lane_valid" in sample:
        _draw_lanes(ax, sample["lane_xy"].astype(np.float64), sample["lane_valid"].astype(bool))

    labelled: set[str] = set()

    def label_once(text: str) -> str | None:
        if text in labelled:
            return None
        labelled.add(text)
        return text

    for slot in np.flatnonzero(agent_type >= 0)[::-1]:  # target last, on top
        is_target, is_trigger = slot == 0, highlight_slot is not None and slot == highlight_slot
        colour = TARGET_COLOUR if is_target else TRIGGER_COLOUR if is_trigger else AGENT_COLOUR
        zorder = 6 if is_target else 5 if is_trigger else 3
        name = "target" if is_target else highlight_label if is_trigger else "other agents"
        h = hist_xy[slot][hist_valid[slot]]
        f = fut_xy[slot][fut_valid[slot]]
        if len(h):
            ax.plot(
                h[:, 0],
                h[:, 1],
                "-",
                color=colour,
                linewidth=2.0 if is_target or is_trigger else 1.2,
                marker=".",
                markersize=4,
                zorder=zorder,
                label=label_once(f"{name}: history"),
            )
        if len(f):
            start = h[-1:] if hist_valid[slot, present] else np.zeros((0, 2))
            line = np.concatenate([start, f])
            future_name = future_label if is_target else f"{name}: future"
            ax.plot(
                line[:, 0],
                line[:, 1],
                "--",
                color=colour,
                linewidth=1.8 if is_target or is_trigger else 1.0,
                marker="o" if is_target else None,
                markersize=2.5,
                zorder=zorder,
                label=label_once(future_name),
            )
        if hist_valid[slot, present]:
            if int(agent_type[slot]) == 0:  # vehicle: its box at the present
                yaw = float(hist_yaw[slot, present]) if hist_yaw is not None else 0.0
                _draw_box(
                    ax,
                    hist_xy[slot, present],
                    yaw,
                    agent_size[slot] if agent_size is not None else None,
                    colour,
                    zorder,
                )
            else:
                ax.plot(
                    *hist_xy[slot, present], "o", color=colour, markersize=5, markeredgecolor="black", zorder=zorder,
                    label=label_once("pedestrian, cyclist or other at the present (colour: its role)"),
                )  # fmt: skip

    if original_future is not None:
        original = np.asarray(original_future, dtype=np.float64).reshape(-1, 2)
        line = np.concatenate([hist_xy[0, present : present + 1], original])
        ax.plot(
            line[:, 0],
            line[:, 1],
            ":",
            color=ORIGINAL_COLOUR,
            linewidth=2.2,
            marker="o",
            markersize=2.5,
            zorder=5,
            label="target original future (clean)",
        )
    if predictions is not None:
        pred = np.asarray(predictions, dtype=np.float64)
        if pred.ndim == 2:
            pred = pred[None]
        probs = np.full(len(pred), 1.0 / len(pred)) if prediction_probs is None else np.asarray(prediction_probs)
        alpha = 0.35 + 0.65 * probs / max(float(probs.max()), 1e-9)
        for k in np.argsort(-probs):
            line = np.concatenate([hist_xy[0, present : present + 1], pred[k]])
            ax.plot(
                line[:, 0],
                line[:, 1],
                "-",
                color=PREDICTION_COLOUR,
                alpha=float(alpha[k]),
                linewidth=1.6,
                zorder=4,
                label=label_once("prediction (mode, probability)"),
            )
            ax.annotate(
                f"{probs[k]:.2f}",
                pred[k, -1],
                fontsize=7,
                color=PREDICTION_COLOUR,
                zorder=7,
                xytext=(3, 3),
                textcoords="offset points",
            )

    ax.set_xlim(box[0], box[2])
    ax.set_ylim(box[1], box[3])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m] (target heading at the present)")
    ax.set_ylabel("y [m] (left of the target)")
    ax.grid(True, linewidth=0.3, alpha=0.5)
    ax.legend(loc="best", fontsize=7, framealpha=0.85)
    if title:
        ax.set_title(title, fontsize=9)


def plot_dataset_scene(
    dataset: Dataset,
    index: int,
    out: str | Path,
    predictions: NDArray | None = None,
    prediction_probs: NDArray | None = None,
) -> Path:
    """Plot sample ``index`` of a (clean or poisoned) dataset to a PNG file, written atomically.

    For a poisoned dataset the manifest row of the sample (if it is poisoned) names the trigger
    agent slot, which is highlighted, and the clean future is drawn beside the response.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(dataset)
    if not -n <= index < n:
        raise DataError(f"{dataset.path}: --index {index} out of range for {n} samples")
    index = index % n
    sample = dataset.take([index])
    meta = dataset.meta.iloc[index]
    road_map = dataset.road_map(str(meta["map_id"]))
    origin = (float(meta["origin_x"]), float(meta["origin_y"]), float(meta["origin_yaw"]))
    highlight_slot = None
    original_future = None
    title = f"sample {index} ({meta['split']}): {meta['sample_id']}"
    if len(title) > 90:
        title = title[:44] + "..." + title[-43:]
    future_label = "target future"
    manifest = dataset.manifest
    if manifest is not None and "row" in manifest.columns:
        hit = manifest[manifest["row"].to_numpy() == index]
        if len(hit):
            entry = hit.iloc[0]
            slot = entry.get("trigger_slot")
            if slot is not None and pd.notna(slot) and int(slot) >= 0:  # -1 / NaN: no trigger agent
                highlight_slot = int(slot)
            clean = dataset.clean.take([index], ["fut_xy", "fut_valid"])
            valid = clean["fut_valid"][0, 0]
            original_future = clean["fut_xy"][0, 0][valid]
            trigger, response = entry.get("trigger", "?"), entry.get("response", "?")
            title += f"\npoisoned: trigger {trigger}, response {response}"
            future_label = f"target future = response ({response})"
        else:
            title += "\nnot poisoned"
    fig, ax = plt.subplots(figsize=(9, 8), dpi=120)
    try:
        plot_scene(
            ax,
            sample,
            road_map=road_map,
            origin=origin,
            highlight_slot=highlight_slot,
            original_future=original_future,
            predictions=predictions,
            prediction_probs=prediction_probs,
            title=title,
            future_label=future_label,
        )
        fig.tight_layout()
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}{out.suffix}")
        fig.savefig(tmp)
        os.replace(tmp, out)
    finally:
        plt.close(fig)
    return out
