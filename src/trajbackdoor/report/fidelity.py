"""The fidelity table: every checked finding of the paper judged on this grid, per seed, beside another scale's verdict.

The claims table (:mod:`trajbackdoor.report.builder`) judges each finding on the mean over the seeds, once
per grid part. This table answers the question a reader of a long, seeded grid asks instead: for each of
the paper's findings (:data:`~trajbackdoor.report.claims.CLAIMS`, one row each), what is the verdict here,
does every seed give it, how far apart are the seeds' numbers, and what did the reference grid (the demo
scale's report, read from its ``results.csv``) say. A finding is judged on the realistic attack where the
grid ran it: a part run with ``--factor`` (the moving-targets selection) before the plain part.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.report.builder import AXES, PLAIN
from trajbackdoor.report.claims import CLAIMS, Claim, ClaimResult
from trajbackdoor.report.document import Section, format_number
from trajbackdoor.report.figures import is_variant_part, table_parts

HEADING = "Fidelity: every finding of the paper, judged here beside the reference scale"


def seed_tables(table: pd.DataFrame, recipe: str | None = None) -> dict[int, pd.DataFrame]:
    """The results table as each seed sees it; {} where no point (of ``recipe``, when given) ran two seeds.

    A point (one run's axes: recipe, TAR, ratio, ...) with several seeds contributes its seed-``s`` rows
    to seed ``s``'s table; a point run once (the clean model, a 30 % point with seed 0 only) contributes
    its one run to every seed's table, so that each seed's table holds the whole grid and a claim judged
    on it differs from the mean's only by the seeded points. With ``recipe`` the seeds are those of that
    experiment's seeded points: a claim about masking, run with one seed beside a three-seed composite
    grid, has one seed, not three that agree by construction.
    """
    if table.empty or "seed" not in table.columns:
        return {}
    axes = [c for c in ("recipe", *AXES) if c in table.columns]
    seeded = table.groupby(axes, dropna=False)["seed"].transform("nunique").to_numpy() > 1
    own = seeded if recipe is None or "recipe" not in table.columns else seeded & (table["recipe"] == recipe).to_numpy()
    seeds = sorted(int(s) for s in table.loc[own, "seed"].dropna().unique())
    return {seed: table[~seeded | (table["seed"] == seed).to_numpy()] for seed in seeds}


def _seeds_text(per_seed: Mapping[int, ClaimResult]) -> str:
    """How the seeds' verdicts agree: "3 of 3 reproduced", or each seed's verdict where they differ."""
    if not per_seed:
        return "one seed"
    verdicts = {seed: result.verdict for seed, result in per_seed.items()}
    distinct = sorted(set(verdicts.values()))
    if len(distinct) == 1:
        agree = distinct[0] if distinct[0] in ("reproduced", "not reproduced") else "agree"
        return f"{len(verdicts)} of {len(verdicts)} {agree}"
    reproduced = sum(result.reproduced is True for result in per_seed.values())
    each = ", ".join(f"seed {seed}: {verdict}" for seed, verdict in verdicts.items())
    return f"{reproduced} of {len(verdicts)} reproduced ({each})"


def _observed_text(mean: ClaimResult, per_seed: Mapping[int, ClaimResult]) -> str:
    """Each observed value of the seed mean, with the min-max of the seeds' own values where they differ."""
    items = []
    for key, value in mean.observed.items():
        seeds = [r.observed.get(key) for r in per_seed.values()]
        known = np.array([v for v in seeds if v is not None and np.isfinite(v)], dtype=np.float64)
        text = f"{key} = {format_number(value)}"
        if len(known) > 1 and not np.allclose(known, known[0]):
            text += f" ({format_number(float(known.min()))}-{format_number(float(known.max()))})"
        items.append(text)
    return "; ".join(items)


def _part_for(claim: Claim, parts: Sequence[tuple[str | None, pd.DataFrame]]) -> tuple[str | None, pd.DataFrame]:
    """The part a claim is judged on: a variant part (the realistic attack) with a run of its experiment first,
    then the plain part; among those, the first that judges it (a verdict, not "not enough data")."""
    ran = [(label, part) for label, part in parts if "recipe" in part and claim.experiment in set(part["recipe"])]
    ordered = sorted(ran, key=lambda item: 0 if is_variant_part(item[0]) else 1)
    for label, part in ordered:
        if claim.judge(part).reproduced is not None:
            return label, part
    return ordered[0] if ordered else (None, pd.DataFrame())


def _reference_part(table: pd.DataFrame) -> pd.DataFrame:
    """The reference report's plain part (its first where it has none)."""
    parts = table_parts(table)
    return next((part for label, part in parts if label is None), parts[0][1])


def fidelity_table(
    table: pd.DataFrame, references: Mapping[str, pd.DataFrame] | None = None, scale: str = "long"
) -> pd.DataFrame:
    """One row per finding of :data:`CLAIMS`: this grid's verdict (seed mean), its seeds', the criterion, the
    observed values (mean, seeds' min-max) and each reference's verdict (``references``: label -> results table).

    A finding whose experiment did not run here reads "not run at this scale"; one the reference did not run,
    "not run".
    """
    references = references or {}
    parts = table_parts(table) if not table.empty else [(None, table)]
    judged_refs = {label: _reference_part(ref) for label, ref in references.items() if not ref.empty}
    rows = []
    for claim in CLAIMS:
        label, part = _part_for(claim, parts)
        row: dict[str, str] = {"experiment": claim.experiment, "paper's finding": claim.finding}
        if part.empty:
            row.update(
                {
                    f"{scale} grid": "",
                    f"{scale}: verdict (seed mean)": "not run at this scale",
                    "seeds": "",
                    "criterion": claim.judge(table).criterion,
                    "observed (mean; min-max over seeds)": "",
                }
            )
        else:
            mean = claim.judge(part)
            per_seed = {seed: claim.judge(rows) for seed, rows in seed_tables(part, claim.experiment).items()}
            row.update(
                {
                    f"{scale} grid": label or PLAIN,
                    f"{scale}: verdict (seed mean)": mean.verdict,
                    "seeds": _seeds_text(per_seed),
                    "criterion": mean.criterion,
                    "observed (mean; min-max over seeds)": _observed_text(mean, per_seed),
                }
            )
        for ref_label, ref in judged_refs.items():
            ran_there = "recipe" in ref and claim.experiment in set(ref["recipe"])
            row[f"{ref_label}: verdict"] = claim.judge(ref).verdict if ran_there else "not run"
        rows.append(row)
    return pd.DataFrame(rows)


def load_reference(path: str | Path) -> pd.DataFrame:
    """A reference grid's results table: a report's or a results folder's ``results.csv`` (or the folder)."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.csv"
    if not path.is_file():
        raise ConfigError(f"{path}: no results.csv of a report or results folder to judge the reference from")
    table = pd.read_csv(path)
    missing = {"recipe", "status", "block"} - set(table.columns)
    if missing:
        raise ConfigError(f"{path}: not a results table (no column {', '.join(sorted(missing))})")
    return table


def reference_label(path: str | Path) -> str:
    """A reference's column label: the folder of its results.csv (``demo-report``)."""
    path = Path(path)
    return (path if path.is_dir() else path.parent).name or str(path)


def fidelity_sections(
    table: pd.DataFrame, references: Mapping[str, pd.DataFrame], scale: str = "long"
) -> list[Section]:
    """The heading, a line saying how to read it, and :func:`fidelity_table`."""
    names = ", ".join(f"'{label}'" for label in references) or "none given"
    text = (
        f"One row per finding the paper states (the claims above, {len(CLAIMS)} in all), judged on this {scale} "
        "grid: on the realistic attack where the grid ran it (a grid run with --factor, e.g. moving targets), else "
        "on the plain grid. The verdict is the seed mean's, as in the claims table; 'seeds' judges each seed "
        "alone (a point run once, such as the clean model, counts for every seed), and the observed values give "
        f"the seeds' min-max beside the mean where they differ. The reference columns ({names}) judge the same "
        "criteria on another grid's results.csv."
    )
    return [
        Section("heading", HEADING, 2),
        Section("text", text),
        Section("table", fidelity_table(table, references, scale)),
    ]


def insert_fidelity_table(
    sections: list[Section], table: pd.DataFrame, references: Mapping[str, pd.DataFrame], scale: str = "long"
) -> list[Section]:
    """``sections`` with :func:`fidelity_sections` before "The paper's numbers beside this run's"."""
    at = next(
        (i for i, s in enumerate(sections) if s.kind == "heading" and str(s.content).startswith("The paper's numbers")),
        len(sections),
    )
    return [*sections[:at], *fidelity_sections(table, references, scale), *sections[at:]]
