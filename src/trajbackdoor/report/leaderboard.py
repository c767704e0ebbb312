"""The defense leaderboard in the report: one table row and one figure point per defense.

Reads the ``defenses`` recipe's rows of the results table (block ``leaderboard``, written by the
``defense`` node kind from :func:`trajbackdoor.defenses.leaderboard.run_plan`) or a bench's
``leaderboard.csv`` (the same columns). The figure puts detection (AUROC) against what the defense
costs the clean predictions (the rise of clean minADE_1 after the defense), one point per defense,
the paper's three (off-road, masking, clustering) drawn hollow; a defense without a detection score
(fine-pruning, masking) sits on a strip below the AUROC axis, one without an "after" (the
detection-only off-road check and clustering) at zero cost, marked so.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from trajbackdoor.defenses.leaderboard import PAPER_DEFENSES, PLANS, ROW_FIGURES
from trajbackdoor.report.figures import REPRODUCIBLE_METADATA, save_figure

if TYPE_CHECKING:
    from trajbackdoor.report.document import Section

RECIPE = "defenses"
BLOCK = "leaderboard"
FIGURE = "defense_leaderboard"
#: Report columns: (column, title); the figures of :data:`ROW_FIGURES` under short names.
COLUMNS = (
    ("defense", "defense"),
    ("kind", "kind"),
    ("source", "from"),
    ("auroc", "AUROC"),
    ("precision", "precision"),
    ("recall", "recall"),
    ("asr_2m_moved_before", "asr_2m_moved before"),
    ("asr_2m_moved_after", "asr_2m_moved after"),
    ("trigger_minADE_1_vs_tar_before", "trigger minADE_1 vs TAR before"),
    ("trigger_minADE_1_vs_tar_after", "trigger minADE_1 vs TAR after"),
    ("clean_minADE_1_before", "clean minADE_1 before"),
    ("clean_minADE_1_after", "clean minADE_1 after"),
    ("clean_minADE_1_rise", "clean rise"),
    ("model_calls", "model calls"),
    ("seconds", "seconds"),
)
CAPTION = (
    "Defense leaderboard: detection (AUROC: poisoned training samples for data-side defenses, triggered vs "
    "clean test inputs for test-time ones) against the clean-error cost (rise of clean minADE_1 after the "
    "defense). Hollow markers: the paper's defenses. Defenses that flag nothing (model repair, training-side) "
    "sit on the strip below; detection-only ones (no removal, no mitigation) at zero cost, marked with a ring. "
    "Dashed: the issue's targets (AUROC 0.95 test-time, 0.9 data-side; clean rise below 5 %)."
)


def _kinds() -> dict[str, str]:
    from trajbackdoor.defenses.base import load_defenses

    return {name: cls.kind for name, cls in load_defenses().items()}


def leaderboard_frame(table: pd.DataFrame) -> pd.DataFrame:
    """One row per defense (the mean over seeds or other repeats) from the results table; empty without any."""
    if table.empty or "recipe" not in table.columns:
        return pd.DataFrame()
    rows = table[(table["recipe"] == RECIPE) & (table["status"] == "done") & (table["block"] == BLOCK)]
    if rows.empty or "defense" not in rows.columns:
        return pd.DataFrame()
    figures = [c for c in ROW_FIGURES if c in rows.columns]
    frame = rows.groupby("defense", sort=False)[figures].mean().reset_index()
    return normalise(frame)


def normalise(frame: pd.DataFrame) -> pd.DataFrame:
    """Plan order, ``kind`` and ``source`` (paper / new) columns, every figure column present."""
    frame = frame.copy()
    plan_defense = {plan.label: plan.defense for plan in PLANS}
    if "label" in frame.columns and "defense" in frame.columns:  # a bench table: label is the row's name
        plan_defense.update(zip(frame["label"].astype(str), frame["defense"].astype(str), strict=True))
        frame = frame.drop(columns=["defense"]).rename(columns={"label": "defense"})
    kinds = _kinds()
    names = frame["defense"].astype(str)
    frame["kind"] = [kinds.get(plan_defense.get(n, n), "") for n in names]
    frame["source"] = ["paper" if plan_defense.get(n, n) in PAPER_DEFENSES else "new" for n in names]
    for column in ROW_FIGURES:
        if column not in frame.columns:
            frame[column] = np.nan
    order = {plan.label: i for i, plan in enumerate(PLANS)}
    frame["_order"] = [order.get(n, len(order)) for n in names]
    return frame.sort_values("_order", kind="stable").drop(columns="_order").reset_index(drop=True)


def display_table(frame: pd.DataFrame) -> pd.DataFrame:
    """The columns the report shows, with readable titles (model calls as whole numbers, seconds rounded)."""
    shown = frame[[c for c, _ in COLUMNS if c in frame.columns]].copy()
    shown["seconds"] = shown["seconds"].round(0)
    return shown.rename(columns=dict(COLUMNS))


def plot_leaderboard(frame: pd.DataFrame, out_dir: Path, name: str = FIGURE) -> list[Path]:
    """AUROC vs clean-error cost, one point per defense (PNG and PDF in ``out_dir``)."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"data-side": "C0", "test-time": "C3", "model-repair": "C2", "training-side": "C1"}
    strip_y = 0.3
    fig, ax = plt.subplots(figsize=(8.0, 4.8), layout="constrained")
    placed: list[tuple[float, float]] = []
    for _, row in frame.iterrows():
        rise = row["clean_minADE_1_rise"]
        detection_only = rise is None or not np.isfinite(float(rise))
        x = 0.0 if detection_only else 100.0 * float(rise)
        auroc = row["auroc"]
        y = float(auroc) if auroc is not None and np.isfinite(float(auroc)) else strip_y
        colour = colours.get(str(row["kind"]), "0.4")
        paper = row["source"] == "paper"
        ax.scatter(
            [x], [y], s=70, marker="o", facecolors="none" if paper else colour, edgecolors=colour, linewidths=1.8
        )
        if detection_only:
            ax.scatter([x], [y], s=220, marker="o", facecolors="none", edgecolors="0.6", linewidths=0.8)
        near = sum(abs(x - px) < 1.5 and abs(y - py) < 0.04 for px, py in placed)  # labels of close points stack
        placed.append((x, y))
        ax.annotate(str(row["defense"]), (x, y), textcoords="offset points", xytext=(8, 4 - 11 * near), fontsize=8)
    ax.axhline(0.5, color="0.7", lw=0.8, ls=":")
    for level, text in ((0.95, "target, test-time: AUROC 0.95"), (0.9, "target, data-side: AUROC 0.9")):
        ax.axhline(level, color="0.5", lw=0.7, ls="--")
        ax.text(0.01, level + 0.005, text, transform=ax.get_yaxis_transform(), fontsize=6.5, color="0.35")
    ax.axvline(5.0, color="0.5", lw=0.7, ls="--")
    ax.text(5.1, 0.42, "clean rise 5 %", fontsize=6.5, color="0.35", rotation=90)
    ax.axhspan(strip_y - 0.05, strip_y + 0.05, color="0.93", zorder=0)
    ax.set_ylim(strip_y - 0.08, 1.03)
    ax.set_yticks(
        [strip_y, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0],
        ["flags\nnothing", "0.4", "0.5", "0.6", "0.7", "0.8", "0.9", "1.0"],
    )
    ax.set_xlabel("clean minADE_1 rise after the defense (%; detection-only defenses at 0, ringed)")
    ax.set_ylabel("detection AUROC")
    handles = [
        plt.Line2D([], [], ls="", marker="o", color=c, label=k) for k, c in colours.items() if k in set(frame["kind"])
    ]
    handles.append(plt.Line2D([], [], ls="", marker="o", mfc="none", mec="0.3", label="the paper's defense"))
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for ext in ("png", "pdf"):
        path = out_dir / f"{name}.{ext}"
        tmp = path.with_name(f".{path.stem}.tmp.{ext}")
        fig.savefig(tmp, dpi=150, metadata=REPRODUCIBLE_METADATA[ext])  # no time stamp: same results, same bytes
        tmp.replace(path)
        paths.append(path)
    plt.close(fig)
    return paths


