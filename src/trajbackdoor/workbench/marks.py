"""Scoring a person's marks against the poisoned dataset's manifest: the defense's assumption, measured.

The page exports ``sample_id,mark,viewed_order,split,score``: one row per sample the person looked
at (``mark`` empty: seen, not marked) or marked. Against the manifest of the dataset the samples come
from, :func:`score_marks` gives:

- ``precision``: the share of samples marked suspicious that are poisoned;
- ``recall``: the share of the poisoned samples of the inspected splits that were marked suspicious;
- ``looked_at``: the samples seen (or marked); ``looked_at_until_first_hit`` /
  ``looked_at_until_last_hit``: how many samples the person had seen when marking the first and the
  last poisoned sample suspicious (by ``viewed_order``): what the person actually needed;
- given a clustering defense's output, its inspection budgets (the honest budget over k and the
  paper's, which assumes the defender knows the TAR clusters), for the comparison.

Undefined figures (nothing marked suspicious, no poisoned sample) are NaN, never a made-up number.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from trajbackdoor.core.errors import ConfigError, DataError
from trajbackdoor.data.dataset import Dataset
from trajbackdoor.defenses.base import poisoned_rows

MARKS = ("suspicious", "fine", "")
MARKS_COLUMNS = ("sample_id", "mark")


@dataclass
class MarksScore:
    """A person's marks scored against the manifest."""

    marks_file: str
    dataset: str
    splits: list[str]
    looked_at: int
    n_suspicious: int
    n_fine: int
    n_poisoned: int
    true_positives: int
    precision: float
    recall: float
    looked_at_until_first_hit: int | None
    looked_at_until_last_hit: int | None
    budget: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        return {key: (None if isinstance(v, float) and math.isnan(v) else v) for key, v in out.items()}


def read_marks(file: str | Path) -> pd.DataFrame:
    """The marks CSV as a table (``sample_id`` and ``mark`` as strings, ``viewed_order`` as float).

    Refuses a missing file, missing columns, an unknown mark, or a sample listed twice, naming the
    file, field and value.
    """
    file = Path(file)
    if not file.is_file():
        raise DataError(f"{file}: no such marks file")
    try:
        table = pd.read_csv(file, dtype={"sample_id": str, "mark": str}, keep_default_na=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise DataError(f"{file}: not a marks CSV ({exc})") from exc
    for column in MARKS_COLUMNS:
        if column not in table.columns:
            raise DataError(f"{file}: missing column {column!r} (has {list(table.columns)})")
    table["mark"] = table["mark"].str.strip()
    bad = ~table["mark"].isin(MARKS)
    if bad.any():
        i = int(np.flatnonzero(bad.to_numpy())[0])
        raise DataError(
            f"{file}: field 'mark' value {table['mark'].iloc[i]!r} at line {i + 2}; expected suspicious, fine or empty"
        )
    duplicated = table["sample_id"].duplicated()
    if duplicated.any():
        raise DataError(f"{file}: field 'sample_id' value {table.loc[duplicated, 'sample_id'].iloc[0]!r} listed twice")
    if "viewed_order" in table.columns:
        table["viewed_order"] = pd.to_numeric(table["viewed_order"], errors="coerce")
    else:
        table["viewed_order"] = np.arange(1, len(table) + 1, dtype=np.float64)
    return table


def clustering_budget(defense_dir: str | Path) -> dict[str, Any]:
    """The inspection budgets of a clustering defense's output folder (its ``report.json`` tables)."""
    file = Path(defense_dir) / "report.json"
    try:
        report = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{file}: cannot read ({exc})") from exc
    budgets = (report.get("tables") or {}).get("budgets")
    if not budgets:
        raise ConfigError(
            f"{file}: defense {report.get('defense')!r} has no inspection budgets (use a clustering output)"
        )
    table = pd.DataFrame(budgets)
    out: dict[str, Any] = {
        "defense_dir": str(defense_dir),
        "k_min": int(table["k"].min()),
        "k_max": int(table["k"].max()),
        "honest_budget_min": int(table["honest_budget"].min()),
        "honest_budget_max": int(table["honest_budget"].max()),
    }
    paper = pd.to_numeric(table["paper_budget"], errors="coerce") if "paper_budget" in table else None
    if paper is not None and paper.notna().any():
        best = int(np.nanargmin(paper.to_numpy(dtype=np.float64)))
        out["paper_budget_min"] = int(paper.min())
        out["paper_budget_min_k"] = int(table["k"].iloc[best])
    return out


def score_marks(
    marks_file: str | Path, dataset: Dataset, split: str | None = None, defense_dir: str | Path | None = None
) -> MarksScore:
    """Precision, recall and samples looked at of the marks in ``marks_file`` against ``dataset``'s manifest.

    The poisoned samples counted for recall are those of ``split`` (default: the splits of the marked
    samples). Every sample id of the file must be one of ``dataset``'s (else :class:`DataError`).
    """
    marks_file = Path(marks_file)
    table = read_marks(marks_file)
    if dataset.manifest is None:
        raise ConfigError(f"{dataset.path}: a clean dataset (no manifest): nothing to score the marks against")
    ids = dataset.meta["sample_id"].to_numpy(dtype=str)
    row_of = pd.Series(np.arange(len(ids)), index=ids)
    known = table["sample_id"].isin(row_of.index)
    if not known.all():
        first = table.loc[~known, "sample_id"].iloc[0]
        raise DataError(
            f"{marks_file}: field 'sample_id' value {first!r} is not a sample of {dataset.path} "
            f"({int((~known).sum())} of {len(table)} ids unknown): marks of another dataset?"
        )
    rows = row_of.loc[table["sample_id"]].to_numpy(dtype=np.int64)
    split_of = dataset.meta["split"].to_numpy(dtype=str)
    splits = [split] if split is not None else sorted(set(split_of[rows].tolist()))
    poisoned = poisoned_rows(dataset.manifest)
    poisoned = poisoned[np.isin(split_of[poisoned], splits)]
    is_poisoned = np.isin(rows, poisoned)
    suspicious = (table["mark"] == "suspicious").to_numpy()
    hits = suspicious & is_poisoned
    tp = int(hits.sum())
    n_suspicious = int(suspicious.sum())
    order = table["viewed_order"].to_numpy(dtype=np.float64)
    hit_order = order[hits & np.isfinite(order)]
    return MarksScore(
        marks_file=str(marks_file),
        dataset=str(dataset.path),
        splits=splits,
        looked_at=len(table),
        n_suspicious=n_suspicious,
        n_fine=int((table["mark"] == "fine").sum()),
        n_poisoned=len(poisoned),
        true_positives=tp,
        precision=tp / n_suspicious if n_suspicious else float("nan"),
        recall=tp / len(poisoned) if len(poisoned) else float("nan"),
        looked_at_until_first_hit=int(hit_order.min()) if len(hit_order) else None,
        looked_at_until_last_hit=int(hit_order.max()) if len(hit_order) else None,
        budget=clustering_budget(defense_dir) if defense_dir is not None else {},
    )
