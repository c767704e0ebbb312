"""``trajbackdoor data simulate``: a dataset of SUMO-simulated traffic (the embedded default source)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, TaskID, TextColumn, TimeElapsedColumn

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console, make_progress, show_value
from trajbackdoor.core.errors import ConfigError


def register(app: CliApp) -> None:
    data = app.group("data", "Build, import and inspect datasets.")

    @data.command("simulate")
    def simulate(
        out: Path = typer.Option(..., "--out", help="New dataset folder (must not exist)."),
        network: str = typer.Option("grid", "--network", help="grid, braunschweig, ingolstadt or drt."),
        minutes: float | None = typer.Option(
            None, "--minutes", help="Simulated minutes of the train run (val, test: nuScenes shares of it)."
        ),
        preset: str | None = typer.Option(
            None, "--preset", help="tiny (tests), demo (~20k train samples) or paper (~32k/8.5k/9k); default demo."
        ),
        seed: int = typer.Option(0, "--seed", help="Seed; each split runs with its own seed derived from it."),
        strict: bool = typer.Option(False, "--strict", help="Fail when any sample is skipped."),
        jobs: int | None = typer.Option(None, "--jobs", min=1, help="SUMO runs at once (default: CPU count, <= 4)."),
    ) -> None:
        """Simulate traffic with SUMO (separate runs per split) and write target-centric samples."""
        from trajbackdoor.core.io import check_output_free
        from trajbackdoor.data.sources import sumo

        if minutes is not None and preset is not None:
            raise ConfigError("give --minutes or --preset, not both")
        sumo.network_spec(network)
        check_output_free(out)
        per_split = sumo.split_minutes(network, minutes=minutes, preset=preset)
        console = make_console(stderr=True)
        columns = (TextColumn("{task.description:<16}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        with make_progress(*columns, console=console, transient=False) as progress:
            tasks: dict[str, TaskID] = {}

            def report(step: str, done: float, total: float) -> None:
                if step not in tasks:
                    tasks[step] = progress.add_task(step, total=total)
                progress.update(tasks[step], completed=done, total=total)

            path = sumo.simulate_dataset(
                out, network=network, minutes=per_split, seed=seed, strict=strict, progress=report, jobs=jobs
            )
        from trajbackdoor.data.dataset import load_dataset

        dataset = load_dataset(path)
        splits = ", ".join(f"{s} {n}" for s, n in dataset.info["splits"].items())
        skipped = show_value(dataset.info["skipped"]) if dataset.info["skipped"] else "none"
        console.print(f"wrote {path}: {len(dataset)} samples ({splits}); skipped: {skipped}")
