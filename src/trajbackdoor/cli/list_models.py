"""``trajbackdoor list models``: the registered predictors, their presets, sizes and hyperparameters."""

from __future__ import annotations

import typer
from rich.table import Table

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console

#: Data shapes a preset records for reference only: a run takes them from its dataset.
SHAPE_KEYS = ("history_frames", "future_frames", "max_agents", "max_lanes", "lane_points")


def register(app: CliApp) -> None:
    group = app.group("list", "List the registered components.")

    @group.command("models")
    def list_models(
        modes: int = typer.Option(5, "--modes", min=1, help="Modes K of the parameter counts (train's default: 5)."),
    ) -> None:
        """Models and presets (use with `trajbackdoor train --model NAME --preset P`): parameter counts on the
        default dataset shapes, and each preset's hyperparameters."""
        import inspect
        from pathlib import Path

        from trajbackdoor.data.dataset import SampleConfig
        from trajbackdoor.models.base import MODEL_INFO, MODELS, ModelInfo
        from trajbackdoor.training.config import TrainConfig, build_model, import_models, model_kwargs, shapes_of

        import_models()
        shapes = shapes_of(SampleConfig())
        table = Table("model", "preset", f"parameters (K = {modes})", "hyperparameters", "what it is", show_lines=True)
        for name in sorted(MODELS):
            factory = MODELS[name]
            takes_preset = "preset" in inspect.signature(factory).parameters
            info = MODEL_INFO.get(name, ModelInfo())  # the registry's description and presets
            choices = info.presets if takes_preset else {}
            doc = info.description or (inspect.getdoc(factory) or "-").splitlines()[0]
            for preset_name in choices or {"-": {}}:
                config = TrainConfig(
                    data=Path("."), out=Path("."), model=name, preset="small" if preset_name == "-" else preset_name,
                    modes=modes,
                )  # fmt: skip
                model = build_model(name, model_kwargs(config, shapes))
                n_parameters = sum(p.numel() for p in model.parameters())
                hyper = {k: v for k, v in choices.get(preset_name, {}).items() if k not in SHAPE_KEYS}
                table.add_row(
                    name,
                    preset_name,
                    f"{n_parameters:,}",
                    "\n".join(f"{k}={v}" for k, v in hyper.items()) or "-",
                    doc,
                )
        console = make_console()
        console.print(table)
        console.print(
            f"shapes from the default dataset ({', '.join(f'{k} {v}' for k, v in shapes.items())}); "
            "a run takes them from its --data",
            soft_wrap=True,
        )
