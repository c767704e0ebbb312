"""``trajbackdoor data info``: what a dataset (clean or poisoned) holds, as rich tables or JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.table import Table

from trajbackdoor.cli.app import CliApp


def _fmt(value: float) -> str:
    return "-" if isinstance(value, float) and math.isnan(value) else f"{value:.2f}"


def _stats_table(title: str, rows: dict[str, dict[str, float]]) -> Table:
    table = Table(title=title, title_justify="left")
    table.add_column("quantity")
    for column in ("count", "mean", "p5", "p50", "p95", "max"):
        table.add_column(column, justify="right")
    for name, stats in rows.items():
        table.add_row(name, str(stats["count"]), *(_fmt(stats[c]) for c in ("mean", "p5", "p50", "p95", "max")))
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


def render(summary: dict[str, Any], console: Console) -> None:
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


def register(app: CliApp) -> None:
    group = app.group("data", "Build, import and inspect datasets.")

    @group.command("info")
    def info(
        dataset_dir: Path = typer.Argument(..., metavar="DIR", help="A dataset directory (clean or poisoned)."),
        as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON instead of tables."),
    ) -> None:
        """Counts per split, shapes, target speed and path length, agents and lanes per sample, skips, poison."""
        from trajbackdoor.data.dataset import load_dataset
        from trajbackdoor.report.summary import summarize_dataset

        summary = summarize_dataset(load_dataset(dataset_dir))
        if as_json:
            typer.echo(json.dumps(summary, indent=2, default=str))
        else:
            render(summary, Console())
