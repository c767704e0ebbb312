"""``trajbackdoor train --data DIR --model NAME --out RUN``: train a model into a run directory."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console

#: The masking noises of :data:`trajbackdoor.defenses.masking.NOISES`, named here so that building the
#: CLI does not import torch (tests/test_cli_ux.py checks the two agree).
NOISE_NAMES = ("drop-past", "mask-half-past", "mask-agents")

console = make_console()


def register(app: CliApp) -> None:
    @app.root.command("train")
    def train_command(
        ctx: typer.Context,
        out: Annotated[Path, typer.Option("--out", help="run directory (must not exist, unless --resume)")],
        data: Annotated[Path | None, typer.Option("--data", help="dataset directory (clean or poisoned)")] = None,
        model: Annotated[str, typer.Option("--model", help="model name (see `trajbackdoor list models`)")] = (
            "autobot-ego"
        ),
        preset: Annotated[str, typer.Option("--preset", help="model size preset: small or paper")] = "small",
        modes: Annotated[int, typer.Option("--modes", help="number of predicted modes K")] = 5,
        epochs: Annotated[int, typer.Option("--epochs", help="training epochs")] = 10,
        batch_size: Annotated[int, typer.Option("--batch-size", help="samples per batch")] = 64,
        lr: Annotated[float, typer.Option("--lr", help="Adam learning rate (halved at epochs 10..50)")] = 7.5e-4,
        seed: Annotated[int, typer.Option("--seed", help="seed of initialisation, shuffling and noise")] = 0,
        noise: Annotated[
            str, typer.Option("--noise", help=f"masking noise on training batches: none, {', '.join(NOISE_NAMES)}")
        ] = "none",
        mirror: Annotated[
            bool, typer.Option("--mirror/--no-mirror", help="random y -> -y mirror of training samples")
        ] = False,
        limit_train: Annotated[
            int | None, typer.Option("--limit-train", help="use this many training samples (quick runs)")
        ] = None,
        limit_val: Annotated[int | None, typer.Option("--limit-val", help="use this many val samples")] = None,
        accelerator: Annotated[str, typer.Option("--accelerator", help="Lightning accelerator: cpu, gpu, auto")] = (
            "cpu"
        ),
        devices: Annotated[str, typer.Option("--devices", help="Lightning devices: a count, a list or auto")] = "1",
        num_workers: Annotated[int, typer.Option("--num-workers", help="data loader worker processes")] = 0,
        resume: Annotated[
            bool, typer.Option("--resume/--no-resume", help="continue the run in --out from its last checkpoint")
        ] = False,
        progress: Annotated[bool, typer.Option("--progress/--no-progress", help="show a progress bar")] = True,
        learning_curve_samples: Annotated[
            int,
            typer.Option(
                "--learning-curve-samples",
                min=0,
                help="poisoned data: track the backdoor every epoch on this many seeded val samples (0: off)",
            ),
        ] = 500,
    ) -> None:
        """Train with Adam (lr 7.5e-4, eps 1e-4, halved at epochs 10-50, grad-norm clip 5), best by val minADE."""
        import logging

        from trajbackdoor.training.config import config_from_mapping
        from trajbackdoor.training.trainer import launched_rank, resume_run, train

        # after lightning is imported (it sets its own level then): no GPU/TPU banner, logger tip or "fit stopped"
        logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)

        values: dict[str, Any] = {
            "out": out,
            "data": data,
            "model": model,
            "preset": preset,
            "modes": modes,
            "epochs": epochs,
            "batch_size": batch_size,
            "lr": lr,
            "seed": seed,
            "noise": noise,
            "mirror": mirror,
            "limit_train_samples": limit_train,
            "limit_val_samples": limit_val,
            "accelerator": accelerator,
            "devices": int(devices) if devices.isdigit() else devices,
            "num_workers": num_workers,
            "progress": progress,
            "learning_curve_samples": learning_curve_samples,
        }
        if resume:
            # only what was given on the command line is compared with (or overrides) the saved config
            renamed = {"limit_train": "limit_train_samples", "limit_val": "limit_val_samples"}
            given = {renamed.get(name, name) for name in ctx.params if _given(ctx, name)}
            run_dir = resume_run(out, {k: v for k, v in values.items() if k in given and k != "out"})
        else:
            if data is None:
                raise typer.BadParameter("--data is required for a new run", param_hint="--data")
            run_dir = train(config_from_mapping(values, "command line"))
        if launched_rank() == 0:  # not once more per extra device
            console.print(f"wrote {run_dir}")


def _given(ctx: typer.Context, name: str) -> bool:
    source = ctx.get_parameter_source(name)
    return source is not None and source.name != "DEFAULT"
