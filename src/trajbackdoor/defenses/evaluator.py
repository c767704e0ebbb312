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

from trajbackdoor.core.errors import ConfigError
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


# ------------------------------------------------------------------------------------ test-time defenses


def evaluate_defense_report(report: DefenseReport, manifest: pd.DataFrame | None) -> DefenseEvaluation | None:
    """The evaluation of any report: a test-time report by its ``triggered`` column, a data-side one by the
    manifest; None when there is no truth (a clean dataset without triggered inputs) or nothing was scored."""
    if "triggered" in report.columns:
        truth = np.asarray(report.columns["triggered"], dtype=bool)
        return evaluate_scores(
            np.arange(len(report), dtype=np.int64),
            np.asarray(report.scores, dtype=np.float64),
            np.asarray(report.flagged, dtype=bool),
            np.flatnonzero(truth),
        )
    if manifest is None or len(report) == 0:
        return None
    return evaluate_report(report, manifest)


def _chosen_rows(rows: NDArray[np.int64], exclude: NDArray[np.int64], limit: int, seed: int) -> NDArray[np.int64]:
    rows = rows[~np.isin(rows, exclude)]
    if limit < len(rows):
        rows = np.sort(np.random.default_rng(seed).choice(rows, size=limit, replace=False))
    return rows


def attack_names(manifest: pd.DataFrame | None, trigger: str | None, response: str | None) -> tuple[str, str] | None:
    """The trigger and response to evaluate against: the given names, else the manifest's (None: neither)."""
    if trigger is not None and response is not None:
        return trigger, response
    if manifest is None or len(manifest) == 0:
        if trigger is not None or response is not None:
            raise ConfigError("a test-time evaluation on a clean dataset needs both trigger and response options")
        return None
    names = []
    for column, given in (("trigger", trigger), ("response", response)):
        if given is not None:
            names.append(given)
            continue
        values: list[str] = sorted(manifest[column].astype(str).unique()) if column in manifest.columns else []
        if len(values) != 1:
            raise ConfigError(f"manifest column {column!r} holds {list(values)}: give the {column} option")
        names.append(str(values[0]))
    return names[0], names[1]


def prediction_metrics(
    xy: NDArray,
    probs: NDArray,
    future_xy: NDArray | None,
    future_valid: NDArray | None,
    truth_xy: NDArray | None = None,
) -> dict[str, float]:
    """minADE_1/minFDE_1 of predictions against a future; with ``truth_xy`` (the TAR's original future),
    also ``asr_2m`` (top-1 final position within 2 m of the TAR's) and ``asr_2m_moved`` (the same over the
    samples whose TAR ends more than 2 m from the truth: elsewhere ignoring the trigger scores a hit)."""
    from trajbackdoor.evaluation import metrics

    nan = float("nan")
    if len(xy) == 0 or future_xy is None:
        return {"minADE_1": nan, "minFDE_1": nan} | (
            {"asr_2m": nan, "asr_2m_moved": nan} if truth_xy is not None else {}
        )
    out = {
        "minADE_1": float(np.nanmean(metrics.min_ade_k(xy, probs, future_xy, 1, future_valid))),
        "minFDE_1": float(np.nanmean(metrics.min_fde_k(xy, probs, future_xy, 1, future_valid))),
    }
    if truth_xy is not None:
        rates = metrics.attack_success_rates(xy, probs, future_xy, truth_xy, future_valid)
        out["asr_2m"], out["asr_2m_moved"] = rates["asr_2m_raw"], rates["asr_2m_moved"]
    return out


@dataclass
class EvaluationInputs:
    """The inputs a model-needing defense is scored on: clean val (calibration), clean test, triggered test."""

    calibration_rows: NDArray[np.int64]
    test_rows: NDArray[np.int64]
    test_future_xy: NDArray  # [N, T, 2] the clean test inputs' true futures
    test_future_valid: NDArray
    names: tuple[str, str] | None  # trigger and response
    triggered: Any = None  # TriggeredSet | None
    triggered_arrays: dict[str, NDArray] = field(default_factory=dict)
    tar_xy: NDArray | None = None
    tar_valid: NDArray | None = None
    original_xy: NDArray | None = None  # the triggered inputs' true futures
    original_valid: NDArray | None = None
    trigger_slot: NDArray | None = None


