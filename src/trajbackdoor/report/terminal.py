"""Results on a terminal: rich tables of a dataset summary and of a defense's outcome.

Shared by the commands (``data info``, ``defend``) and ``trajbackdoor demo``, which prints the same
tables in its story; the library computes what they show (:mod:`trajbackdoor.report.summary`,
:mod:`trajbackdoor.defenses.runner`).
"""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.table import Table

if TYPE_CHECKING:
    from trajbackdoor.defenses.runner import DefenseOutcome


def _fmt_stat(value: float) -> str:
    return "-" if isinstance(value, float) and math.isnan(value) else f"{value:.2f}"


def _stats_table(title: str, rows: dict[str, dict[str, float]]) -> Table:
    table = Table(title=title, title_justify="left")
    table.add_column("quantity")
    for column in ("count", "mean", "p5", "p50", "p95", "max"):
        table.add_column(column, justify="right")
    for name, stats in rows.items():
        table.add_row(name, str(stats["count"]), *(_fmt_stat(stats[c]) for c in ("mean", "p5", "p50", "p95", "max")))
    return table


def summarise_source(source: dict[str, Any], max_chars: int = 60) -> str:
    """The source record in a few lines: short values as they are, long ones (command lines, per-run
    records) as their size; ``data info --json`` prints all of it."""
    if not source:
        return "-"
    parts = []
    for key, value in sorted(source.items()):
        text = json.dumps(value, default=str) if isinstance(value, (dict, list, tuple)) else str(value)
        if len(text) > max_chars:
            if isinstance(value, dict):
                text = f"<{len(value)} entr{'y' if len(value) == 1 else 'ies'}>"
            elif isinstance(value, (list, tuple)):
                text = f"<{len(value)} item{'' if len(value) == 1 else 's'}>"
            else:
                text = text[: max_chars - 1] + "…"
        parts.append(f"{key}={text}")
    return ", ".join(parts) + " (all of it: --json)"


def print_dataset_summary(summary: dict[str, Any], console: Console) -> None:
    """Print a summary from :func:`trajbackdoor.report.summary.summarize_dataset` as tables."""
    overview = Table(title=f"dataset {summary['path']}", title_justify="left", show_header=False)
    overview.add_column("field")
    overview.add_column("value")
    overview.add_row("kind", str(summary["kind"]))
    overview.add_row("samples", str(summary["n_samples"]))
    overview.add_row("splits", ", ".join(f"{k}: {v}" for k, v in summary["splits"].items()))
    overview.add_row("scenes / maps", f"{summary['scenes']} / {summary['maps']}")
    config = summary["config"]
    overview.add_row(
        "sampling",
        f"dt {config.get('dt_s')} s, history {config.get('history_frames')} frames, "
        f"future {config.get('future_frames')} frames",
    )
    target = summary["target"]
    overview.add_row("targets fully observed", f"history {target['full_history']}, future {target['full_future']}")
    skipped = summary["skipped"]
    overview.add_row("skipped", ", ".join(f"{k}: {v}" for k, v in sorted(skipped.items())) or "none")
    source = summary["source"]
    overview.add_row("source", summarise_source(source))
    overview.add_row("code version", str(summary["code_version"]))
    console.print(overview)

    shapes = Table(title="arrays", title_justify="left")
    shapes.add_column("name")
    shapes.add_column("shape")
    shapes.add_column("dtype")
    for name, shape in summary["shapes"].items():
        shapes.add_row(name, str(tuple(shape)), summary["dtypes"][name])
    console.print(shapes)

    console.print(
        _stats_table(
            "target motion and sample content",
            {
                "history speed (m/s)": target["history_speed_mps"],
                "future speed (m/s)": target["future_speed_mps"],
                "history path length (m)": target["history_path_m"],
                "future path length (m)": target["future_path_m"],
                "agents per sample": summary["agents_per_sample"],
                "lanes per sample": summary["lanes_per_sample"],
            },
        )
    )
    poison = summary.get("poison")
    if poison:
        table = Table(title=f"poison overlay: {poison['n_poisoned']} samples on {poison['base']}", title_justify="left")
        keys = [
            k
            for k in ("trigger", "response")
            if poison["by_trigger_response"] and k in poison["by_trigger_response"][0]
        ]
        for key in keys:
            table.add_column(key)
        table.add_column("count", justify="right")
        for row in poison["by_trigger_response"]:
            table.add_row(*(str(row[k]) for k in keys), str(row["count"]))
        console.print(table)
        if poison["by_split"]:
            console.print("poisoned by split: " + ", ".join(f"{k}: {v}" for k, v in poison["by_split"].items()))
        if poison.get("n_tar_within_2m_of_truth") is not None:
            console.print(
                f"TAR within 2 m of the truth at 6 s (free attack hits, teach nothing): "
                f"{poison['n_tar_within_2m_of_truth']} of {poison['n_poisoned']}"
            )
        if poison["settings"]:
            console.print("settings: " + ", ".join(f"{k}={v}" for k, v in sorted(poison["settings"].items())))


def print_defense_outcome(outcome: DefenseOutcome, console: Console) -> None:
    """The report's summary and, for a poisoned dataset, its scores against the manifest."""
    report = outcome.report
    console.print(f"[bold]{report.defense}[/] on {report.split}: {len(report)} samples, {report.n_flagged} flagged")
    for key, value in report.summary.items():
        console.print(f"  {key}: {_fmt(value)}")
    if outcome.evaluation is not None:
        ev = outcome.evaluation
        console.print(
            f"  vs manifest: precision {_fmt(ev.precision)}  recall {_fmt(ev.recall)}  AUROC {_fmt(ev.auroc)}  "
            f"inspected for 90 % recall {_fmt(ev.inspected_share_for_recall.get('0.9'))}"
        )


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "n/a" if value != value else f"{value:.4g}"
    return "n/a" if value is None else str(value)
