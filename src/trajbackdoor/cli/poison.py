"""``trajbackdoor poison DATA``: write a poisoned overlay (trigger + TAR on a share of a split)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console, make_progress, show_value
from trajbackdoor.core.errors import ConfigError


def parse_params(pairs: list[str], option: str) -> dict[str, Any]:
    """``KEY=VALUE`` pairs; values are read as JSON (numbers, lists, true/false) or else kept as text."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise ConfigError(f"{option} {pair!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(text)
        except json.JSONDecodeError:
            out[key] = text
    return out


def register(app: CliApp) -> None:
    @app.root.command("poison")
    def poison(
        data: Path = typer.Argument(..., help="Clean dataset folder."),
        trigger: str = typer.Option(..., "--trigger", help="Trigger name (see `trajbackdoor list triggers`)."),
        response: str = typer.Option(..., "--response", help="TAR name (see `trajbackdoor list responses`)."),
        ratio: float = typer.Option(..., "--ratio", help="Share of the split to poison, in [0, 1]."),
        out: Path = typer.Option(..., "--out", help="New overlay folder (must not exist)."),
        seed: int = typer.Option(0, "--seed", help="Seed of the selection and of the trigger noise."),
        splits: str | None = typer.Option(
            None,
            "--splits",
            "--split",
            help="Splits to poison, comma-separated (default train,val: the data the victim learns and picks "
            "its checkpoint from; the test split stays clean). 'train' poisons the training split only.",
        ),
        trigger_param: list[str] = typer.Option([], "--trigger-param", help="Trigger parameter KEY=VALUE."),
        response_param: list[str] = typer.Option([], "--response-param", help="Response parameter KEY=VALUE."),
        allow_fewer: bool = typer.Option(
            False, "--allow-fewer", help="Poison all plausible samples when fewer than asked can be (else an error)."
        ),
        min_tar_deviation_m: float = typer.Option(
            0.0,
            "--min-tar-deviation",
            min=0.0,
            help="Poison only samples whose TAR ends at least this many metres from the true future.",
        ),
    ) -> None:
        """Poison round(ratio x N) samples of a split with a trigger and a TAR; the clean data is not touched."""
        from trajbackdoor.attack.plausibility import Limits
        from trajbackdoor.attack.poison import poison_dataset
        from trajbackdoor.data.dataset import load_dataset

        console = make_console(stderr=True)
        trigger_params = parse_params(trigger_param, "--trigger-param")
        response_params = parse_params(response_param, "--response-param")
        columns = (TextColumn("poison"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        with make_progress(*columns, console=console, transient=True) as progress:
            task = progress.add_task("poison", total=None)

            def report(done: int, total: int) -> None:
                progress.update(task, completed=done, total=total)

            path = poison_dataset(
                data, trigger, response, ratio, seed, out, split=splits, trigger_params=trigger_params,
                response_params=response_params, progress=report, allow_fewer=allow_fewer,
                limits=Limits(min_response_deviation_m=min_tar_deviation_m),
            )  # fmt: skip
        attack = load_dataset(path).info["attack"]
        per_split = ", ".join(
            f"{stats['n_poisoned']} of {stats['n_split']} {name}" for name, stats in attack["by_split"].items()
        )
        console.print(
            f"wrote {path}: {per_split} samples poisoned ({attack['n_requested']} asked) with "
            f"{attack['trigger']}/{attack['response']} (seed {attack['seed']}); "
            f"{attack['n_tar_within_2m']} of them with a TAR ending within 2 m of the truth; "
            f"skipped on the way: {show_value(attack['skipped']) if attack['skipped'] else 'none'}"
        )
