"""``trajbackdoor closed-loop RUN``: the backdoor in the loop, a grid of SUMO episodes (issue 30)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.errors import ConfigError


def register(app: CliApp) -> None:
    @app.root.command("closed-loop")
    def closed_loop(
        run: Path = typer.Argument(..., help="The backdoored training run (a run folder with best.pt)."),
        baseline_run: Path | None = typer.Option(None, "--baseline-run", help="The clean run, for the clean cells."),
        network: str = typer.Option("grid", "--network", help="A SUMO network of the data sources (grid, ...)."),
        scenario: str = typer.Option(
            "gap-acceptance", "--scenario", help="gap-acceptance (brake TAR) or cut-in (curve TAR)."
        ),
        episodes: int = typer.Option(20, "--episodes", help="Episode seeds per cell."),
        first_seed: int = typer.Option(0, "--first-seed", help="First episode seed (disjoint ranges may share --out)."),
        backend: str = typer.Option("libsumo", "--backend", help="libsumo (in process) or traci (socket)."),
        trigger_param: list[str] = typer.Option(
            [], "--trigger-param", help="A composite trigger parameter NAME=NUMBER (repeatable), e.g. distance_m=20."
        ),
        out: Path = typer.Option(..., "--out", help="Grid folder (created; an existing grid is resumed)."),
        defense: str | None = typer.Option(
            None, "--defense", help="A test-time defense in front of RUN (counterfactual): the defended cells only."
        ),
        defense_calibration: Path | None = typer.Option(
            None, "--defense-calibration", help="Clean dataset whose val split calibrates --defense."
        ),
    ) -> None:
        """Run ego / target / attacker episodes with oracle, constant-velocity, clean and backdoored predictors,
        trigger driven and not; writes one folder per episode and the table (resumable)."""
        import torch
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        from trajbackdoor.closed_loop.episode import EpisodeConfig
        from trajbackdoor.closed_loop.metrics import format_table
        from trajbackdoor.closed_loop.runner import run_grid

        torch.set_num_threads(1)
        if defense is not None:
            from trajbackdoor.closed_loop.defended import DEFENSES

            if defense not in DEFENSES:
                raise ConfigError(f"--defense {defense!r}: unknown; choose one of {', '.join(DEFENSES)}")
            if defense_calibration is None:
                raise ConfigError(f"--defense {defense}: needs --defense-calibration CLEAN_DATA (a clean dataset)")
            if baseline_run is not None:
                raise ConfigError("--baseline-run: a --defense grid holds the defended cells only; run it without")
        elif defense_calibration is not None:
            raise ConfigError("--defense-calibration: only with --defense")
        params = []
        for item in trigger_param:
            name, sep, value = item.partition("=")
            try:
                params.append((name.strip(), float(value)))
            except ValueError:
                sep = ""
            if not sep:
                raise ConfigError(f"--trigger-param {item!r}: expected NAME=NUMBER")
        config = EpisodeConfig(scenario=scenario, backend=backend, trigger_params=tuple(params))
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=Console(stderr=True), transient=True) as bar:  # fmt: skip
            task = bar.add_task("closed loop", total=None)

            def progress(done: int, total: int, what: str) -> None:
                bar.update(task, completed=done, total=total, description=what)

            table = run_grid(out, run, baseline_run, network, episodes, config, first_seed, progress, defense,
                             defense_calibration)  # fmt: skip
        typer.echo(format_table(table) if len(table) else "no episodes")
