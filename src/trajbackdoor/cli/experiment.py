"""``trajbackdoor experiment run|pack|status|list``: the paper's experiments as resumable grids."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer
from rich.table import Table

from trajbackdoor.cli.app import CliApp
from trajbackdoor.core.console import make_console

if TYPE_CHECKING:
    from trajbackdoor.experiments.recipes import Run


def register(app: CliApp) -> None:
    group = app.group("experiment", "Run the paper's experiments (named grids, resumable).")

    @group.command("run")
    def run(
        recipe: str = typer.Argument(..., help="Experiment name (see `trajbackdoor experiment list`)."),
        scale: str = typer.Option(
            "demo", "--scale", help="tiny (tests), demo (2 cores, hours), long (the full schedule) or paper (GPUs)."
        ),
        out: Path = typer.Option(Path("results"), "--out", help="Results directory (created; reused to resume)."),
        executor: str = typer.Option("local", "--executor", help="local (processes), ray, or inprocess (debugging)."),
        jobs: int | None = typer.Option(
            None, "--jobs", min=1, help="Parallel nodes (local: processes, default 1; ray: CPUs of a local instance)."
        ),
        threads: int | None = typer.Option(None, "--threads", min=1, help="Torch threads per node."),
        address: str | None = typer.Option(None, "--address", help="Ray cluster address (default: a local instance)."),
        only: list[str] = typer.Option(
            [], "--only", help="Run only runs with AXIS=VALUE (repeatable; alternatives: ratio=0.05,0.1)."
        ),
        gpus_per_train: float = typer.Option(
            0.0, "--gpus-per-train", min=0.0, help="Ray: GPUs each training node asks for (paper scale: 1)."
        ),
        poison_splits: str | None = typer.Option(
            None,
            "--poison-splits",
            help="Splits a poisoned training set poisons (default train,val; 'train' keeps the victim's val clean).",
        ),
        seeds: str | None = typer.Option(
            None,
            "--seeds",
            help="Run every point per seed, e.g. 0,1,2 (the seed axis: poisoning and training seeds vary, the "
            "dataset and the evaluation stay fixed). Default: the scale's seed.",
        ),
        model: str | None = typer.Option(
            None,
            "--model",
            help="Run every point per model, e.g. autobot-ego,wayformer (the model axis). Default: the scale's "
            "model (AutoBot-Ego) only.",
        ),
        factor: str | None = typer.Option(
            None,
            "--factor",
            help="Apply one change of the factors recipe to every run, e.g. moving-targets (the variant axis: the "
            "grid beside the plain one in OUT). See `trajbackdoor experiment run factors`.",
        ),
    ) -> None:
        """Run every run of RECIPE that has no result yet under OUT; a killed grid resumes where it stopped."""
        from trajbackdoor.experiments.recipes import parse_models, parse_only, parse_seeds
        from trajbackdoor.experiments.runner import run_recipe

        console = make_console(stderr=True)
        summary = run_recipe(
            recipe,
            scale,
            out,
            executor=executor,
            jobs=jobs,
            threads=threads,
            address=address,
            console=console,
            only=parse_only(only),
            gpus_per_train=gpus_per_train,
            poison_splits=poison_splits,
            seeds=parse_seeds(seeds),
            models=parse_models(model),
            factor=factor,
        )
        out_console = make_console()
        out_console.print(
            f"{recipe} ({scale}): {summary.n_runs} runs, {summary.already_done} already done, "
            f"{len(summary.completed)} completed now, {len(summary.failed)} failed; "
            f"{summary.nodes_run} nodes run; table: {summary.table}"
        )
        for key, error in sorted(summary.failed.items()):
            out_console.print(f"  failed {key}: {error}", highlight=False, soft_wrap=True)
        if summary.failed:
            raise typer.Exit(1)

    @group.command("pack")
    def pack(
        results: Path = typer.Argument(..., help="Results folder of `experiment run`."),
        out: Path = typer.Option(..., "--out", help="New folder for the packed copy."),
        partials: bool = typer.Option(
            False,
            "--partials",
            help="Also the trainings in progress, whole (optimizer state included: over the size limit), so that "
            "they resume where they were.",
        ),
        weights: str = typer.Option(
            "best",
            "--weights",
            help="The weights a finished training keeps: best (default: what later grids read), best,last, or none "
            "(a pack for the report). A training not yet evaluated keeps both.",
        ),
        max_file_mb: float = typer.Option(
            1.5, "--max-file-mb", min=0.0, help="Refuse the pack if a file is larger (MB): a pack meant for git."
        ),
        no_size_limit: bool = typer.Option(
            False, "--no-size-limit", help="No file size limit (a copy between machines, not for git)."
        ),
        drop_large_weights: bool = typer.Option(
            False,
            "--drop-large-weights",
            help="Leave finished trainings' weights over --max-file-mb out instead of refusing (recorded: a node "
            "that needs them stops with an error naming them).",
        ),
        episodes: bool = typer.Option(
            False,
            "--episodes",
            help="Keep the closed-loop grids' episode traces (the report's closed-loop figures; ~50 kB an "
            "episode, thousands of files). Left out by default: the closed-loop table is kept.",
        ),
        update: bool = typer.Option(
            False,
            "--update",
            help="OUT is an earlier pack: add the nodes it lacks and replace its run records and table; the nodes "
            "it has are kept as they are (a grid packed between sittings).",
        ),
    ) -> None:
        """Copy what a grid cannot rebuild (run records, trained models, evaluations) without its datasets.

        The copy is a results folder: `experiment run --out OUT` resumes the grid in it on another machine
        (rebuilding the datasets first) and `report OUT` writes its report. A node that needs weights the pack
        left out (the protocol: last.pt) stops with an error naming them.
        """
        from trajbackdoor.experiments.pack import pack_results

        kept = () if weights.strip() == "none" else tuple(w.strip() for w in weights.split(",") if w.strip())
        limit = None if no_size_limit else max_file_mb
        summary = pack_results(
            results,
            out,
            partials=partials,
            weights=kept,
            max_file_mb=limit,
            drop_large_weights=drop_large_weights,
            update=update,
            episodes=episodes,
        )
        nodes = ", ".join(f"{count} {kind}" for kind, count in sorted(summary.nodes.items())) or "no nodes"
        largest, largest_name = summary.largest_file
        kept_nodes = f" ({summary.kept_existing} nodes it had kept as they were)" if update else ""
        make_console().print(
            f"packed {summary.runs} finished runs, {nodes}, {summary.partials} trainings in progress into {out}"
            f"{kept_nodes} "
            f"({summary.bytes / 1e6:.1f} MB, largest file {largest / 1e6:.2f} MB {largest_name}; "
            f"{summary.dropped_weights} weight files left out, {summary.dropped_bytes / 1e6:.1f} MB; "
            f"{summary.skipped_rebuilt} datasets left to be rebuilt; {summary.recorded_attacks} trainings given the "
            f"record of their training data; {summary.dropped_episodes} closed-loop episodes' traces left out, "
            f"{summary.dropped_episode_bytes / 1e6:.1f} MB)",
            highlight=False,
        )

    @group.command("status")
    def status(
        recipe: str = typer.Argument(..., help="Experiment name (see `trajbackdoor experiment list`)."),
        scale: str = typer.Option("demo", "--scale", help="The scale the grid runs at."),
        out: Path = typer.Option(Path("results"), "--out", help="Results directory of `experiment run`."),
        jobs: int = typer.Option(1, "--jobs", min=1, help="Nodes at a time, for the wall time left."),
        only: list[str] = typer.Option([], "--only", help="As for `experiment run`."),
        poison_splits: str | None = typer.Option(None, "--poison-splits", help="As for `experiment run`."),
        seeds: str | None = typer.Option(None, "--seeds", help="As for `experiment run`."),
        model: str | None = typer.Option(None, "--model", help="As for `experiment run`."),
        factor: str | None = typer.Option(None, "--factor", help="As for `experiment run`."),
    ) -> None:
        """What the grid `experiment run` would run has done and has left, and an estimate of the time left.

        Reads OUT only (safe beside a running grid). Node times are the ones recorded, so an estimate
        carries the load the done nodes ran under.
        """
        from trajbackdoor.experiments.recipes import expand_recipe, filter_runs, parse_models, parse_only, parse_seeds
        from trajbackdoor.experiments.status import grid_status

        runs = filter_runs(
            expand_recipe(recipe, scale, poison_splits, parse_seeds(seeds), parse_models(model), factor),
            parse_only(only),
        )
        state = grid_status(runs, out)
        table = Table("node kind", "done", "in progress", "to do", "spent (h)", "per node (min)", "left (h)")
        for kind in state.kinds:
            table.add_row(
                kind.kind,
                str(kind.done),
                str(kind.in_progress),
                str(kind.to_do),
                f"{kind.spent_s / 3600:.2f}",
                "?" if kind.per_node_s is None else f"{kind.per_node_s / 60:.1f}",
                "?" if kind.left_s is None else f"{kind.left_s / 3600:.2f}",
            )
        console = make_console()
        console.print(table)
        wall = state.wall_left_s(jobs)
        left = "unknown (a kind has no done node to go by)" if wall is None else f"about {wall / 3600:.1f} h"
        console.print(
            f"{recipe} ({scale}) in {out}: {state.runs_done} of {len(runs)} runs done, {state.runs_failed} failed, "
            f"{state.runs_to_do} to do; {state.spent_s / 3600:.2f} node hours spent; left at --jobs {jobs}: {left}",
            highlight=False,
            soft_wrap=True,
        )

    @group.command("list")
    def list_recipes(scale: str = typer.Option("demo", "--scale", help="Scale whose run counts to show.")) -> None:
        """The experiments, with their number of runs and distinct trained models at SCALE."""
        from trajbackdoor.experiments.recipes import RECIPES, expand_recipe

        table = Table("experiment", "runs", "models", f"grid at {scale} (what the paper grid is)", show_lines=True)
        for name, recipe in RECIPES.items():
            runs = expand_recipe(name, scale)
            models = {node.key for run in runs for node in run.node.walk() if node.kind == "train"}
            doc = (recipe.__doc__ or "").strip().splitlines()[0]
            table.add_row(name, str(len(runs)), str(len(models)), f"{grid_text(runs)}\n[dim]({doc})[/]")
        make_console().print(table)


def grid_text(runs: Sequence[Run]) -> str:
    """The axis values the runs of one experiment take at a scale: "trigger composite x ratio 0, 0.3 x ..."."""
    values: dict[str, list[Any]] = {}
    for run in runs:
        for axis, value in run.axes.items():
            if axis != "scale" and value not in values.setdefault(axis, []):
                values[axis].append(value)
    return " x ".join(f"{axis} {', '.join(str(v) for v in _sorted(found))}" for axis, found in values.items())


def _sorted(values: list[Any]) -> list[Any]:
    try:
        return sorted(values)
    except TypeError:  # mixed types (None beside numbers)
        return sorted(values, key=str)