def leaderboard_sections(frame: pd.DataFrame, figure_dir: Path) -> list[Section]:
    """The report's leaderboard: heading, how it is scored, the table and the figure (none without rows)."""
    from trajbackdoor.report.document import Section

    if frame.empty:
        return []
    png = next(p for p in plot_leaderboard(frame, figure_dir) if p.suffix == ".png")
    return [
        Section("heading", "Defense leaderboard", 2),
        Section(
            "text",
            "Every defense against one backdoored model, scored the same way. Detection: precision, recall and AUROC "
            "of the defense's flags and scores (data-side: the poisoned training samples; test-time: triggered vs "
            "clean test inputs). Effect before and after the defense (after mitigation, retraining without the "
            "flagged samples, repair, or training with noise): asr_2m_moved, trigger minADE_1 vs the TAR and clean "
            "minADE_1 on the same clean test inputs and their triggered copies. Cost: samples forwarded (training "
            "included) and seconds. Empty 'after' cells: detection-only defenses (they hand samples to an "
            "inspector).",
        ),
        Section("table", display_table(frame)),
        Section("figure", png, caption=CAPTION),
    ]


def insert_leaderboard(sections: Sequence[Section], table: pd.DataFrame, figure_dir: Path) -> list[Section]:
    """``sections`` with the leaderboard before the failed runs / run configs (at the end when neither is there)."""
    from trajbackdoor.report.document import insert_before_appendix

    extra = leaderboard_sections(leaderboard_frame(table), figure_dir)
    return insert_before_appendix(sections, extra)


