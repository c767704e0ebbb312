"""The learning curves of a grid as a table: when each poisoned model learned its backdoor, and whether it kept it.

The figure (:func:`trajbackdoor.report.figures.figure_learning_curves`) shows the curves; this table
reads them (:func:`trajbackdoor.evaluation.learning_curve.learned_epochs`), so that "learned at epoch 13 and kept"
or "learned now and then" is stated per run, with the best-by-val and last epochs beside it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from trajbackdoor.evaluation.learning_curve import (
    KEPT_WINDOW_EPOCHS,
    LEARNED_FOLLOW_SHARE,
    learned_epochs,
    read_curve,
    weights_epoch,
)
from trajbackdoor.report.document import Section
from trajbackdoor.report.figures import done_rows, poisoned_model_runs

#: The recipes whose poisoned models' curves are tabled (those the learning-curve figure draws, factors and multimodal).
CURVE_RECIPES = ("composite", "factors", "multimodal")

#: :func:`curve_setting` of a run of its recipe's own settings.
PLAIN_SETTING = "plain"


def learning_curve_frame(table: pd.DataFrame, results: Path) -> pd.DataFrame:
    """One row per poisoned model of :data:`CURVE_RECIPES` with a learning curve (empty when none has one)."""
    rows = []
    for recipe in CURVE_RECIPES:
        runs = done_rows(table, recipe)
        if runs.empty:
            continue
        for _, row in runs.drop_duplicates("run_key").iterrows():
            for run in poisoned_model_runs(results, row):
                summary = learned_epochs(read_curve(run))
                axes = {
                    axis: row[axis]
                    for axis in ("model", "response", "ratio", "seed")
                    if axis in row and pd.notna(row[axis])
                }
                rows.append(
                    {
                        "experiment": recipe,
                        "setting": curve_setting(row),
                        **axes,
                        "epochs": summary["epochs"],
                        "first learned epoch": summary["first_learned_epoch"],
                        "learned since epoch": summary["learned_since_epoch"],
                        f"learned share, last {KEPT_WINDOW_EPOCHS} epochs": summary["learned_share_last"],
                        "follow share, last epoch": summary["follow_share_last"],
                        "trigger ADE_1 vs TAR, last epoch": summary["trigger_minADE_1_last"],
                        "clean ADE_1, last epoch": summary["clean_minADE_1_last"],
                        "best / last epoch": f"{weights_epoch(run, 'best')} / {weights_epoch(run, 'last')}",
                    }
                )
    frame = pd.DataFrame(rows)
    if frame.empty:
        return frame
    order = [c for c in ("experiment", "model", "setting", "response", "ratio", "seed") if c in frame.columns]
    frame = frame.sort_values(order).reset_index(drop=True)
    for column in ("first learned epoch", "learned since epoch"):  # "-": never / not at the end
        frame[column] = [("-" if pd.isna(v) else str(int(v))) for v in frame[column]]
    return frame


def curve_setting(row: pd.Series) -> str:
    """What a curve's run changes against its recipe's plain grid: the grid variant (``--factor`` of a
    recipe), else the factor a ``factors`` run varies, else ``plain`` (the recipe's own settings).

    One column for both: a run has at most one of them, and two mostly empty columns read as
    "not applicable" where the plain grid is meant.
    """
    for axis in ("variant", "factor"):
        if axis in row and pd.notna(row[axis]) and str(row[axis]):
            return str(row[axis])
    return PLAIN_SETTING


def insert_learning_curve_table(sections: Sequence[Section], table: pd.DataFrame, results: Path) -> list[Section]:
    """``sections`` with the learning-curve table right after the learning-curve figure (unchanged without one)."""
    frame = learning_curve_frame(table, results)
    out = list(sections)
    if frame.empty:
        return out
    heading = next((i for i, s in enumerate(out) if s.kind == "heading" and s.content == "learning curves"), None)
    text = Section(
        "text",
        f"When each poisoned model learned its backdoor, read from its learning curve: an epoch has learned it "
        f"when at least {LEARNED_FOLLOW_SHARE:.0%} of the triggered val predictions (those whose TAR ends > 2 m "
        "from the truth) end nearer the TAR than the truth. 'Learned since': the epoch from which every later "
        "one has ('-': not at the last epoch). Epochs count from 0.",
    )
    extra = [text, Section("table", frame)]
    if heading is None:
        return [*out, Section("heading", "learning curves", 3), *extra]
    where = heading + 2 if heading + 1 < len(out) and out[heading + 1].kind == "figure" else heading + 1
    return [*out[:where], *extra, *out[where:]]
