"""``trajbackdoor data import scenarionet``: ScenarioNet scenario pickles -> a dataset directory."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console, make_progress
from trajbackdoor.core.errors import ConfigError


def register(app: CliApp) -> None:
    group = app.group("data import", "Import real datasets into the dataset format.")
    app.group("data", "Build, import and inspect datasets.")

    @group.command("scenarionet")
    def scenarionet(
        src: Path = typer.Argument(..., help="A ScenarioNet scenario file (.pkl) or a folder of them."),
        out: Path = typer.Option(..., "--out", help="New dataset directory (must not exist)."),
        split: str = typer.Option("val", help="Split of every imported sample (nuScenes mini val -> val)."),
        strict: bool = typer.Option(False, "--strict", help="Fail on the first skipped target instead of counting it."),
        limit: int | None = typer.Option(None, "--limit", min=1, help="Import only the first N files."),
        target_types: str = typer.Option("vehicle", help="Comma-separated agent types to predict."),
        present_index: int | None = typer.Option(
            None, help="10 Hz index of the present (default: the file's current_time_index, else 20)."
        ),
    ) -> None:
        """Import ScenarioNet scenarios (nuScenes, Waymo, ... converted by ScenarioNet), read safely."""
        from trajbackdoor.core.io import check_output_free
        from trajbackdoor.data.sources.scenarionet import import_scenarionet, scenario_files

        check_output_free(out)

        types = tuple(t.strip() for t in target_types.split(",") if t.strip())
        if not types:
            raise ConfigError("--target-types: give at least one agent type")
        n_files = len(scenario_files(src)[:limit] if limit else scenario_files(src))
        console = make_console(stderr=True)
        with make_progress(
            TextColumn("importing"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
        ) as progress:
            task = progress.add_task("files", total=n_files)
            report = import_scenarionet(
                src,
                out,
                split=split,
                strict=strict,
                limit=limit,
                target_types=types,
                present_index=present_index,
                progress=lambda done: progress.update(task, completed=done),
            )
        skipped = ", ".join(f"{reason}: {count}" for reason, count in sorted(report.skipped.items())) or "none"
        make_console().print(
            f"wrote {report.n_samples} samples from {report.counts['n_files']} files "
            f"({report.counts['n_scenes']} scenes) to "
            f"{report.path}; skipped: {skipped}"
        )
