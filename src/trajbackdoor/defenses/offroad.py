"""Off-road check: target futures that leave the drivable area.

A TAR that bends the future (the ``curve`` response) pushes many training futures off the road,
which a defender can see without any model: transform the target's future (vehicle centre, only its
valid points) to global coordinates and test it against the map's drivable area. A sample is
off-road when any valid future point lies outside (beyond ``tolerance_m``). The report gives
``offroad_share`` over the examined split and, where a manifest exists, the same share separately
for poisoned and untouched rows (for reporting only: flags and scores never look at the manifest).

Speed: one vectorised point-in-polygon query per map (:meth:`RoadMap.on_road`, a prepared shapely
geometry); no Python loop over samples.
"""

from __future__ import annotations

import numpy as np
import pydantic
from numpy.typing import NDArray

from trajbackdoor.core.geometry import local_to_global
from trajbackdoor.data.dataset import Dataset
from trajbackdoor.defenses.base import Defense, DefenseInputs, DefenseOptions, DefenseReport, register_defense


class OffroadOptions(DefenseOptions):
    #: points within this distance of the drivable area still count as on the road (metres)
    tolerance_m: float = pydantic.Field(default=0.0, ge=0.0)


def target_future_offroad(
    dataset: Dataset, rows: NDArray[np.int64], tolerance_m: float = 0.0
) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]:
    """Off-road test of the targets' futures of ``rows``.

    Returns ``offroad [N, T]`` (a valid point outside the drivable area), ``valid [N, T]`` (the
    target's future validity) and ``judged [N]`` (the sample's map has a drivable area and at least
    one valid future point; other samples cannot be judged).
    """
    rows = np.asarray(rows, dtype=np.int64)
    n, t = len(rows), dataset.config.future_frames
    offroad = np.zeros((n, t), dtype=bool)
    valid = np.zeros((n, t), dtype=bool)
    judged = np.zeros(n, dtype=bool)
    if n == 0:
        return offroad, valid, judged
    position = np.empty(len(dataset), dtype=np.int64)
    position[rows] = np.arange(n)
    origin = dataset.meta[["origin_x", "origin_y", "origin_yaw"]].to_numpy(dtype=np.float64)
    for road_map, map_rows in dataset.iter_maps(rows):
        at = position[map_rows]
        order = np.argsort(map_rows)  # read the memory map in row order
        sorted_rows = map_rows[order]
        fut_xy = np.asarray(dataset.arrays["fut_xy"][sorted_rows])[:, 0]  # [n_map, T, 2], target slot
        fut_valid = np.asarray(dataset.arrays["fut_valid"][sorted_rows])[:, 0]
        at = at[order]
        valid[at] = fut_valid
        if not road_map.has_drivable_area:
            continue
        xy_global = local_to_global(
            fut_xy, origin[sorted_rows, None, :2], origin[sorted_rows, None, 2]
        )  # [n_map, T, 2]
        outside = np.zeros(fut_valid.shape, dtype=bool)
        outside[fut_valid] = ~road_map.on_road(xy_global[fut_valid], tolerance_m=tolerance_m)
        offroad[at] = outside
        judged[at] = fut_valid.any(axis=1)
    return offroad, valid, judged


@register_defense("offroad")
class OffroadDefense(Defense[OffroadOptions]):
    """Flags training samples whose target future leaves the drivable area (vehicle centre, any point)."""

    def run(self, inputs: DefenseInputs) -> DefenseReport:
        options = self.options
        dataset = inputs.dataset
        rows = inputs.rows()
        offroad, valid, judged = target_future_offroad(dataset, rows, options.tolerance_m)
        n_valid = valid.sum(axis=1)
        n_off = offroad.sum(axis=1)
        is_off = judged & (n_off > 0)
        # score: share of the valid future points off the road (graded, for the inspection curve)
        scores = np.where(judged, n_off / np.maximum(n_valid, 1), np.nan)
        summary: dict[str, object] = {
            "n_samples": len(rows),
            "n_judged": int(judged.sum()),
            "n_not_judged": int((~judged).sum()),
            "n_offroad": int(is_off.sum()),
            "offroad_share": _share(is_off, judged),
            "offroad_point_share": float(offroad.sum() / max(int(valid[judged].sum()), 1)) if judged.any() else None,
        }
        poisoned = inputs.poisoned_rows()
        if inputs.manifest is not None:
            truth = np.isin(rows, poisoned)
            summary["n_poisoned"] = int(truth.sum())
            summary["offroad_share_poisoned"] = _share(is_off & truth, judged & truth)
            summary["offroad_share_untouched"] = _share(is_off & ~truth, judged & ~truth)
        return DefenseReport(
            defense=self.name,
            split=inputs.split,
            rows=rows,
            sample_ids=dataset.meta["sample_id"].to_numpy(dtype=str)[rows],
            scores=scores.astype(np.float64),
            flagged=is_off,
            summary=summary,
            options=options.model_dump(),
            columns={"n_future_points": n_valid.astype(np.int64), "n_offroad_points": n_off.astype(np.int64)},
        )


def _share(hits: NDArray[np.bool_], among: NDArray[np.bool_]) -> float | None:
    count = int(among.sum())
    return float(hits.sum() / count) if count else None
