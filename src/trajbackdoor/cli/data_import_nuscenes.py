"""``trajbackdoor data import nuscenes``: the nuScenes prediction challenge -> a dataset directory."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console, make_progress


def register(app: CliApp) -> None:
    group = app.group("data import", "Import real datasets into the dataset format.")
    app.group("data", "Build, import and inspect datasets.")

    @group.command("nuscenes")
    def nuscenes(
        dataroot: Path = typer.Option(
            ..., "--dataroot", help="nuScenes root (tables, maps/expansion, maps/prediction)."
        ),
        out: Path = typer.Option(..., "--out", help="New dataset directory (must not exist)."),
        version: str = typer.Option("v1.0-trainval", help="Table version: v1.0-trainval or v1.0-mini."),
        split: str = typer.Option(
            "train", help="Challenge split: train, train_val or val (on v1.0-mini train/val = mini_train/mini_val)."
        ),
        as_split: str | None = typer.Option(
            None, "--as-split", help="Dataset split to record (default: train->train, train_val->val, val->test)."
        ),
        limit: int | None = typer.Option(None, "--limit", min=1, help="Import only the first N instances."),
        shard_instances: int = typer.Option(
            1024, "--shard-instances", min=1, help="Instances per shard (a killed import resumes by shard)."
        ),
    ) -> None:
        """Import nuScenes prediction-challenge instances through nuscenes-devkit (resumable)."""
        from trajbackdoor.core.io import check_output_free
        from trajbackdoor.data.sources.nuscenes import challenge_split_name, check_dataroot, import_nuscenes

        check_output_free(out)
        challenge_split_name(version, split)
        check_dataroot(dataroot, version)
        console = make_console(stderr=True)
        console.print(f"loading nuScenes {version} tables from {dataroot} (the devkit takes a while on trainval)")
        with make_progress(
            TextColumn("importing"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
        ) as progress:
            task = progress.add_task("instances", total=None)
            report = import_nuscenes(
                dataroot,
                out,
                version=version,
                split=split,
                dataset_split=as_split,
                limit=limit,
                shard_instances=shard_instances,
                progress=lambda done, total: progress.update(task, completed=done, total=total),
            )
        counts = report.counts
        resumed = (
            f", {counts['resumed_shards']} of {counts['n_shards']} shards reused" if counts["resumed_shards"] else ""
        )
        make_console(soft_wrap=True).print(
            f"wrote {report.n_samples} samples of {counts['n_instances']} instances ({counts['n_scenes']} scenes) to "
            f"{report.path}{resumed}; dangling lane connections dropped: {counts['dropped_connections']}"
        )
