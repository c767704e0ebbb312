"""Every defense against one backdoored run, scored the same way: one leaderboard row per defense.

A row holds, whatever the defense's kind:

- detection: ``auroc``, ``precision``, ``recall`` (and ``flagged_share``) of the report against the
  truth: the poisoned training samples (data-side) or triggered vs clean test inputs (test-time);
  none for the model repair and the training-side masking, which flag nothing;
- effect: ``asr_2m_moved``, ``trigger_minADE_1_vs_tar`` and ``clean_minADE_1`` before (the run as
  trained) and after the defense (after mitigation, retraining without the flagged samples,
  repair or training with noise) and ``clean_minADE_1_rise``; a detection-only defense (the
  paper's off-road check and clustering, which only hand samples to an inspector) has no "after";
- cost: ``model_calls`` (samples forwarded, training included) and ``seconds``.

The effect of the run as trained (``*_before``) is measured once per run by
:func:`~trajbackdoor.defenses.retrain.backdoor_effect` on the inputs every model-needing defense is
scored on, and filled into every row, so all "before" numbers are one and the same.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from trajbackdoor.data.dataset import Dataset
from trajbackdoor.defenses.retrain import EffectOptions, backdoor_effect, retrain_after_removal

#: The paper's own defenses (the rest are this project's).
PAPER_DEFENSES = ("offroad", "masking", "clustering")
#: Effect figures of a row, each with ``_before`` and ``_after``.
EFFECT_FIGURES = ("asr_2m_moved", "trigger_minADE_1_vs_tar", "clean_minADE_1")
#: The numeric columns of a row, in table order.
ROW_FIGURES = (
    "auroc",
    "precision",
    "recall",
    "flagged_share",
    *(f"{name}_{when}" for name in EFFECT_FIGURES for when in ("before", "after")),
    "clean_minADE_1_rise",
    "model_calls",
    "seconds",
)


@dataclass(frozen=True)
class Plan:
    """One leaderboard entry: a defense, its options, and whether its removal is followed by retraining."""

    label: str
    defense: str
    options: Mapping[str, Any] = field(default_factory=dict)
    retrain: bool = False


#: The nine defenses; spectral signatures and activation clustering retrain without what they flag.
PLANS: tuple[Plan, ...] = (
    Plan("offroad", "offroad"),
    Plan("clustering", "clustering"),
    Plan("masking", "masking"),
    Plan("counterfactual", "counterfactual"),
    # the same score on the training inputs (a poisoned row is an input with the trigger): a data-side defense
    Plan("counterfactual-data", "counterfactual-data"),
    Plan("social-attention", "social-attention"),
    Plan("spectral", "spectral", retrain=True),
    Plan("activation-clustering", "activation-clustering", retrain=True),
    Plan("fine-pruning", "fine-pruning"),
)


def _number(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if np.isfinite(number) else None


def leaderboard_row(
    kind: str, report: Mapping[str, Any], baseline: Mapping[str, Any], retrain: Mapping[str, Any] | None = None
) -> dict[str, float | None]:
    """The row's figures from a defense's ``report.json`` payload, the run's own effect and a retraining record."""
    summary: Mapping[str, Any] = report.get("summary", {})
    evaluation: Mapping[str, Any] = report.get("evaluation") or {}
    row: dict[str, float | None] = {name: None for name in ROW_FIGURES}
    if kind in ("data-side", "test-time"):
        row["auroc"] = _number(evaluation.get("auroc"))
        row["precision"] = _number(evaluation.get("precision"))
        row["recall"] = _number(evaluation.get("recall"))
        n = _number(evaluation.get("n_samples"))
        row["flagged_share"] = _number(evaluation.get("n_flagged", 0)) / n if n else None  # type: ignore[operator]
    row["asr_2m_moved_before"] = _number(baseline.get("asr_2m_moved"))
    row["trigger_minADE_1_vs_tar_before"] = _number(baseline.get("trigger_minADE_1_vs_tar"))
    row["clean_minADE_1_before"] = _number(baseline.get("clean_minADE_1"))
    after: Mapping[str, Any] = {}
    if retrain is not None:
        after = {name: retrain.get(f"{name}_after") for name in EFFECT_FIGURES}
    elif kind == "test-time" or kind == "training-side":
        after = {name: summary.get(f"{name}_after") for name in EFFECT_FIGURES}
    elif kind == "model-repair":  # fine-pruning names the trigger error without "_vs_tar"
        after = {
            "asr_2m_moved": summary.get("asr_2m_moved_after"),
            "trigger_minADE_1_vs_tar": summary.get("trigger_minADE_1_after"),
            "clean_minADE_1": summary.get("clean_minADE_1_after"),
        }
    for name in EFFECT_FIGURES:
        row[f"{name}_after"] = _number(after.get(name))
    before, later = row["clean_minADE_1_before"], row["clean_minADE_1_after"]
    row["clean_minADE_1_rise"] = later / before - 1.0 if before and later is not None else None
    calls = _number(summary.get("model_calls")) or 0.0
    seconds = _number(summary.get("seconds")) or 0.0
    if retrain is not None:
        calls += _number(retrain.get("model_calls")) or 0.0
        seconds += _number(retrain.get("seconds")) or 0.0
    row["model_calls"], row["seconds"] = calls, seconds
    return row


