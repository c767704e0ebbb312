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
        fig.savefig(tmp, dpi=150)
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
    extra = leaderboard_sections(leaderboard_frame(table), figure_dir)
    out = list(sections)
    where = next(
        (
            i
            for i, s in enumerate(out)
            if s.kind == "heading" and s.level == 2 and s.content in ("Failed runs", "Run configs")
        ),
        len(out),
    )
    return [*out[:where], *extra, *out[where:]]


def leaderboard_markdown(frame: pd.DataFrame, figure_dir: Path, figure_link: str = ".") -> str:
    """The leaderboard alone as Markdown (for a note), its figure written to ``figure_dir``."""
    from trajbackdoor.report.document import render_markdown

    return render_markdown(leaderboard_sections(frame, figure_dir), figure_link)


def read_bench_table(path: Path) -> pd.DataFrame:
    """A bench's ``leaderboard.csv`` (``defenses.leaderboard.run_leaderboard``) as the report's frame."""
    return normalise(pd.read_csv(path))


__all__: list[Any] = ["insert_leaderboard", "leaderboard_frame", "leaderboard_markdown", "plot_leaderboard"]
