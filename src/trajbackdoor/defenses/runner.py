"""Running a defense into an output folder: the report, its evaluation against the manifest, its files.

Above both :mod:`trajbackdoor.defenses.base` (the defenses and their reports) and
:mod:`trajbackdoor.defenses.evaluator` (scoring a report against the manifest), so that neither
imports the other's caller.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.core.io import atomic_directory, check_output_free, code_version
from trajbackdoor.data.dataset import Dataset
from trajbackdoor.defenses.base import DefenseInputs, DefenseReport, get_defense
from trajbackdoor.defenses.evaluator import DefenseEvaluation, evaluate_defense_report


@dataclass
class DefenseOutcome:
    """A report, its evaluation against the manifest (None without one) and the files written."""

    report: DefenseReport
    evaluation: DefenseEvaluation | None
    paths: list[Path]


def defend_to_directory(
    name: str,
    dataset: Dataset,
    out: str | Path,
    split: str = "train",
    run_dir: Path | None = None,
    options: Mapping[str, Any] | None = None,
    training_dir: Path | None = None,
) -> DefenseOutcome:
    """Run a defense and write its output folder ``out`` (refused if it exists; atomic rename).

    ``training_dir``: where a defense that trains keeps its run between attempts (:class:`DefenseInputs`).

    ``out`` holds ``report.json`` (report, dataset, split, code version, and the evaluation against
    the manifest when the dataset is poisoned), ``samples.parquet`` (one row per sample), one CSV per
    extra table (e.g. ``budgets.csv``) and the defense's figures.
    """
    out = check_output_free(out)
    defense = get_defense(name, options)
    if defense.needs_run and run_dir is None:
        raise ConfigError(f"defense {name!r} needs a trained run (--run)")
    report = defense.run(DefenseInputs.from_dataset(dataset, split, run_dir, training_dir))
    evaluation = evaluate_defense_report(report, dataset.manifest)
    with atomic_directory(out) as tmp:
        extra = {
            "dataset": str(Path(dataset.path).resolve()),
            "poisoned": dataset.manifest is not None,
            "kind": defense.kind,
            "run": str(run_dir) if run_dir is not None else None,
            "code_version": code_version(),
            "evaluation": evaluation.to_json() if evaluation is not None else None,
        }
        written = report.save(tmp, extra)
        for table_name, table in report.tables.items():
            table.to_csv(tmp / f"{table_name}.csv", index=False)
            written.append(tmp / f"{table_name}.csv")
        written += defense.write_figures(report, tmp)
    return DefenseOutcome(report, evaluation, [out / p.name for p in written])
