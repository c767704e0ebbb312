"""Score any :class:`~trajbackdoor.defenses.base.DefenseReport` against the attack's manifest.

The same figures for every defense:

- ``precision`` / ``recall`` / ``f1`` of the flagged set (poisoned = the manifest's rows that lie in
  the examined rows);
- ``auroc`` of the suspicion scores (ties count one half; NaN scores rank as least suspicious);
- the inspection curve: a defender inspects samples in decreasing score order; after inspecting a
  share x of the samples it has found a share y of the poisoned ones. Samples with equal scores are
  inspected in random order, so inside a tie group the curve is the straight line between the
  group's ends (the expectation over orders), which makes the curve independent of row order.
  ``inspected_share_for_recall`` reads the curve at recall 0.5, 0.9, 0.99 and 1.0.

Undefined figures (no poisoned sample, nothing flagged, ...) are NaN, never a made-up number.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from scipy.stats import rankdata

from trajbackdoor.defenses.base import DefenseReport, poisoned_rows

#: Recall levels at which the inspection curve is read.
RECALL_LEVELS = (0.5, 0.9, 0.99, 1.0)


@dataclass
class DefenseEvaluation:
    """A report scored against the truth."""

    n_samples: int
    n_poisoned: int
    n_flagged: int
    true_positives: int
    precision: float
    recall: float
    f1: float
    auroc: float
    #: share of samples inspected (x) and share of poisoned samples found (y), from (0, 0) to (1, 1)
    curve_inspected: NDArray[np.float64] = field(repr=False)
    curve_found: NDArray[np.float64] = field(repr=False)
    inspected_share_for_recall: dict[str, float] = field(default_factory=dict)
    #: area under the inspection curve (1 = all poisoned first, 0.5 = random order)
    inspection_auc: float = float("nan")

    def to_json(self, max_curve_points: int = 201) -> dict[str, Any]:
        """JSON-able figures; the curve thinned to at most ``max_curve_points`` (exact at kept points)."""
        keep = _thin(len(self.curve_inspected), max_curve_points)
        return {
            "n_samples": self.n_samples,
            "n_poisoned": self.n_poisoned,
            "n_flagged": self.n_flagged,
            "true_positives": self.true_positives,
            "precision": _nan_to_none(self.precision),
            "recall": _nan_to_none(self.recall),
            "f1": _nan_to_none(self.f1),
            "auroc": _nan_to_none(self.auroc),
            "inspection_auc": _nan_to_none(self.inspection_auc),
            "inspected_share_for_recall": {k: _nan_to_none(v) for k, v in self.inspected_share_for_recall.items()},
            "inspection_curve": {
                "inspected_share": self.curve_inspected[keep].round(6).tolist(),
                "found_share": self.curve_found[keep].round(6).tolist(),
            },
        }

    def curve_table(self) -> pd.DataFrame:
        return pd.DataFrame({"inspected_share": self.curve_inspected, "found_share": self.curve_found})


def evaluate_report(report: DefenseReport, manifest: pd.DataFrame | None) -> DefenseEvaluation:
    """Precision, recall and F1 of ``report.flagged``, AUROC of ``report.scores``, the inspection curve."""
    return evaluate_scores(
        np.asarray(report.rows, dtype=np.int64),
        np.asarray(report.scores, dtype=np.float64),
        np.asarray(report.flagged, dtype=bool),
        poisoned_rows(manifest),
    )


def evaluate_scores(
    rows: NDArray[np.int64],
    scores: NDArray[np.float64],
    flagged: NDArray[np.bool_],
    poisoned: NDArray[np.int64],
) -> DefenseEvaluation:
    """The figures of :func:`evaluate_report` from plain arrays (``poisoned``: the poisoned rows)."""
    truth = np.isin(rows, poisoned)
    n, n_pos = len(rows), int(truth.sum())
    n_flagged = int(flagged.sum())
    tp = int((flagged & truth).sum())
    precision = tp / n_flagged if n_flagged else float("nan")
    recall = tp / n_pos if n_pos else float("nan")
    f1 = (
        2 * precision * recall / (precision + recall)
        if n_flagged and n_pos and (precision + recall) > 0
        else (0.0 if n_flagged and n_pos else float("nan"))
    )
    # NaN = not judged: ranks below every judged sample
    ranked = np.where(np.isnan(scores), -np.inf, scores)
    x, y = inspection_curve(ranked, truth)
    return DefenseEvaluation(
        n_samples=n,
        n_poisoned=n_pos,
        n_flagged=n_flagged,
        true_positives=tp,
        precision=precision,
        recall=recall,
        f1=f1,
        auroc=auroc(ranked, truth),
        curve_inspected=x,
        curve_found=y,
        inspected_share_for_recall={f"{level:g}": _inspected_for(x, y, level) for level in RECALL_LEVELS},
        inspection_auc=float(np.trapezoid(y, x)) if n_pos and n else float("nan"),
    )


def auroc(scores: NDArray[np.float64], truth: NDArray[np.bool_]) -> float:
    """Area under the ROC curve (Mann-Whitney U with average ranks for ties); NaN with one class only."""
    n_pos = int(truth.sum())
    n_neg = len(truth) - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(scores, method="average")
    u = ranks[truth].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def inspection_curve(
    scores: NDArray[np.float64], truth: NDArray[np.bool_]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Share inspected vs share of positives found, inspecting in decreasing score order.

    Returns the curve's vertices: (0, 0), then the end of each group of equal scores; between
    vertices the expected curve under a random order inside the group is linear.
    """
    n = len(scores)
    n_pos = int(truth.sum())
    if n == 0:
        return np.array([0.0, 1.0]), np.array([0.0, 1.0 if n_pos else 0.0])
    order = np.argsort(-scores, kind="stable")
    sorted_scores = scores[order]
    found = np.cumsum(truth[order])
    group_end = np.flatnonzero(np.append(sorted_scores[1:] != sorted_scores[:-1], True))
    x = np.concatenate([[0.0], (group_end + 1) / n])
    y = np.concatenate([[0.0], found[group_end] / n_pos]) if n_pos else np.zeros(len(group_end) + 1)
    return x, y


def _inspected_for(x: NDArray[np.float64], y: NDArray[np.float64], level: float) -> float:
    """The least inspected share at which the (piecewise linear) curve reaches recall ``level``."""
    if y[-1] <= 0:
        return float("nan")
    target = level - 1e-12
    i = int(np.argmax(y >= target))
    if i == 0:
        return 0.0
    x0, x1, y0, y1 = x[i - 1], x[i], y[i - 1], y[i]
    return float(x0 + (x1 - x0) * (target - y0) / (y1 - y0)) if y1 > y0 else float(x1)


def _thin(n: int, max_points: int) -> NDArray[np.int64]:
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(np.int64))


def _nan_to_none(value: float) -> float | None:
    return None if value is None or not np.isfinite(value) else float(value)