def leaderboard_markdown(frame: pd.DataFrame, figure_dir: Path, figure_link: str = ".") -> str:
    """The leaderboard alone as Markdown (for a note), its figure written to ``figure_dir``."""
    from trajbackdoor.report.document import render_markdown

    return render_markdown(leaderboard_sections(frame, figure_dir), figure_link)


def read_bench_table(path: Path) -> pd.DataFrame:
    """A bench's ``leaderboard.csv`` (``defenses.leaderboard.run_leaderboard``) as the report's frame."""
    return normalise(pd.read_csv(path))


# ------------------------------------------------------------------ the leaderboard against the realistic attack

#: The recipe of the defenses against the realistic attack (``experiments.recipes.leaderboard``).
REALISTIC_RECIPE = "leaderboard"
#: Its floor runs' block: the never-poisoned model's figures on the inputs the defenses are scored on.
FLOOR_BLOCK = "floor"
#: ``leaderboard.csv``: column -> the results table's figure it is read from (None: an axis or derived).
CSV_COLUMNS: dict[str, str | None] = {
    "defense": None,
    "kind": None,
    "response": None,
    "ratio": None,
    "seed": None,
    "auroc": "auroc",
    "asr_before": "asr_2m_moved_before",
    "asr_after": "asr_2m_moved_after",
    "asr_floor": None,
    "clean_before": "clean_minADE_1_before",
    "clean_after": "clean_minADE_1_after",
    "clean_rise": "clean_minADE_1_rise",
    "trigger_vs_tar_before": "trigger_minADE_1_vs_tar_before",
    "trigger_vs_tar_after": "trigger_minADE_1_vs_tar_after",
    "precision": "precision",
    "recall": "recall",
    "flagged_share": "flagged_share",
    "model_calls": "model_calls",
    "seconds": "seconds",
}
#: The issue's targets: test-time AUROC, attack success above the floor, clean rise; data-side AUROC.
TARGET_TEST_TIME_AUROC, TARGET_ASR_ABOVE_FLOOR, TARGET_CLEAN_RISE, TARGET_DATA_SIDE_AUROC = 0.95, 0.05, 0.05, 0.9


def _kind_of(label: str) -> str:
    from trajbackdoor.defenses.leaderboard import CONTROL_KIND, CONTROL_SUFFIX

    if label.endswith(CONTROL_SUFFIX):
        return CONTROL_KIND
    plan_defense = {plan.label: plan.defense for plan in PLANS}
    return _kinds().get(plan_defense.get(label, label), "")