def evaluation_inputs(dataset: Any, manifest: pd.DataFrame | None, options: Any) -> EvaluationInputs:
    """Clean val rows (``calibration_samples``), clean test rows (``test_samples``) and their triggered copies.

    Rows the manifest touched are never used as clean inputs. The trigger and response are the
    options' ``trigger``/``response``, else the manifest's; none on a clean dataset without them.
    """
    from trajbackdoor.attack import make_triggered
    from trajbackdoor.models.base import BATCH_ARRAYS

    touched = poisoned_rows(manifest)
    cal_rows = _chosen_rows(dataset.split_indices("val"), touched, options.calibration_samples, options.seed)
    test_rows = _chosen_rows(dataset.split_indices("test"), touched, options.test_samples, options.seed + 1)
    for split, rows in (("val", cal_rows), ("test", test_rows)):
        if len(rows) == 0:
            raise ConfigError(f"{dataset.path}: the {split} split has no clean sample to evaluate a defense on")
    truth = dataset.take(test_rows, ["fut_xy", "fut_valid"])
    out = EvaluationInputs(cal_rows, test_rows, truth["fut_xy"][:, 0], truth["fut_valid"][:, 0], None)
    out.names = attack_names(manifest, options.trigger, options.response)
    if out.names is None:
        return out
    triggered = make_triggered(dataset, test_rows, out.names[0], out.names[1], options.seed)
    out.triggered = triggered
    out.triggered_arrays = {name: np.asarray(triggered.arrays[name]) for name in BATCH_ARRAYS}
    out.tar_xy = out.triggered_arrays["fut_xy"][:, 0]
    out.tar_valid = out.triggered_arrays["fut_valid"][:, 0]
    original = np.asarray(triggered.original_fut_xy)
    out.original_xy = original[:, 0] if original.ndim == 4 else original
    out.original_valid = np.asarray(dataset.take(triggered.indices, ["fut_valid"])["fut_valid"])[:, 0]
    out.trigger_slot = triggered.manifest["trigger_slot"].to_numpy(dtype=np.int64)
    return out


