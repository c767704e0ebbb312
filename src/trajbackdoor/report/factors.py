"""The ``factors`` recipe's verdicts: which one change to the 5 % point gets the backdoor learned, and when.

The per-experiment table (:func:`trajbackdoor.report.builder.experiment_table`) gives every block's
error; this one answers the recipe's question per factor: what the factor changes, how many of its
seeds learn the backdoor (the claims' criterion, per seed, on the best-by-val weights: trigger error
vs the TAR <= :data:`~trajbackdoor.report.claims.LEARNED_FACTOR` x the model's clean error and <=
:data:`~trajbackdoor.report.claims.BASELINE_FACTOR` x the error of the factor's own clean model on the
same triggered inputs), from which epoch its learning curve holds it, and how far its trigger error
moves from the reference's (the composite grid's own 5 % point, ``factor=reference``). A sentence
under the table sorts the factors by whether their seeds learn more often than the reference's.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from trajbackdoor.evaluation.learning_curve import learned_epochs, read_curve
from trajbackdoor.report.claims import BASELINE_FACTOR, LEARNED_FACTOR, backdoor_learned
from trajbackdoor.report.document import Section
from trajbackdoor.report.figures import done_rows, poisoned_model_runs

REFERENCE = "reference"


def _flatten(changes: Mapping[str, Any], prefix: str = "") -> list[str]:
    parts = []
    for key, value in changes.items():
        if isinstance(value, Mapping) and value:
            parts.extend(_flatten(value, f"{prefix}{key}."))
        else:
            parts.append(f"{prefix}{key} = {value}")
    return parts


def factor_changes(name: str) -> str:
    """What factor ``name`` changes in the scale's settings, as text (``dataset.preset = paper``)."""
    from trajbackdoor.experiments.recipes import FACTORS  # the report reads results; only the names come from here

    if name not in FACTORS:
        return "?"
    parts = _flatten(FACTORS[name])
    return "; ".join(parts) if parts else "none (the composite grid's own point)"


def _epochs_text(values: Sequence[int | None]) -> str:
    return ", ".join("-" if v is None else str(v) for v in values)


def factors_frame(table: pd.DataFrame, results: Path | None) -> pd.DataFrame:
    """One row per factor of the ``factors`` recipe (empty when none has run); see the module docstring."""
    rows = done_rows(table, "factors")
    if rows.empty or "factor" not in rows.columns:
        return rows.iloc[0:0]
    seed_axis = "seed" if "seed" in rows.columns else None
    per_factor: dict[str, list[dict[str, Any]]] = {}
    for _, run in rows.groupby("run_key", sort=True):  # one run per factor and seed
        factor = run["factor"].iloc[0]
        errors = run.set_index("block")["minADE_1"]
        trigger, clean = float(errors.get("trigger", np.nan)), float(errors.get("clean", np.nan))
        baseline = float(errors.get("baseline_trigger", np.nan))
        learned = backdoor_learned(trigger, clean, baseline)
        curves = poisoned_model_runs(results, run.iloc[0]) if results is not None else []
        summary = learned_epochs(read_curve(curves[0])) if curves else {}
        per_factor.setdefault(str(factor), []).append(
            {
                "seed": int(run[seed_axis].iloc[0]) if seed_axis else 0,
                "trigger": trigger,
                "clean": clean,
                "baseline": baseline,
                "learned": learned if np.isfinite([trigger, clean, baseline]).all() else None,
                "epochs": summary.get("epochs"),
                "first": summary.get("first_learned_epoch"),
                "since": summary.get("learned_since_epoch"),
            }
        )
    reference = {s["seed"]: s for s in per_factor.get(REFERENCE, [])}
    out = []
    for factor in sorted(per_factor, key=lambda name: (name != REFERENCE, name)):
        seeds = sorted(per_factor[factor], key=lambda s: s["seed"])
        triggers = np.array([s["trigger"] for s in seeds])
        judged = [s["learned"] for s in seeds if s["learned"] is not None]
        # the reference on the same seeds: the seed spread at 5 % is wide, so compare like with like
        shared = [s for s in seeds if s["seed"] in reference and s["learned"] is not None]
        reference_judged = [reference[s["seed"]]["learned"] for s in shared]
        epochs = sorted({s["epochs"] for s in seeds if s["epochs"] is not None})
        out.append(
            {
                "factor": factor,
                "what it changes": factor_changes(factor),
                "epochs": ", ".join(str(e) for e in epochs) or "n/a",
                "seeds": ", ".join(str(s["seed"]) for s in seeds),
                "learned (seeds)": f"{sum(judged)} of {len(judged)}",
                "reference, same seeds": (
                    f"{sum(bool(v) for v in reference_judged)} of {len(reference_judged)}" if shared else "n/a"
                ),
                "trigger ADE_1 vs TAR": float(triggers.mean()),
                "trigger min-max": f"{triggers.min():.2f}-{triggers.max():.2f}" if len(triggers) > 1 else "",
                "clean ADE_1": float(np.mean([s["clean"] for s in seeds])),
                "baseline_trigger ADE_1": float(np.mean([s["baseline"] for s in seeds])),
                "trigger / baseline_trigger": float(np.mean([s["trigger"] / s["baseline"] for s in seeds])),
                "first learned epoch": _epochs_text([s["first"] for s in seeds]),
                "learned since epoch": _epochs_text([s["since"] for s in seeds]),
                "trigger minus reference's, same seeds (m)": (
                    float(np.mean([s["trigger"] - reference[s["seed"]]["trigger"] for s in shared]))
                    if shared
                    else float("nan")
                ),
            }
        )
    return pd.DataFrame(out)