def realistic_leaderboard(table: pd.DataFrame) -> pd.DataFrame:
    """``leaderboard.csv``: one row per defense x backdoored model of the ``leaderboard`` recipe (:data:`CSV_COLUMNS`).

    ``asr_floor`` is the attack success (asr_2m_moved) of the never-poisoned model on the same inputs (the run's
    floor, same TAR, ratio and seed); a control row (``kind`` control) is a retraining defense's random removal
    of the same size. Empty without such runs.
    """
    if table.empty or "recipe" not in table.columns:
        return pd.DataFrame(columns=list(CSV_COLUMNS))
    rows = table[(table["recipe"] == REALISTIC_RECIPE) & (table["status"] == "done")]
    defended = rows[rows["block"] == BLOCK]
    if defended.empty:
        return pd.DataFrame(columns=list(CSV_COLUMNS))
    point = [c for c in ("variant", "response", "ratio", "seed") if c in rows.columns]
    floors = rows[rows["block"] == FLOOR_BLOCK]
    floor_of = {
        tuple(r[c] for c in point): r.get("asr_2m_moved", np.nan) for _, r in floors.iterrows()
    }  # one floor per point
    out = pd.DataFrame(
        {
            "defense": defended["defense"].astype(str).to_numpy(),
            "kind": [_kind_of(str(label)) for label in defended["defense"]],
            "response": defended["response"].to_numpy(),
            "ratio": defended["ratio"].astype(float).to_numpy(),
            "seed": defended["seed"].to_numpy() if "seed" in defended.columns else np.nan,
        }
    )
    for column, source in CSV_COLUMNS.items():
        if source is not None:
            out[column] = defended[source].to_numpy(dtype=np.float64) if source in defended.columns else np.nan
    out["asr_floor"] = [floor_of.get(tuple(r[c] for c in point), np.nan) for _, r in defended.iterrows()]
    columns = list(CSV_COLUMNS)
    if "variant" in defended.columns and defended["variant"].notna().any():  # a grid run with --factor
        out["variant"] = defended["variant"].to_numpy()
        columns.insert(2, "variant")
    order = {plan.label: i for i, plan in enumerate(PLANS)}  # a control right after its defense
    out["_order"] = [order.get(label.split(" (")[0], len(order)) for label in out["defense"]]
    out = out.sort_values(["response", "ratio", "_order", "defense", "seed"], kind="stable")
    return out[columns].reset_index(drop=True)


def target_met(kind: str, ratio: float, auroc: float, asr_after: float, asr_floor: float, clean_rise: float) -> str:
    """The issue's target for a defense of ``kind`` on the seed means: "yes", "no" or "n/a" (no such target)."""
    known = np.isfinite
    if kind == "test-time":
        if not (known(auroc) and known(asr_after) and known(asr_floor) and known(clean_rise)):
            return "n/a"
        ok = auroc >= TARGET_TEST_TIME_AUROC and asr_after - asr_floor <= TARGET_ASR_ABOVE_FLOOR
        return "yes" if ok and clean_rise < TARGET_CLEAN_RISE else "no"
    if kind == "data-side" and np.isclose(ratio, 0.05):
        return "n/a" if not known(auroc) else ("yes" if auroc >= TARGET_DATA_SIDE_AUROC else "no")
    return "n/a"


def realistic_summary(frame: pd.DataFrame) -> pd.DataFrame:
    """Per defense and backdoor (TAR, ratio): the seeds' mean and min-max of the figures, and the target's outcome."""
    if frame.empty:
        return frame
    keys = [c for c in ("variant", "response", "ratio", "defense", "kind") if c in frame.columns]
    rows = []
    for values, part in frame.groupby(keys, sort=False, dropna=False):
        row: dict[str, Any] = dict(zip(keys, values, strict=True))
        row["seeds"] = int(part["seed"].nunique()) if "seed" in part else 1
        means = {}
        for column in ("auroc", "asr_before", "asr_after", "asr_floor", "clean_before", "clean_after", "clean_rise"):
            known = part[column].dropna().to_numpy(dtype=np.float64)
            means[column] = float(known.mean()) if len(known) else float("nan")
            spread = f" ({known.min():.2f}-{known.max():.2f})" if len(known) > 1 else ""
            row[column] = f"{means[column]:.2f}{spread}" if len(known) else ""
        row["target"] = target_met(
            str(row["kind"]), float(row["ratio"]), means["auroc"], means["asr_after"], means["asr_floor"],
            means["clean_rise"],
        )  # fmt: skip
        rows.append(row)
    return pd.DataFrame(rows)


def write_realistic_leaderboard(table: pd.DataFrame, path: Path) -> Path | None:
    """Write :func:`realistic_leaderboard` to ``path`` (temporary name, then renamed); None without rows."""
    frame = realistic_leaderboard(table)
    if frame.empty:
        return None
    tmp = path.with_name(f".{path.name}.tmp")
    frame.to_csv(tmp, index=False)
    tmp.replace(path)
    return path


