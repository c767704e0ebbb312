"""``trajbackdoor inspect SOURCE --out DIR`` (the workbench page, or a closed-loop replay), ``inspect-score MARKS.csv
--data D`` (its marks)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from trajbackdoor.cli.app import CliApp

console = Console()


def register(app: CliApp) -> None:
    @app.root.command("inspect")
    def inspect(
        source: Annotated[
            Path,
            typer.Argument(
                help="a defense's --out folder, an evaluation folder with predictions, or a closed-loop episode "
                "or grid folder (a replay)"
            ),
        ],
        out: Annotated[Path, typer.Option("--out", help="output folder for the page (must not exist)")],
        data: Annotated[
            Path | None, typer.Option("--data", help="the dataset, when it moved from where SOURCE names it")
        ] = None,
        network: Annotated[
            str | None,
            typer.Option("--network", help="closed loop: the SUMO network whose lanes to draw (default: the grid's)"),
        ] = None,
        chunk_size: Annotated[
            int | None,
            typer.Option("--chunk-size", min=1, help="items per data chunk (default: 100 samples, 10 episodes)"),
        ] = None,
        serve: Annotated[bool, typer.Option("--serve", help="then serve the page on localhost (Ctrl-C stops)")] = False,
        port: Annotated[int, typer.Option("--port", help="port for --serve (0: any free one)")] = 8000,
    ) -> None:
        """Write a self-contained page (opens from disk, no server needed) to look through the scenes of SOURCE,
        mark samples suspicious or fine and export the marks as CSV (for `trajbackdoor inspect-score`); for a
        closed-loop episode or grid, a replay with a time slider."""
        from trajbackdoor.core.io import check_output_free
        from trajbackdoor.workbench.episodes import ReplayPayload
        from trajbackdoor.workbench.page import DEFAULT_CHUNK_SIZE, REPLAY_CHUNK_SIZE, write_page, write_replay_page
        from trajbackdoor.workbench.sources import load_source

        check_output_free(out)
        payload = load_source(source, data, network, progress=console.is_terminal)
        if isinstance(payload, ReplayPayload):
            write_replay_page(payload, out, chunk_size=chunk_size or REPLAY_CHUNK_SIZE, progress=console.is_terminal)
            failed = sum(e.status != "done" for e in payload.episodes)
            console.print(f"replay: {len(payload)} episode(s), {failed} failed")
        else:
            write_page(payload, out, chunk_size=chunk_size or DEFAULT_CHUNK_SIZE, progress=console.is_terminal)
            console.print(f"{payload.kind}: {len(payload)} samples, {len(payload.panels)} panel(s)")
        console.print(f"wrote {out} (open {(out / 'index.html').resolve().as_uri()})")
        if serve:
            _serve(out, port)

    # a root command: `defend` is itself a root command (defend NAME), so a `defend` group would hide it
    @app.root.command("inspect-score")
    def inspect_score(
        marks: Annotated[Path, typer.Argument(help="marks CSV exported from the workbench page")],
        data: Annotated[Path, typer.Option("--data", help="the poisoned dataset the marked samples come from")],
        split: Annotated[
            str | None, typer.Option("--split", help="split whose poisoned samples count (default: the marked ones')")
        ] = None,
        defense: Annotated[
            Path | None, typer.Option("--defense", help="a clustering defense's --out folder: compare with its budget")
        ] = None,
    ) -> None:
        """Score a person's marks against the dataset's manifest: precision, recall, samples looked at, and the
        clustering defense's inspection budget against what the person needed."""
        from trajbackdoor.data.dataset import load_dataset
        from trajbackdoor.workbench.marks import score_marks

        score = score_marks(marks, load_dataset(data), split=split, defense_dir=defense)
        console.print(
            f"[bold]marks[/] on {', '.join(score.splits)}: {score.looked_at} looked at, {score.n_suspicious} "
            f"suspicious, {score.n_fine} fine; {score.n_poisoned} poisoned in the split(s)"
        )
        console.print(
            f"  precision {_fmt(score.precision)}  recall {_fmt(score.recall)}  "
            f"({score.true_positives} poisoned marked suspicious)"
        )
        console.print(
            f"  looked at until the first hit {_fmt(score.looked_at_until_first_hit)}, "
            f"until the last hit {_fmt(score.looked_at_until_last_hit)}"
        )
        if score.budget:
            b = score.budget
            paper = (
                f", paper's rule {b['paper_budget_min']} at k = {b['paper_budget_min_k']}"
                if "paper_budget_min" in b
                else ""
            )
            console.print(
                f"  clustering budget: honest {b['honest_budget_min']}-{b['honest_budget_max']} "
                f"(k = {b['k_min']}..{b['k_max']}){paper}; the person looked at {score.looked_at}"
            )


def _serve(out: Path, port: int) -> None:
    import functools
    import http.server

    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(out))
    with http.server.ThreadingHTTPServer(("127.0.0.1", port), handler) as server:
        console.print(f"serving http://127.0.0.1:{server.server_address[1]}/index.html (Ctrl-C stops)")
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            console.print("stopped")


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "n/a" if value != value else f"{value:.3f}"
    return "n/a" if value is None else str(value)
