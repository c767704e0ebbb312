"""``trajbackdoor plot scene``: draw one sample of a dataset (clean or poisoned) to a PNG."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from trajbackdoor.cli import CliApp


def register(app: CliApp) -> None:
    group = app.group("plot", "Figures of datasets, predictions and results.")

    @group.command("scene")
    def scene(
        dataset_dir: Path = typer.Argument(..., metavar="DIR", help="A dataset directory (clean or poisoned)."),
        index: int = typer.Option(0, "--index", help="Sample index (row of the dataset)."),
        out: Path = typer.Option(..., "--out", help="Output image file (.png)."),
    ) -> None:
        """Drivable area, lanes with direction, agents' history (solid) and future (dashed), target highlighted."""
        from trajbackdoor.data.dataset import load_dataset
        from trajbackdoor.report.scenes import plot_dataset_scene

        path = plot_dataset_scene(load_dataset(dataset_dir), index, out)
        Console().print(f"wrote {path}")
