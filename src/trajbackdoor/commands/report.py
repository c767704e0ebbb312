"""``trajbackdoor report RESULTS --out DIR``: figures, tables and the paper comparison of a results directory."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from trajbackdoor.cli import CliApp


def register(app: CliApp) -> None:
    @app.root.command("report")
    def report(
        results: Path = typer.Argument(..., help="Results directory of `trajbackdoor experiment run`."),
        out: Path = typer.Option(Path("report"), "--out", help="Report directory (must not exist)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier report in OUT."),
    ) -> None:
        """Write report.md and a self-contained report.html (every figure inlined) for RESULTS."""
        from trajbackdoor.report.builder import build_report

        path = build_report(results, out, overwrite=overwrite)
        Console().print(f"wrote {path / 'report.md'} and {path / 'report.html'}")
