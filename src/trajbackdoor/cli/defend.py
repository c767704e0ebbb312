"""``trajbackdoor defend NAME --data DIR [--run RUN] --out OUT``: run a defense (data-side, test-time, model repair)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.report.terminal import _fmt, print_defense_outcome

if TYPE_CHECKING:  # imported in the commands: building the CLI stays light
    pass

console = make_console()


def register(app: CliApp) -> None:
    @app.root.command("defend")
    def defend(
        ctx: typer.Context,
        name: Annotated[str, typer.Argument(help="defense name (see `trajbackdoor list defenses`)")],
        data: Annotated[Path, typer.Option("--data", help="dataset directory (clean or poisoned)")],
        out: Annotated[Path, typer.Option("--out", help="output folder (must not exist)")],
        run: Annotated[
            Path | None, typer.Option("--run", help="trained run directory, for defenses that need one")
        ] = None,
        split: Annotated[str, typer.Option("--split", help="split to examine: train, val or test")] = "train",
        option: Annotated[
            list[str] | None, typer.Option("--option", "-o", help="defense option NAME=VALUE (repeatable)")
        ] = None,
        retrain: Annotated[
            bool,
            typer.Option(
                "--retrain",
                help="data-side defenses with --run: remove the flagged samples, retrain the run's config on what is "
                "left (OUT/filtered-dataset, OUT/retrained-run) and measure the backdoor before and after "
                "(OUT/retrain.json)",
            ),
        ] = False,
    ) -> None:
        """Run a defense; write report.json (summary, scores against the manifest) and samples.parquet (a score
        and a flag per sample) to OUT, plus the tables and figures the defense has (clustering: budgets.csv and
        budget_vs_k.png/pdf; offroad: none)."""
        from trajbackdoor.data.dataset import load_dataset
        from trajbackdoor.defenses.base import get_defense_class, parse_option_pairs
        from trajbackdoor.defenses.runner import defend_to_directory

        options = parse_option_pairs(option or [])
        kind = get_defense_class(name).kind
        source = ctx.get_parameter_source("split")
        if kind != "data-side" and source is not None and source.name != "DEFAULT":
            raise ConfigError(
                f"--split: does not apply to {name!r} (a {kind} defense: it is calibrated on the val split and scored "
                "on test inputs); --split is for the data-side defenses"
            )
        if retrain:
            from trajbackdoor.defenses.retrain import check_retrainable

            check_retrainable(name, run)
        dataset = load_dataset(data)
        outcome = defend_to_directory(name, dataset, out, split=split, run_dir=run, options=options)
        print_defense_outcome(outcome, console)
        if retrain:
            from trajbackdoor.defenses.retrain import retrain_after_removal

            assert run is not None
            record = retrain_after_removal(outcome.report, dataset, run, out)
            console.print(
                f"  retrained without {record['n_removed']} flagged samples ({record['n_poisoned_left']} of "
                f"{record['n_poisoned_train']} poisoned left): asr_2m_moved {_fmt(record.get('asr_2m_moved_before'))} "
                f"-> {_fmt(record.get('asr_2m_moved_after'))}, clean minADE_1 "
                f"{_fmt(record.get('clean_minADE_1_before'))} -> {_fmt(record.get('clean_minADE_1_after'))}"
            )
        console.print(f"wrote {out}")
