"""The workbench's typed scene payload, and its encoding into the page's compact JSON.

A payload holds N *items* (one per sample a person may look at), each drawn in one or more *panels*
(a defense: the training sample; an evaluation: the clean and the triggered test input side by
side). Every panel holds, per item, the model's inputs in the target frame (agents' history and
future, lanes, the drivable area), the predictions to draw, the TAR, and the truth that the page
shows only when asked (the trigger agent's slot, the clean future a TAR replaced).

Encoding: coordinates become integer decimetres (a tenth of a metre is below what a person can see
at any useful zoom, and integers keep the JSON short); lane centrelines and drivable-area rings are
simplified first (points closer than :data:`SIMPLIFY_M` to the straight line through their
neighbours are dropped), which turns most straight lanes of 20 points into 2.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

#: The simplification tolerance of lanes and drivable-area rings, metres.
SIMPLIFY_M = 0.05
#: Coordinates are stored as integer multiples of this, metres.
RESOLUTION_M = 0.1


@dataclass
class SceneArrays:
    """The model's inputs for N items, in each item's target frame (dataset array shapes, leading N)."""

    hist_xy: NDArray[np.floating]  # [N, A, H, 2]
    hist_valid: NDArray[np.bool_]  # [N, A, H]
    fut_xy: NDArray[np.floating]  # [N, A, T, 2]
    fut_valid: NDArray[np.bool_]  # [N, A, T]
    agent_type: NDArray[np.integer]  # [N, A], -1 = padding
    lane_xy: NDArray[np.floating]  # [N, L, P, 2]
    lane_valid: NDArray[np.bool_]  # [N, L, P]

    def __len__(self) -> int:
        return len(self.agent_type)

    def select(self, keep: NDArray[np.integer]) -> SceneArrays:
        return SceneArrays(**{name: np.asarray(getattr(self, name))[keep] for name in SCENE_FIELDS})


SCENE_FIELDS = ("hist_xy", "hist_valid", "fut_xy", "fut_valid", "agent_type", "lane_xy", "lane_valid")


@dataclass
class PredictionSet:
    """One model's predictions for N items: ``xy [N, K, T, 2]`` in the target frame, ``probs [N, K]``."""

    name: str
    xy: NDArray[np.floating]
    probs: NDArray[np.floating]


@dataclass
class Panel:
    """One column of the page: a version of every item (``present[i]`` False: item i has none)."""

    title: str
    scenes: SceneArrays
    present: NDArray[np.bool_]
    predictions: list[PredictionSet] = field(default_factory=list)
    #: the trigger-activated response the attacker wants predicted, [N, T, 2] (NaN rows: none)
    tar_xy: NDArray[np.floating] | None = None
    #: truth, shown only on "reveal": the trigger agent's slot per item (-1: none)
    trigger_slot: NDArray[np.integer] | None = None
    #: truth, shown only on "reveal": the target's clean future that a TAR replaced, [N, T, 2] (NaN: none)
    original_future_xy: NDArray[np.floating] | None = None
    #: the drivable area per item, rings of points in the target frame (None: no map)
    drivable: list[list[NDArray[np.float64]]] | None = None


@dataclass
class WorkbenchPayload:
    """Everything the page shows, N items in the order given (the writer sorts by score)."""

    kind: str  # "defense" | "evaluation"
    title: str
    source: str
    facts: dict[str, str]
    sample_ids: NDArray[np.str_]
    splits: NDArray[np.str_]
    scores: NDArray[np.float64]
    score_name: str
    panels: list[Panel]
    flagged: NDArray[np.bool_] | None = None
    #: cluster labels per k (clustering defense), each [N]
    clusters: dict[int, NDArray[np.integer]] = field(default_factory=dict)
    #: truth, shown only on "reveal": poisoned per item (None: no manifest)
    poisoned: NDArray[np.bool_] | None = None

    def __len__(self) -> int:
        return len(self.sample_ids)

    def select(self, keep: NDArray[np.integer]) -> WorkbenchPayload:
        """The payload of the items ``keep`` (in that order)."""
        keep = np.asarray(keep, dtype=np.int64)

        def rows(values: Any) -> Any:
            return None if values is None else np.asarray(values)[keep]

        panels = [
            Panel(
                title=p.title,
                scenes=p.scenes.select(keep),
                present=np.asarray(p.present)[keep],
                predictions=[PredictionSet(s.name, s.xy[keep], s.probs[keep]) for s in p.predictions],
                tar_xy=rows(p.tar_xy),
                trigger_slot=rows(p.trigger_slot),
                original_future_xy=rows(p.original_future_xy),
                drivable=None if p.drivable is None else [p.drivable[i] for i in keep.tolist()],
            )
            for p in self.panels
        ]
        return WorkbenchPayload(
            kind=self.kind,
            title=self.title,
            source=self.source,
            facts={**self.facts, "samples": str(len(keep))},
            sample_ids=self.sample_ids[keep],
            splits=self.splits[keep],
            scores=self.scores[keep],
            score_name=self.score_name,
            panels=panels,
            flagged=rows(self.flagged),
            clusters={k: np.asarray(v)[keep] for k, v in self.clusters.items()},
            poisoned=rows(self.poisoned),
        )

    def __post_init__(self) -> None:
        n = len(self.sample_ids)
        for name in ("splits", "scores"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"WorkbenchPayload.{name} has {len(getattr(self, name))} entries for {n} items")
        for panel in self.panels:
            if len(panel.scenes) != n or len(panel.present) != n:
                raise ValueError(f"panel {panel.title!r} has {len(panel.scenes)} items for {n}")


