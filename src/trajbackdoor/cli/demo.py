"""``trajbackdoor demo``: the end-to-end story on simulated traffic (see :mod:`trajbackdoor.demo`)."""

from __future__ import annotations

from pathlib import Path

import typer

from trajbackdoor.cli.app import CliApp


def register(app: CliApp) -> None:
    @app.root.command("demo")
    def demo(
        out: Path = typer.Option(Path("demo-output"), "--out", help="Output folder (reused: a rerun resumes)."),
        scale: str = typer.Option("demo", "--scale", help="demo (default, ~10 min on 2 cores) or tiny (seconds)."),
        jobs: int = typer.Option(2, "--jobs", min=1, help="Grid steps run at once (each with CPUs / jobs threads)."),
    ) -> None:
        """Simulate SUMO traffic, train a clean and a backdoored AutoBot-Ego, attack, defend, report."""
        from trajbackdoor.demo import run_demo

        run_demo(out, scale_name=scale, jobs=jobs)
