"""``trajbackdoor evaluate RUN --data DIR --split test``: metrics of a trained run on a split."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from trajbackdoor.cli import CliApp
from trajbackdoor.data.dataset import load_dataset
from trajbackdoor.evaluation import METRICS_FILE, evaluate_run

console = Console()


def register(app: CliApp) -> None:
    @app.root.command("evaluate")
    def evaluate_command(
        run: Annotated[Path, typer.Argument(help="run directory written by `trajbackdoor train`")],
        data: Annotated[Path, typer.Option("--data", help="dataset directory (clean or poisoned)")],
        split: Annotated[str, typer.Option("--split", help="split to evaluate: train, val or test")] = "test",
        out: Annotated[
            Path | None, typer.Option("--out", help="output folder (must not exist); default RUN/eval-SPLIT")
        ] = None,
        save_predictions: Annotated[
            bool, typer.Option("--save-predictions/--no-save-predictions", help="also write predictions.npz")
        ] = False,
        batch_size: Annotated[int, typer.Option("--batch-size", help="samples per inference batch")] = 256,
    ) -> None:
        """Predict SPLIT with the run's best weights; write metrics.json (minADE_1, minFDE_5, miss_rate_2m_5, ...)."""
        dataset = load_dataset(data)
        out_dir = out if out is not None else run / f"eval-{split}"
        values = evaluate_run(run, dataset, split, out_dir=out_dir, save_predictions=save_predictions,
                              batch_size=batch_size, progress=True)  # fmt: skip
        for name, value in values.items():
            console.print(f"  {name}: {'n/a' if math.isnan(value) else f'{value:.4g}'}")
        console.print(f"wrote {out_dir / METRICS_FILE}")
