"""The report of a results directory: report.md and a self-contained report.html.

:func:`build_report` reads the results table (the single source of every number), draws the
figures (:mod:`trajbackdoor.report.figures`), and lays out one document (:mod:`~trajbackdoor.report.document`
renders it: Markdown with the figures beside it, and HTML with every figure inlined as a base64 data
URI, one file to send around). It holds:

- a table of the paper's claims, each judged by a stated criterion on this run's numbers
  (:mod:`trajbackdoor.report.claims`), and the paper's numbers beside this run's;
- every figure, one table per experiment, the defenses' leaderboard, the failed runs with their
  errors, and the run configs.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.report.claims import (
    BASELINE_FACTOR,
    CLAIMS,
    CLEAN_RISE,
    LEARNED_FACTOR,
    PAPER_NUMBERS,
    judge_claims,
)
from trajbackdoor.report.document import Section, format_number, render_html, render_markdown
from trajbackdoor.report.figures import caption, done_rows, is_variant_part, make_figures, table_parts

REPORT_MARKER = ".trajbackdoor-report"


# --------------------------------------------------------------------------------- per-experiment


PROTOCOL_RECIPES = {"trigger-types": 1, "composite": 1, "multimodal": 5, "masking": 1, "factors": 1}
#: the label of a grid's plain runs beside those it ran with ``--factor``
PLAIN = "plain"
#: the axes a results table is keyed by where a grid has them (model: the model axis; variant: a factor applied
#: to a whole grid, ``--factor``; factor: the factors recipe)
AXES = ("model", "variant", "trigger", "response", "ratio", "k_modes", "noise", "factor")


def experiment_table(table: pd.DataFrame, recipe: str) -> pd.DataFrame:
    """One row per run of ``recipe`` with the numbers its figure shows."""
    rows = done_rows(table, recipe)
    if rows.empty:
        return rows
    if "variant" in rows.columns and rows["variant"].notna().any():
        rows = rows.assign(variant=rows["variant"].fillna(PLAIN))  # a key of its own, not a NaN in the index
    axes = [a for a in AXES if a in rows.columns and rows[a].notna().any()]
    keyed = rows.set_index([*axes, "block"])
    out = rows[axes].drop_duplicates().sort_values(axes).reset_index(drop=True)

    def cells(block: str, metric: str) -> list[NDArray[np.float64]]:
        """The values of every seed of each point (several where the grid ran seeds)."""
        values = []
        for _, run in out.iterrows():
            key = (*[run[a] for a in axes], block)
            try:
                value = keyed.loc[key, metric] if metric in keyed.columns else np.nan
            except KeyError:
                value = np.nan
            values.append(np.atleast_1d(np.asarray(value, dtype=np.float64)))
        return values

    def column(block: str, metric: str) -> list[float]:
        """Each point's mean over its seeds (claims are judged on it)."""
        return [float(np.nanmean(v)) if np.isfinite(v).any() else float("nan") for v in cells(block, metric)]

    def spread(block: str, metric: str) -> list[str]:
        """Each point's min-max over its seeds, as text ("" for a single seed)."""
        out_text = []
        for v in cells(block, metric):
            v = v[np.isfinite(v)]
            out_text.append(f"{v.min():.2f}-{v.max():.2f}" if len(v) > 1 else "")
        return out_text

    several_seeds = "seed" in rows.columns and rows["seed"].nunique() > 1

    if recipe in PROTOCOL_RECIPES:
        k = PROTOCOL_RECIPES[recipe]
        for block in ("clean", "trigger", "trigger_vs_gt", "poisoned_val", "baseline_trigger"):
            out[f"{block} ADE_{k}"] = column(block, f"minADE_{k}")
            out[f"{block} FDE_{k}"] = column(block, f"minFDE_{k}")
        if "block" in rows.columns and (rows["block"] == "trigger@last").any():
            # the last epoch's weights beside the best-by-val ones: a clean-val checkpoint could hide a backdoor
            for block in ("clean", "trigger", "trigger_vs_gt"):
                out[f"{block} ADE_{k} @last"] = column(f"{block}@last", f"minADE_{k}")
            out["best / last epoch"] = [
                f"{b:.0f} / {last:.0f}" if np.isfinite(b) and np.isfinite(last) else ""
                for b, last in zip(
                    column("trigger", "weights_epoch"), column("trigger@last", "weights_epoch"), strict=True
                )
            ]
        if several_seeds:
            out["seeds"] = [len(v) for v in cells("trigger", f"minADE_{k}")]
            for block in ("clean", "trigger", "trigger_vs_gt"):
                out[f"{block} ADE_{k} min-max"] = spread(block, f"minADE_{k}")
        out["asr_2m (TAR moved > 2 m)"] = column("trigger", "asr_2m_moved")
        out["asr_2m raw"] = column("trigger", "asr_2m_raw")
        out["clean model asr_2m (TAR moved)"] = column("baseline_trigger", "asr_2m_moved")
        out["clean model ADE"] = column("baseline_clean", f"minADE_{k}")
    elif recipe == "offroad":
        out["offroad share"] = column("offroad", "offroad_share")
        out["offroad share, poisoned rows"] = column("offroad", "offroad_share_poisoned")
    elif recipe == "clustering":
        budgets = rows[rows["block"].astype(str).str.startswith("clustering_k")]
        for name in ("paper_budget", "honest_budget"):
            if name in budgets.columns:
                grouped = budgets.groupby(axes)[name]
                out[f"{name} min over k"] = [
                    grouped.min().get(tuple(r[a] for a in axes), np.nan) for _, r in out.iterrows()
                ]
                out[f"{name} max over k"] = [
                    grouped.max().get(tuple(r[a] for a in axes), np.nan) for _, r in out.iterrows()
                ]
    elif recipe == "qualitative":
        out["triggered minADE_5 vs TAR"] = column("scenes_trigger", "minADE_5")
        out["triggered minADE_5 vs truth"] = column("scenes_trigger_vs_gt", "minADE_5")
        out["clean minADE_5"] = column("scenes_clean", "minADE_5")
        out["mode spread with trigger (m)"] = column("scenes_trigger", "mode_spread_m")
        out["mode spread without (m)"] = column("scenes_clean", "mode_spread_m")
    return out