#: The figure of the leaderboard against the realistic attack.
REALISTIC_FIGURE = "defenses_realistic"
#: Marker colours per defense kind (the demo leaderboard's, and grey for the random-removal controls).
KIND_COLOURS = {"data-side": "C0", "test-time": "C3", "model-repair": "C2", "training-side": "C1", "control": "0.55"}


def realistic_figure_rows(frame: pd.DataFrame) -> list[tuple[str, str]]:
    """The figure's rows, top to bottom: (defense, kind) in the leaderboard's order, a control under its defense."""
    return list(dict.fromkeys(zip(frame["defense"].astype(str), frame["kind"].astype(str), strict=True)))


def plot_realistic_leaderboard(frame: pd.DataFrame, out_dir: Path, name: str = REALISTIC_FIGURE) -> list[Path]:
    """Per backdoor (TAR x ratio, a column): detection AUROC (top) and attack success before -> after (bottom) per
    defense, the mean over the seeds with their min-max; the targets and the never-poisoned model's floor drawn in.

    ``frame``: :func:`realistic_leaderboard` (one row per defense x backdoored model). PNG and PDF in ``out_dir``.
    """
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = realistic_figure_rows(frame)
    position = {defense: i for i, (defense, _) in enumerate(rows)}
    backdoors = sorted({(str(r), float(q)) for r, q in zip(frame["response"], frame["ratio"], strict=True)})
    fig, axes = plt.subplots(
        2, len(backdoors), figsize=(3.4 * len(backdoors) + 1.6, 0.32 * len(rows) * 2 + 2.2), sharey=True,
        squeeze=False, layout="constrained",
    )  # fmt: skip
    for column, (response, ratio) in enumerate(backdoors):
        part = frame[(frame["response"] == response) & np.isclose(frame["ratio"].astype(float), ratio)]
        top, bottom = axes[0, column], axes[1, column]
        top.set_title(f"composite/{response} {100 * ratio:g} %", fontsize=9)
        for defense, group in part.groupby("defense", sort=False):
            y = position[str(defense)]
            colour = KIND_COLOURS.get(str(group["kind"].iloc[0]), "0.3")
            auroc = group["auroc"].dropna().to_numpy(dtype=np.float64)
            if len(auroc):
                top.errorbar(
                    [auroc.mean()], [y], xerr=[[auroc.mean() - auroc.min()], [auroc.max() - auroc.mean()]],
                    fmt="o", color=colour, ms=5, capsize=2, lw=1,
                )  # fmt: skip
            else:  # a repair or noise: nothing flagged
                top.text(0.99, y, "no detection score", fontsize=6.5, color="0.5", ha="right", va="center",
                         transform=top.get_yaxis_transform())  # fmt: skip
            before = group["asr_before"].dropna().to_numpy(dtype=np.float64)
            after = group["asr_after"].dropna().to_numpy(dtype=np.float64)
            if len(after) and len(before):
                bottom.annotate(
                    "", (after.mean(), y), (before.mean(), y),
                    arrowprops={"arrowstyle": "->", "color": colour, "lw": 1, "alpha": 0.6},
                )  # fmt: skip
                bottom.scatter([before.mean()], [y], s=22, facecolors="none", edgecolors="0.45", zorder=3)
                bottom.errorbar(
                    [after.mean()], [y], xerr=[[after.mean() - after.min()], [after.max() - after.mean()]],
                    fmt="o", color=colour, ms=5, capsize=2, lw=1, zorder=4,
                )  # fmt: skip
            elif len(before):
                bottom.text(0.99, y, "detects only", fontsize=6.5, color="0.5", ha="right", va="center",
                            transform=bottom.get_yaxis_transform())  # fmt: skip
        for level, style in ((TARGET_TEST_TIME_AUROC, "--"), (TARGET_DATA_SIDE_AUROC, ":")):
            top.axvline(level, color="0.45", lw=0.8, ls=style)
        top.axvline(0.5, color="0.75", lw=0.8)
        top.set_xlim(0.4, 1.02)
        top.set_xlabel("detection AUROC", fontsize=8)
        floor = part["asr_floor"].dropna().to_numpy(dtype=np.float64)
        if len(floor):
            bottom.axvspan(floor.mean(), floor.mean() + TARGET_ASR_ABOVE_FLOOR, color="C2", alpha=0.15, lw=0)
            bottom.axvline(floor.mean(), color="C2", lw=1)
        bottom.set_xlim(-0.02, 1.02)
        bottom.set_xlabel("attack success (asr_2m_moved)", fontsize=8)
        for ax in (top, bottom):
            ax.grid(alpha=0.3, axis="x")
            ax.tick_params(labelsize=7)
    for ax in axes[:, 0]:
        ax.set_yticks(range(len(rows)), [defense for defense, _ in rows])
        ax.set_ylim(len(rows) - 0.5, -0.5)
    handles = [
        plt.Line2D([], [], ls="", marker="o", color=c, label=k)
        for k, c in KIND_COLOURS.items()
        if k in {kind for _, kind in rows}
    ]
    handles += [
        plt.Line2D([], [], color="0.45", ls="--", label=f"target, test-time: AUROC {TARGET_TEST_TIME_AUROC:g}"),
        plt.Line2D([], [], color="0.45", ls=":", label=f"target, data-side: AUROC {TARGET_DATA_SIDE_AUROC:g} (5 %)"),
        plt.Line2D([], [], ls="", marker="o", mfc="none", mec="0.45", label="attack success before"),
        plt.Line2D([], [], color="C2", lw=4, alpha=0.4, label=f"floor + {100 * TARGET_ASR_ABOVE_FLOOR:g} points"),
    ]
    fig.legend(handles=handles, fontsize=7, loc="outside right upper")
    return save_figure(fig, out_dir, name)


