"""``trajbackdoor data info``: what a dataset (clean or poisoned) holds, as rich tables or JSON."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console
from trajbackdoor.report.terminal import print_dataset_summary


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
            print_dataset_summary(summary, make_console())