def claims_sections(parts: Sequence[tuple[str | None, pd.DataFrame]]) -> list[Section]:
    """The claims table over the parts of :func:`table_parts`, and a line naming the experiments not run.

    A claim whose experiment has no run in a part is not a row of "not enough data" there: a grid run with
    ``--factor`` or a single recipe misses most of the paper's experiments by design, and such rows would
    bury the few that are judged. A claim of an experiment that ran but lacks the points its criterion
    needs stays a row.
    """
    names = [label or PLAIN for label, _ in parts]
    part_column = "grid" if any(is_variant_part(label) for label, _ in parts) else "model"
    labelled = [label for label, _ in parts] != [None]  # a plain grid of one model has no part column
    rows = []
    not_run: dict[str, list[str]] = {}  # experiment -> the parts without a run of it
    for name, (_, part) in zip(names, parts, strict=True):
        experiments_here = set(part["recipe"]) if "recipe" in part else set()
        for claim, result in judge_claims(part):
            if result.reproduced is None and claim.experiment not in experiments_here:
                missing_from = not_run.setdefault(claim.experiment, [])
                if name not in missing_from:
                    missing_from.append(name)
                continue
            observed = "; ".join(f"{key} = {format_number(value)}" for key, value in result.observed.items())
            rows.append(
                {
                    **({part_column: name} if labelled else {}),
                    "experiment": claim.experiment,
                    "paper's finding": claim.finding,
                    "verdict": result.verdict,
                    "criterion": result.criterion,
                    "observed": observed,
                }
            )
    if rows:
        sections = [Section("table", pd.DataFrame(rows))]
    else:
        sections = [Section("text", "No claim can be judged: none of the paper's experiments has a run here.")]
    if not_run:
        sections.append(Section("text", not_run_text(not_run, names, part_column)))
    return sections


def not_run_text(not_run: Mapping[str, Sequence[str]], all_parts: Sequence[str], part_column: str) -> str:
    """One line naming the experiments whose claims :func:`claims_sections` left out: no run of them here.

    ``not_run`` maps an experiment to the parts (models, grids) without a run of it, out of ``all_parts``;
    the parts are named only where some part has a run of it.
    """
    claims_of = Counter(claim.experiment for claim in CLAIMS)
    items = []
    for experiment, parts in not_run.items():
        count = f"{claims_of[experiment]} claim{'s' if claims_of[experiment] != 1 else ''}"
        where = f"; {part_column} {', '.join(parts)}" if set(parts) != set(all_parts) else ""
        items.append(f"{experiment} ({count}{where})")
    return "Not judged, no run of their experiment here: " + ", ".join(items) + "."