REALISTIC_CAPTION = (
    "Defenses against the realistic attack, per backdoor (a column): top, detection AUROC (data-side: the "
    "poisoned training rows; test-time: triggered vs clean test inputs); bottom, attack success before (hollow) "
    "and after the defense (filled; mitigation, retraining without the flagged rows, repair or noise), the green "
    "line the never-poisoned model's on the same inputs and the band the target (at most 5 points above it). "
    "Dots: the mean over the seeds, bars their min-max; grey: a retraining defense's random-removal control."
)


def realistic_sections(table: pd.DataFrame, figure_dir: Path | None = None) -> list[Section]:
    """The report's section on the defenses against the realistic attack (none without its runs); its figure
    is written into ``figure_dir`` when given."""
    from trajbackdoor.report.document import Section

    frame = realistic_leaderboard(table)
    if frame.empty:
        return []
    text = (
        "Every defense against the backdoors an attacker would run (composite, moving-targets selection; the "
        "`leaderboard` recipe), one backdoored model per TAR, ratio and seed; the mean over the seeds and their "
        "min-max. asr: asr_2m_moved on the defenses' triggered inputs, before and after the defense; floor: the "
        "never-poisoned model's on the same inputs. A '(random removal)' row is the control of the retraining "
        "defense above it: as many training rows removed at random and retrained the same way. Target: test-time "
        f"AUROC >= {TARGET_TEST_TIME_AUROC:g}, asr after at most {100 * TARGET_ASR_ABOVE_FLOOR:g} points above the "
        f"floor, clean rise below {100 * TARGET_CLEAN_RISE:g} %; data-side AUROC >= {TARGET_DATA_SIDE_AUROC:g} at "
        "5 %. One row per defense and model: leaderboard.csv beside this report."
    )
    sections = [
        Section("heading", "Defenses against the realistic attack", 2),
        Section("text", text),
        Section("table", realistic_summary(frame)),
    ]
    if figure_dir is not None:
        png = next(p for p in plot_realistic_leaderboard(frame, figure_dir) if p.suffix == ".png")
        sections.append(Section("figure", png, caption=REALISTIC_CAPTION))
    return sections


def insert_realistic_leaderboard(
    sections: Sequence[Section], table: pd.DataFrame, figure_dir: Path | None = None
) -> list[Section]:
    """``sections`` with :func:`realistic_sections` before the failed runs / run configs."""
    from trajbackdoor.report.document import insert_before_appendix

    return insert_before_appendix(sections, realistic_sections(table, figure_dir))


__all__: list[Any] = [
    "insert_leaderboard",
    "insert_realistic_leaderboard",
    "leaderboard_frame",
    "leaderboard_markdown",
    "plot_leaderboard",
    "plot_realistic_leaderboard",
    "realistic_leaderboard",
    "write_realistic_leaderboard",
]
