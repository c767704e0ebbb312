"""``trajbackdoor plot learning-curve RUN [RUN ...] --out FILE``: a backdoor's learning curves, runs overlaid."""

from __future__ import annotations

from pathlib import Path

import typer

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console


def register(app: CliApp) -> None:
    group = app.group("plot", "Figures of datasets, predictions and results.")

    @group.command("learning-curve")
    def learning_curve(
        runs: list[Path] = typer.Argument(..., metavar="RUN...", help="Run directories trained on poisoned data."),
        out: Path = typer.Option(..., "--out", help="Output image file (.png, .pdf or .svg)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing image (else refused)."),
    ) -> None:
        """Per epoch: clean and triggered minADE_1 and the share following the TAR; best and last epoch marked."""
        from trajbackdoor.cli.plot import figure_free
        from trajbackdoor.evaluation.learning_curve import plot_learning_curves
        from trajbackdoor.training.config import LOG_FILE
        from trajbackdoor.training.log import read_log

        figure_free(out, overwrite)
        for run in runs:  # a garbage log.csv: one line naming it, before anything is drawn
            read_log(run / LOG_FILE)
        path = plot_learning_curves(list(runs), out)
        make_console().print(f"wrote {path}")