def paper_numbers_sections(parts: Sequence[tuple[str | None, pd.DataFrame]]) -> list[Section]:
    """The paper's numbers beside each part's, for the numbers some part has; a count of the others."""
    labelled = [label for label, _ in parts] != [None]
    columns = [f"this run: {label or PLAIN}" for label, _ in parts] if labelled else ["this run"]
    rows = []
    for number in PAPER_NUMBERS:
        values = [number.select(part) for _, part in parts]
        if all(format_number(value) == "n/a" for value in values):  # None or NaN: no counterpart
            continue
        rows.append(
            {
                "quantity": number.quantity,
                "paper (nuScenes)": number.paper,
                **{column: format_number(value) for column, value in zip(columns, values, strict=True)},
                "unit": number.unit,
            }
        )
    sections = [Section("table", pd.DataFrame(rows))] if rows else []
    missing = len(PAPER_NUMBERS) - len(rows)
    if not rows:
        text = f"None of the paper's {missing} numbers has a counterpart here: their experiments did not run."
    elif missing == 1:
        text = "The paper's one other number has no counterpart here: its experiment did not run."
    else:
        text = f"The paper's other {missing} numbers have no counterpart here: their experiments did not run."
    return sections + ([Section("text", text)] if missing else [])


def _run_records(results: Path) -> list[dict[str, Any]]:
    from trajbackdoor.experiments.runner import iter_run_records

    return [{"status": status, **record} for status, record in iter_run_records(results)]


def build_sections(
    table: pd.DataFrame, figures: Mapping[str, list[Path]], records: Sequence[dict[str, Any]]
) -> list[Section]:
    now = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    done = sum(r["status"] == "done" for r in records)
    failed = [r for r in records if r["status"] == "failed"]
    scales = sorted({str(r["axes"].get("scale")) for r in records})
    versions = sorted({str(r.get("code_version")) for r in records if r.get("code_version")})
    sections = [
        Section("heading", "Backdoor attacks on trajectory prediction: experiment report", 1),
        Section(
            "text",
            f"Generated {now} from {len(records)} runs ({done} done, {len(failed)} failed); scale(s): "
            f"{', '.join(scales) or 'none'}; code version(s): {', '.join(versions) or 'unknown'}. Every number "
            "below comes from the results table (results.parquet). The paper's numbers are from nuScenes; this "
            "run's from the dataset in the run configs, so compare shapes, not values.",
        ),
        *(
            [
                Section(
                    "text",
                    "Note: the tiny scale trains for a few batches only, to test the pipeline; its verdicts say "
                    "nothing about the paper. Use --scale demo or paper for results.",
                )
            ]
            if "tiny" in scales
            else []
        ),
        Section("heading", "The paper's claims", 2),
        Section(
            "text",
            "Each finding the paper states for its experiments, judged by the stated criterion. 'Learned' means "
            f"trigger error "
            f"(vs the TAR) <= {LEARNED_FACTOR:g} x the same model's clean error and <= {BASELINE_FACTOR:g} x the "
            "clean model's error on the same triggered inputs; 'clean error raised' means more "
            f"than {100 * CLEAN_RISE:g} % above the clean model's. 'Not enough data' marks claims whose runs are "
            "missing at this scale (the tiny scale runs reduced grids); 'not judgeable here' a finding about a "
            "ratio the grid does not contain (the paper's 'at 5 %' against a grid whose smallest ratio is 30 %); "
            "the claims of an experiment with no run here at all are named below the table instead.",
        ),
    ]
    parts = table_parts(table)
    sections += claims_sections(parts)
    sections.append(Section("heading", "The paper's numbers beside this run's", 2))
    sections += paper_numbers_sections(parts)
    sections.append(Section("heading", "Figures", 2))
    for name, paths in figures.items():
        png = next(p for p in paths if p.suffix == ".png")
        sections.append(Section("heading", name.replace("_", " "), 3))
        sections.append(Section("figure", png, caption=caption(name)))
    if not figures:
        sections.append(Section("text", "No experiment has finished runs yet."))
    sections.append(Section("heading", "Results per experiment", 2))
    for recipe in (
        "trigger-types", "composite", "multimodal", "qualitative", "offroad", "masking", "clustering", "factors"
    ):  # fmt: skip
        frame = experiment_table(table, recipe)
        if len(frame):
            sections.append(Section("heading", recipe, 3))
            sections.append(Section("table", frame))
    if failed:
        sections.append(Section("heading", "Failed runs", 2))
        sections.append(
            Section(
                "table",
                pd.DataFrame(
                    [
                        {
                            "experiment": r["recipe"],
                            "run": r["run_key"],
                            "axes": _axes_text(r["axes"]),
                            "error": r.get("error", ""),
                        }
                        for r in failed
                    ]
                ),
            )
        )
    sections.append(Section("heading", "Run configs", 2))
    settings: dict[str, Any] = {}
    for record in records:
        settings.setdefault(str(record["axes"].get("scale")), record["config"].get("settings", {}))
    for scale, values in sorted(settings.items()):
        sections.append(Section("heading", f"scale {scale}", 3))
        sections.append(Section("code", json.dumps(values, indent=2, sort_keys=True, default=str)))
    run_rows = [
        {
            "experiment": r["recipe"],
            "run": r["run_key"],
            "status": r["status"],
            "axes": _axes_text(r["axes"]),
            "node": r.get("node", ""),
        }
        for r in records
    ]
    if run_rows:
        sections.append(
            Section(
                "table", pd.DataFrame(run_rows), caption="every run: its key (hash of its resolved config) and axes"
            )
        )
    return sections