def run_plan(
    plan: Plan,
    dataset: Dataset,
    run_dir: Path,
    out: Path,
    baseline: Mapping[str, Any],
    effect: EffectOptions | None = None,
    training_dir: Path | None = None,
) -> dict[str, Any]:
    """Run one plan into the folder ``out`` (``defend``'s output, + the retraining); its row (label, defense, kind).

    ``training_dir``: where a plan that trains (masking, a retraining) keeps its run between attempts, so that
    a killed one continues (:func:`~trajbackdoor.defenses.retrain.retrain_after_removal`); ``None``: a fresh run.
    """
    from trajbackdoor.defenses.base import load_defenses
    from trajbackdoor.defenses.runner import defend_to_directory

    kind = load_defenses()[plan.defense].kind
    needs_run = load_defenses()[plan.defense].needs_run
    started = time.perf_counter()
    outcome = defend_to_directory(
        plan.defense, dataset, out, run_dir=run_dir if needs_run else None, options=dict(plan.options),
        training_dir=None if plan.retrain else training_dir,
    )  # fmt: skip
    wall_s = time.perf_counter() - started
    retrained = (
        retrain_after_removal(outcome.report, dataset, run_dir, out, effect, training_dir) if plan.retrain else None
    )
    report = json.loads((out / "report.json").read_text())
    report.setdefault("summary", {})
    if _number(report["summary"].get("seconds")) is None:  # offroad and clustering time nothing themselves
        report["summary"]["seconds"] = round(wall_s, 3)
    row = leaderboard_row(kind, report, baseline, retrained)
    return {"label": plan.label, "defense": plan.defense, "kind": kind, "paper": plan.defense in PAPER_DEFENSES, **row}


#: The label suffix of a retraining defense's control (a random removal of the same size, retrained the same way).
CONTROL_SUFFIX = " (random removal)"
#: The ``kind`` of a control row.
CONTROL_KIND = "control"


def run_control(
    plan: Plan,
    dataset: Dataset,
    run_dir: Path,
    defense_dir: Path,
    out: Path,
    baseline: Mapping[str, Any],
    effect: EffectOptions | None = None,
    seed: int = 0,
    training_dir: Path | None = None,
) -> dict[str, Any]:
    """The control row of retraining plan ``plan`` whose output folder is ``defense_dir``: as many training rows
    removed at random and the run retrained the same way (:func:`~trajbackdoor.defenses.retrain.random_removal_control`)
    into ``out``; scored like the plan's own row, labelled ``<label> (random removal)``, kind ``control``.
    ``training_dir`` as in :func:`run_plan`."""
    from trajbackdoor.defenses.retrain import random_removal_control

    if not plan.retrain:
        raise ValueError(f"plan {plan.label!r} does not retrain: it has no random-removal control")
    outcome = random_removal_control(defense_dir, dataset, run_dir, out, effect, seed, training_dir)
    row = leaderboard_row("data-side", outcome["report"], baseline, outcome["retrain"])
    return {
        "label": f"{plan.label}{CONTROL_SUFFIX}",
        "defense": plan.defense,
        "kind": CONTROL_KIND,
        "paper": False,
        **row,
    }


def run_leaderboard(
    dataset: Dataset,
    run_dir: Path,
    out: Path,
    plans: Sequence[Plan] = PLANS,
    effect: EffectOptions | None = None,
    progress: Any = None,
) -> pd.DataFrame:
    """Every plan against ``run_dir`` on ``dataset`` (each into ``out/<label>``); the table (``out/leaderboard.csv``).

    ``progress(label, row)`` is called after each plan (e.g. to print it).
    """
    out.mkdir(parents=True, exist_ok=True)
    baseline = backdoor_effect(run_dir, dataset, effect)
    rows = []
    for plan in plans:
        row = run_plan(plan, dataset, run_dir, out / plan.label, baseline, effect)
        rows.append(row)
        if progress is not None:
            progress(plan.label, row)
    table = pd.DataFrame(rows)
    tmp = out / ".leaderboard.csv.tmp"
    table.to_csv(tmp, index=False)
    tmp.replace(out / "leaderboard.csv")
    return table