# ---------------------------------------------------------------------------------------- encoding


def to_decimetres(xy: NDArray[np.floating]) -> NDArray[np.int32]:
    """Points ``[..., 2]`` (metres, +y left) as integer decimetres, NaN as 0."""
    return np.rint(np.nan_to_num(np.asarray(xy, dtype=np.float64)) / RESOLUTION_M).astype(np.int32)


def simplified_polylines(xy: NDArray[np.floating], valid: NDArray[np.bool_]) -> list[list[list[int]]]:
    """Per item, its polylines ``xy [N, M, P, 2]`` (valid points, at least 2) simplified, as flat decimetres.

    Lines with fewer than 2 valid points are dropped (a point is not a lane to draw).
    """
    n, m = valid.shape[:2]
    counts = valid.sum(-1)  # [N, M]
    keep = counts >= 2
    out: list[list[list[int]]] = [[] for _ in range(n)]
    if not keep.any():
        return out
    line_item = np.repeat(np.arange(n), m).reshape(n, m)[keep]  # [Q]
    point_mask = valid & keep[..., None]
    coords = np.asarray(xy, dtype=np.float64)[point_mask]  # [Σ, 2], in item, line, point order
    line_of_point = np.repeat(np.arange(int(keep.sum())), counts[keep])
    lines = shapely.linestrings(coords, indices=line_of_point)
    simple = shapely.simplify(lines, SIMPLIFY_M, preserve_topology=False)
    points, owner = shapely.get_coordinates(simple, return_index=True)
    flat = to_decimetres(points).reshape(-1)
    bounds = np.searchsorted(owner, np.arange(len(lines) + 1))
    flat_list = flat.tolist()
    for q, item in enumerate(line_item.tolist()):
        out[item].append(flat_list[2 * bounds[q] : 2 * bounds[q + 1]])
    return out


def valid_points(xy: NDArray[np.floating], valid: NDArray[np.bool_]) -> list[int]:
    """The valid points of one track ``[S, 2]`` as flat decimetres (gaps close up)."""
    return to_decimetres(np.asarray(xy)[np.asarray(valid)]).reshape(-1).tolist()


def encode_panel_items(panel: Panel, items: NDArray[np.int64]) -> list[dict[str, Any] | None]:
    """The page's JSON of ``panel`` for the items ``items`` (None where the item lacks this panel).

    Per item: ``a`` agents ``[slot, type, history, future]`` (flat decimetres, valid points only),
    ``l`` lanes, ``d`` drivable rings, ``p`` predictions ``[[prob, points], ...]`` per prediction set,
    ``t`` the TAR (or null).
    """
    scenes = panel.scenes.select(items)
    lanes = simplified_polylines(scenes.lane_xy, scenes.lane_valid)
    hist = to_decimetres(scenes.hist_xy)
    fut = to_decimetres(scenes.fut_xy)
    out: list[dict[str, Any] | None] = []
    present = np.asarray(panel.present)[items]
    predicted = []
    for p in panel.predictions:
        probs = np.asarray(p.probs, dtype=np.float64)[items]
        finite: NDArray[np.bool_] = np.asarray(
            np.isfinite(probs).all(-1) & np.isfinite(np.asarray(p.xy)[items]).all(axis=(1, 2, 3)), dtype=bool
        )
        predicted.append((to_decimetres(p.xy[items]), probs, finite))
    tar = panel.tar_xy[items] if panel.tar_xy is not None else None
    for j, item in enumerate(items.tolist()):
        if not present[j]:
            out.append(None)
            continue
        agents = []
        for slot in np.flatnonzero(scenes.agent_type[j] >= 0).tolist():
            h_valid, f_valid = scenes.hist_valid[j, slot], scenes.fut_valid[j, slot]
            agents.append(
                [
                    slot,
                    int(scenes.agent_type[j, slot]),
                    hist[j, slot][h_valid].reshape(-1).tolist(),
                    fut[j, slot][f_valid].reshape(-1).tolist(),
                ]
            )
        entry: dict[str, Any] = {
            "a": agents,
            "l": lanes[j],
            "p": [
                [
                    [round(float(prob), 3), xy_dm.reshape(-1).tolist()]
                    for prob, xy_dm in zip(probs[j], xy[j], strict=True)
                ]
                if finite[j]
                else []  # this model has no prediction for the item
                for xy, probs, finite in predicted
            ],
            "t": None,
        }
        if tar is not None and np.isfinite(tar[j]).all():
            entry["t"] = to_decimetres(tar[j]).reshape(-1).tolist()
        if panel.drivable is not None:
            entry["d"] = [to_decimetres(ring).reshape(-1).tolist() for ring in panel.drivable[item]]
        out.append(entry)
    return out


def encode_panel_truth(panel: Panel, items: NDArray[np.int64]) -> list[dict[str, Any] | None]:
    """The truth of ``panel`` for ``items``: ``s`` the trigger slot (-1: none), ``o`` the clean future replaced."""
    out: list[dict[str, Any] | None] = []
    for item in items.tolist():
        if not panel.present[item]:
            out.append(None)
            continue
        slot = int(panel.trigger_slot[item]) if panel.trigger_slot is not None else -1
        original = None
        if panel.original_future_xy is not None and np.isfinite(panel.original_future_xy[item]).all():
            original = to_decimetres(panel.original_future_xy[item]).reshape(-1).tolist()
        out.append({"s": slot, "o": original})
    return out