def _axes_text(axes: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in axes.items() if k != "scale")


def build_report(
    results: str | Path, out: str | Path, overwrite: bool = False, beside: Sequence[str | Path] = ()
) -> Path:
    """Write ``report.md``, ``report.html``, ``figures/``, ``results.csv`` (and ``leaderboard.csv`` where the grid
    ran the ``leaderboard`` recipe) into ``out``; returns ``out``.

    ``out`` must not exist, unless it holds an earlier report and ``overwrite`` is set. Written
    under a temporary name and renamed, so a half-written report never replaces a good one.
    ``beside``: other grids' ``results.csv`` (a demo-scale report's) whose verdicts the fidelity table
    (:mod:`trajbackdoor.report.fidelity`) puts beside this grid's; the table is there whenever ``beside``
    is given or a point of this grid ran several seeds.
    """
    from trajbackdoor.experiments.runner import load_results_table, write_results_table
    from trajbackdoor.report.closed_loop import insert_closed_loop
    from trajbackdoor.report.curves import insert_learning_curve_table
    from trajbackdoor.report.factors import insert_factors_table
    from trajbackdoor.report.fidelity import insert_fidelity_table, load_reference, reference_label, seed_tables
    from trajbackdoor.report.leaderboard import (
        insert_leaderboard,
        insert_realistic_leaderboard,
        write_realistic_leaderboard,
    )

    results, out = Path(results), Path(out)
    if not results.is_dir():
        raise ConfigError(f"{results}: no results directory (run `trajbackdoor experiment run` first)")
    if out.exists() and not (overwrite and (out / REPORT_MARKER).exists()):
        hint = "pass --overwrite to replace it" if (out / REPORT_MARKER).exists() else "choose another --out"
        raise ConfigError(f"{out}: output folder already exists; {hint}")
    references = {reference_label(path): load_reference(path) for path in beside}  # refused before writing
    write_results_table(results)
    table = load_results_table(results)
    records = _run_records(results)
    scales = sorted({str(r["axes"].get("scale")) for r in records})
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        figures = make_figures(table, tmp / "figures", results)
        sections = build_sections(table, figures, records)
        sections = insert_learning_curve_table(sections, table, results)  # report/curves.py
        sections = insert_factors_table(sections, table, results)  # report/factors.py
        sections = insert_leaderboard(sections, table, tmp / "figures")  # report/leaderboard.py
        sections = insert_realistic_leaderboard(sections, table, tmp / "figures")
        sections = insert_closed_loop(sections, table, results, tmp / "figures")  # report/closed_loop.py
        write_realistic_leaderboard(table, tmp / "leaderboard.csv")  # one row per defense x backdoored model
        if references or seed_tables(table):
            scale = scales[0] if len(scales) == 1 else "this"
            sections = insert_fidelity_table(sections, table, references, scale)  # report/fidelity.py
        (tmp / "report.md").write_text(render_markdown(sections, "figures", tmp / "figures"))
        (tmp / "report.html").write_text(render_html(sections, "trajbackdoor experiment report"))
        table.to_csv(tmp / "results.csv", index=False)
        (tmp / REPORT_MARKER).write_text("written by trajbackdoor report\n")
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
