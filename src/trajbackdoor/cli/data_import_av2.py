"""``trajbackdoor data import av2``: an Argoverse 2 motion-forecasting split folder -> a dataset directory."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console, make_progress


def register(app: CliApp) -> None:
    group = app.group("data import", "Import real datasets into the dataset format.")
    app.group("data", "Build, import and inspect datasets.")

    @group.command("av2")
    def av2(
        src: Path = typer.Argument(..., help="A folder of AV2 scenario folders (as AV2 ships a split)."),
        out: Path = typer.Option(..., "--out", help="New dataset directory (must not exist)."),
        split: str | None = typer.Option(
            None, help="Dataset split of every sample: train, val or test (default: the folder's name)."
        ),
        strict: bool = typer.Option(
            False, "--strict", help="Fail on the first skipped scenario instead of counting it."
        ),
        limit: int | None = typer.Option(None, "--limit", min=1, help="Import only the first N scenarios."),
        loader: str = typer.Option(
            "fast", help="Track loader: fast (column-wise) or av2 (av2's load_argoverse_scenario_parquet)."
        ),
        jobs: int = typer.Option(1, "--jobs", min=1, help="Worker processes loading scenarios."),
    ) -> None:
        """Import Argoverse 2 scenarios (focal track = target, 2 Hz, present at 4.9 s) through av2."""
        from trajbackdoor.core.io import check_output_free
        from trajbackdoor.data.sources.av2 import import_av2, infer_split, scenario_dirs

        check_output_free(out)
        split = split or infer_split(src)
        dirs = scenario_dirs(src)
        n_dirs = min(len(dirs), limit) if limit else len(dirs)
        console = make_console(stderr=True)
        with make_progress(
            TextColumn("importing"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
        ) as progress:
            task = progress.add_task("scenarios", total=n_dirs)
            report = import_av2(
                src,
                out,
                split=split,
                strict=strict,
                limit=limit,
                loader=loader,
                jobs=jobs,
                progress=lambda done: progress.update(task, completed=done),
            )
        skipped = ", ".join(f"{reason}: {count}" for reason, count in sorted(report.skipped.items())) or "none"
        make_console(soft_wrap=True).print(
            f"wrote {report.n_samples} samples from {report.counts['n_scenarios']} scenarios to {report.path}; "
            f"skipped: {skipped}; successors outside the local maps dropped: {report.counts['dropped_successors']}"
        )