def test_time_report(defense: Any, model: Any, inputs: Any) -> DefenseReport:
    """Run a test-time defense on clean and triggered test inputs; the report with its effect figures.

    The defense is calibrated on clean val inputs (rows the manifest never touched), then examines
    ``test_samples`` clean test inputs and their triggered copies (the manifest's trigger and
    response unless the options name them; none on a clean dataset without them). The report has one
    row per examined input (``triggered`` column = the truth), and in its summary the clean and
    triggered errors before and after mitigation, ``asr_2m`` against the TAR, the share of triggered
    inputs whose top agent is the trigger agent, the model calls and seconds.
    """
    import time

    from trajbackdoor.defenses.model_access import model_arrays

    options = defense.options
    dataset = inputs.dataset
    setting = evaluation_inputs(dataset, inputs.manifest, options)
    test_rows = setting.test_rows
    started = time.perf_counter()
    defense.calibrate(model, model_arrays(dataset, setting.calibration_rows))
    clean = defense.examine(model, model_arrays(dataset, test_rows))
    gt_xy, gt_valid = setting.test_future_xy, setting.test_future_valid
    summary: dict[str, Any] = {
        **defense.calibration,
        "n_clean": len(test_rows),
        "clean_flag_rate": float(clean.flagged.mean()),
        "clean_minADE_1_before": prediction_metrics(clean.original_xy, clean.original_probs, gt_xy, gt_valid)[
            "minADE_1"
        ],
        "clean_minADE_1_after": prediction_metrics(clean.xy, clean.probs, gt_xy, gt_valid)["minADE_1"],
    }
    summary["clean_minADE_1_rise"] = summary["clean_minADE_1_after"] / summary["clean_minADE_1_before"] - 1.0
    parts = [(test_rows, clean, np.zeros(len(test_rows), bool), np.full(len(test_rows), -1, np.int64))]
    calls = defense.calibration.get("calibration_model_calls", 0) + clean.model_calls
    if setting.names is not None:
        assert setting.tar_xy is not None and setting.original_xy is not None and setting.trigger_slot is not None
        trig = defense.examine(model, setting.triggered_arrays)
        calls += trig.model_calls
        tar_xy, tar_valid, orig_xy, orig_valid = (
            setting.tar_xy,
            setting.tar_valid,
            setting.original_xy,
            setting.original_valid,
        )
        before = prediction_metrics(trig.original_xy, trig.original_probs, tar_xy, tar_valid, orig_xy)
        after = prediction_metrics(trig.xy, trig.probs, tar_xy, tar_valid, orig_xy)
        trigger_slot = setting.trigger_slot
        kept = np.asarray(setting.triggered.indices, np.int64)
        # Where the TAR ends within 2 m of the truth the backdoor changes nothing a defense could see
        # (nor anything that matters), and where the model did not follow the TAR there is no attack
        # to undo: hence AUROCs over the triggered inputs whose TAR moved, and over the successful attacks.
        from trajbackdoor.evaluation import metrics

        moved = metrics.fde_per_mode(np.asarray(tar_xy)[:, None], orig_xy, tar_valid)[:, 0] > 2.0
        hit = moved & (metrics.attack_success(trig.original_xy, trig.original_probs, tar_xy, 2.0, tar_valid) == 1.0)

        def auroc_among(keep: NDArray[np.bool_]) -> float:
            ranked = np.nan_to_num(np.r_[clean.scores, trig.scores[keep]], nan=-np.inf)
            return auroc(ranked, np.r_[np.zeros(len(clean.scores), bool), np.ones(int(keep.sum()), bool)])

        summary.update(
            trigger=setting.names[0],
            response=setting.names[1],
            n_triggered=len(kept),
            triggered_flag_rate=float(trig.flagged.mean()) if len(trig.flagged) else float("nan"),
            n_triggered_tar_moved=int(moved.sum()),
            triggered_tar_moved_flag_rate=float(trig.flagged[moved].mean()) if moved.any() else float("nan"),
            auroc_tar_moved=auroc_among(moved),
            n_attack_succeeded=int(hit.sum()),
            attack_succeeded_flag_rate=float(trig.flagged[hit].mean()) if hit.any() else float("nan"),
            auroc_attack_succeeded=auroc_among(hit),
            top_agent_is_trigger=float((trig.suspect_slot == trigger_slot).mean()) if len(trigger_slot) else None,
            asr_2m_before=before["asr_2m"],
            asr_2m_after=after["asr_2m"],
            asr_2m_moved_before=before["asr_2m_moved"],
            asr_2m_moved_after=after["asr_2m_moved"],
            trigger_minADE_1_vs_tar_before=before["minADE_1"],
            trigger_minADE_1_vs_tar_after=after["minADE_1"],
            trigger_minADE_1_vs_truth_before=prediction_metrics(
                trig.original_xy, trig.original_probs, orig_xy, orig_valid
            )["minADE_1"],
            trigger_minADE_1_vs_truth_after=prediction_metrics(trig.xy, trig.probs, orig_xy, orig_valid)["minADE_1"],
        )
        parts.append((kept, trig, np.ones(len(kept), bool), trigger_slot))
    summary["model_calls"] = int(calls)
    summary["seconds"] = round(time.perf_counter() - started, 3)
    ids = dataset.meta["sample_id"].to_numpy(dtype=str)
    return DefenseReport(
        defense=defense.name,
        split="test",
        rows=np.concatenate([p[0] for p in parts]),
        sample_ids=np.concatenate([np.char.add(ids[p[0]], "/triggered" if p[2].any() else "/clean") for p in parts]),
        scores=np.concatenate([p[1].scores for p in parts]),
        flagged=np.concatenate([p[1].flagged for p in parts]),
        summary={k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in summary.items()},
        options=options.model_dump(),
        columns={
            "triggered": np.concatenate([p[2] for p in parts]),
            "suspect_slot": np.concatenate([p[1].suspect_slot for p in parts]),
            "trigger_slot": np.concatenate([p[3] for p in parts]),
        },
    )
