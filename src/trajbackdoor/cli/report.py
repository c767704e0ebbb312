"""``trajbackdoor report RESULTS --out DIR``: figures, tables and the paper comparison of a results directory."""

from __future__ import annotations

from pathlib import Path

import typer

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console


def register(app: CliApp) -> None:
    @app.root.command("report")
    def report(
        results: Path = typer.Argument(..., help="Results directory of `trajbackdoor experiment run`."),
        out: Path = typer.Option(Path("report"), "--out", help="Report directory (must not exist)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier report in OUT."),
        beside: list[Path] = typer.Option(
            [],
            "--beside",
            help="Another grid's results.csv (e.g. docs/demo-report/results.csv) whose verdicts the fidelity "
            "table shows beside this grid's; repeatable.",
        ),
    ) -> None:
        """Write report.md and a self-contained report.html (every figure inlined) for RESULTS."""
        from trajbackdoor.report.builder import build_report

        check_results_dir(results)
        path = build_report(results, out, overwrite=overwrite, beside=beside)
        make_console().print(f"wrote {path / 'report.md'} and {path / 'report.html'}")


def check_results_dir(results: Path) -> None:
    """Refuse a folder that holds no run record (a training run, a dataset, an empty folder) before
    anything is written: a report "from 0 runs" looks like a result and is none."""
    from trajbackdoor.core.errors import ConfigError
    from trajbackdoor.experiments.runner import iter_run_records

    if not results.is_dir():
        raise ConfigError(f"{results}: no such folder; give the --out folder of `trajbackdoor experiment run`")
    if (results / "config.yaml").is_file() and (results / "model.json").is_file():
        raise ConfigError(
            f"{results}: a training run (of `trajbackdoor train`), not a results directory; `report` reads the "
            "--out folder of `trajbackdoor experiment run` (score one run with `trajbackdoor evaluate RUN`)"
        )
    if next(iter(iter_run_records(results)), None) is None:
        raise ConfigError(
            f"{results}: no run records (<experiment>/<run key>/result.json or error.json) in this folder; "
            f"run `trajbackdoor experiment run EXPERIMENT --out {results}` first"
        )