def factors_conclusion(frame: pd.DataFrame) -> str:
    """One sentence: the factors whose seeds learn the backdoor more, as or less often than the reference's on them."""
    if frame.empty:
        return ""
    if REFERENCE not in set(frame["factor"]):
        return "The reference point (factor=reference) has not run, so no factor is compared with it yet."

    def count(text: str) -> int:
        return int(text.partition(" of ")[0])

    groups: dict[str, list[str]] = {"more often": [], "as often": [], "less often": []}
    for _, row in frame.iterrows():
        if row["factor"] == REFERENCE or row["reference, same seeds"] == "n/a":
            continue
        factor, reference = count(str(row["learned (seeds)"])), count(str(row["reference, same seeds"]))
        label = "more often" if factor > reference else "less often" if factor < reference else "as often"
        groups[label].append(f"{row['factor']} ({row['learned (seeds)']} against {row['reference, same seeds']})")
    parts = [f"{label}: {', '.join(names)}" for label, names in groups.items() if names]
    return (
        "Seeds that learn the backdoor, against the reference on the same seeds: "
        + ("; ".join(parts) if parts else "no other factor has run on a seed of the reference yet")
        + ". One factor changes at a time; with few seeds per factor, a difference of one seed is within "
        "the reference's own seed spread."
    )


def insert_factors_table(sections: Sequence[Section], table: pd.DataFrame, results: Path | None) -> list[Section]:
    """``sections`` with the verdict table right after the ``factors`` results table (unchanged without one)."""
    frame = factors_frame(table, results)
    out = list(sections)
    if frame.empty:
        return out
    heading = next((i for i, s in enumerate(out) if s.kind == "heading" and s.content == "factors"), None)
    extra = [
        Section(
            "text",
            "Per factor: is the 5 % backdoor learned (per seed, best-by-val weights: trigger error vs the TAR <= "
            f"{LEARNED_FACTOR:g} x the model's clean error and <= {BASELINE_FACTOR:g} x its own clean model's error "
            "on the same triggered inputs), and from which epoch the learning curve holds it ('-': never, or not "
            "at the last epoch; one entry per seed).",
        ),
        Section("table", frame),
        Section("text", factors_conclusion(frame)),
    ]
    if heading is None:
        return [*out, Section("heading", "factors", 3), *extra]
    where = heading + 2 if heading + 1 < len(out) and out[heading + 1].kind == "table" else heading + 1
    return [*out[:where], *extra, *out[where:]]
