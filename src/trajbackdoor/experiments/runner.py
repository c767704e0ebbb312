"""The runner: expand a grid into runs, do the nodes that are not done, record every run, write the table.

Layout of an output directory::

    _cache/<kind>/<key>/        one finished node (see trajbackdoor.experiments.tasks)
    <recipe>/<run key>/         config.json, then result.json (done) or error.json (failed)
    results.parquet, .csv       the results table: one row per run and result block

A run's key is the hash of its resolved config. A run with ``result.json`` is never redone; a run
that failed is retried on the next invocation. Nodes are scheduled as soon as their dependencies
are done, up to the executor's number of slots; a failing node fails the runs that need it and
nothing else. Killing the runner loses at most the nodes in progress: every node and every run
record is written under a temporary name and renamed.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

from trajbackdoor.core.console import make_console, make_progress
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.core.lock import folder_lock
from trajbackdoor.experiments.executors import Executor, make_executor
from trajbackdoor.experiments.recipes import Run, expand_recipe, filter_runs
from trajbackdoor.experiments.tasks import (
    Node,
    error_record,
    format_error,
    node_dir,
    node_done,
    partial_dir,
    read_node,
    remove_stale_temporaries,
)

CACHE_DIR = "_cache"
TABLE_NAME = "results"
#: Columns of the table that are not results (for comparisons between runs of the same grid).
BOOKKEEPING_COLUMNS = ("code_version",)


@dataclass
class GridSummary:
    """What an invocation of the runner did."""

    out: Path
    n_runs: int
    already_done: int = 0
    completed: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    nodes_run: int = 0
    table: Path | None = None

    @property
    def ok(self) -> bool:
        return not self.failed


def run_dir(out: Path, run: Run) -> Path:
    return Path(out) / run.recipe / run.key


def run_finished(out: Path, run: Run) -> bool:
    return (run_dir(out, run) / "result.json").exists()


def _write_json_atomic(path: Path, payload: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=True, default=str) + "\n")
    os.replace(tmp, path)


def _record_success(out: Path, run: Run, record: dict[str, Any]) -> None:
    directory = run_dir(out, run)
    _write_json_atomic(directory / "config.json", run.record())
    _write_json_atomic(
        directory / "result.json",
        {
            **run.record(),
            "node": run.node.label,
            "nodes": [node.label for node in run.node.walk()],
            "code_version": record.get("code_version"),
            "result": record.get("result", {}),
        },
    )
    (directory / "error.json").unlink(missing_ok=True)


def _record_failure(out: Path, run: Run, error: dict[str, str]) -> None:
    directory = run_dir(out, run)
    _write_json_atomic(directory / "config.json", run.record())
    _write_json_atomic(directory / "error.json", {**run.record(), "node": run.node.label, **error})


def run_grid(
    runs: Sequence[Run],
    out: str | Path,
    executor: Executor,
    progress: bool = True,
    console: Console | None = None,
) -> GridSummary:
    """Run every run of ``runs`` that has no result yet; returns what happened (errors included).

    ``out`` is locked meanwhile (:func:`~trajbackdoor.core.lock.folder_lock`): a second runner on the same
    folder is refused with the PID of the first.
    """
    out = Path(out).resolve()  # node processes and stored relative paths need one fixed root
    try:
        (out / CACHE_DIR).mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # e.g. --out under a file
        raise ConfigError(f"{out}: cannot create the results folder ({exc.strerror})") from exc
    with folder_lock(out, "results folder"):
        return _run_grid(runs, out, executor, progress, console)


def _run_grid(
    runs: Sequence[Run], out: Path, executor: Executor, progress: bool, console: Console | None
) -> GridSummary:
    cache = out / CACHE_DIR
    for _ in iter_run_records(out):  # a corrupt run record is refused now, not after hours of work
        pass
    remove_stale_temporaries(cache)
    summary = GridSummary(out=out, n_runs=len(runs))
    pending = [run for run in runs if not run_finished(out, run)]
    summary.already_done = len(runs) - len(pending)

    nodes: dict[str, Node] = {}
    for run in pending:
        for node in run.node.walk():
            nodes.setdefault(node.key, node)
    dependents: dict[str, list[str]] = {key: [] for key in nodes}
    for key, node in nodes.items():
        for dep in node.deps.values():
            dependents[dep.key].append(key)
    runs_of: dict[str, list[Run]] = {}
    for run in pending:
        runs_of.setdefault(run.node.key, []).append(run)

    done = {key for key, node in nodes.items() if node_done(cache, node.kind, node.key)}
    failed: dict[str, dict[str, str]] = {}
    for key in done:
        for run in runs_of.get(key, []):
            _record_success(out, run, read_node(cache, nodes[key].kind, key))
            summary.completed.append(run.key)

    # Dependencies first, in the order of the runs; but a node that a killed grid had started (a
    # training's kept partial directory) goes before every other ready node, so that a resumed grid
    # finishes the work it had begun before it opens new work. Its dependencies were done when it
    # started, so this never runs a node before its inputs.
    started = {key for key, node in nodes.items() if partial_dir(node_dir(cache, node.kind, key)).is_dir()}
    order = sorted(nodes, key=lambda key: key not in started)
    in_flight: dict[Future[dict[str, Any]], str] = {}
    submitted: set[str] = set()

    def ready() -> list[str]:
        return [
            key
            for key in order
            if key not in done
            and key not in failed
            and key not in submitted
            and all(dep.key in done for dep in nodes[key].deps.values())
        ]

    def fail(key: str, error: dict[str, str]) -> None:
        stack = [(key, error)]
        while stack:
            current, err = stack.pop()
            if current in failed or current in done:
                continue
            failed[current] = err
            for run in runs_of.get(current, []):
                _record_failure(out, run, err)
                summary.failed[run.key] = err["error"]
            for child in dependents[current]:
                stack.append((child, {"error": f"dependency {nodes[current].label} failed: {err['error']}"}))

    todo = len(nodes) - len(done)
    with _progress(progress, console) as bar:
        task = bar.add_task("nodes", total=todo)
        while True:
            for key in ready():
                if len(in_flight) >= executor.slots:
                    break
                node = nodes[key]
                bar.update(task, description=f"{node.kind} {key[:8]}")
                in_flight[executor.submit(node.spec(), str(cache))] = key
                submitted.add(key)
            if not in_flight:
                break
            finished, _ = wait(list(in_flight), return_when=FIRST_COMPLETED)
            for future in finished:
                key = in_flight.pop(future)
                try:
                    record = future.result()
                except Exception as exc:
                    fail(key, error_record(exc))
                else:
                    done.add(key)
                    summary.nodes_run += 1
                    for run in runs_of.get(key, []):
                        _record_success(out, run, record)
                        summary.completed.append(run.key)
                bar.advance(task)
    unreached = [key for key in nodes if key not in done and key not in failed]
    for key in unreached:  # only when a dependency never finished; should not happen
        fail(key, {"error": f"node {nodes[key].label} was never scheduled"})
    summary.table = write_results_table(out)
    return summary


class _NullProgress:
    def __enter__(self) -> _NullProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def add_task(self, description: str, total: int) -> int:
        return 0

    def update(self, task: int, description: str) -> None:
        pass

    def advance(self, task: int) -> None:
        pass


def _progress(enabled: bool, console: Console | None) -> Any:
    if not enabled:
        return _NullProgress()
    # a live bar on a terminal, a line per node elsewhere (core/console.py)
    return make_progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console or make_console(stderr=True),
        transient=False,
    )


def run_recipe(
    name: str,
    scale: str,
    out: str | Path,
    executor: str = "local",
    jobs: int | None = None,
    threads: int | None = None,
    address: str | None = None,
    progress: bool = True,
    console: Console | None = None,
    only: Mapping[str, str] | None = None,
    gpus_per_train: float = 0,
    poison_splits: str | None = None,
    seeds: Sequence[int] | None = None,
    models: Sequence[str] | None = None,
    factor: str | None = None,
) -> GridSummary:
    """Expand recipe ``name`` at ``scale`` (per seed of ``seeds``; filtered by ``only``) and run it under ``out``.

    ``factor`` applies one of the ``factors`` recipe's changes to every run (see :func:`expand_recipe`).
    """
    runs = filter_runs(expand_recipe(name, scale, poison_splits, seeds, models, factor), only or {})
    if not runs:
        raise ConfigError(f"experiment {name!r}: no run matches --only {dict(only or {})}")
    options: dict[str, Any] = {"threads": threads, "address": address, "jobs": jobs, "gpus": gpus_per_train}
    if executor == "local":
        options["jobs"] = jobs or 1
    runner = make_executor(executor, **options)
    try:
        return run_grid(runs, out, runner, progress=progress, console=console)
    finally:
        runner.close()


# ---------------------------------------------------------------------------------------- the table


def iter_run_records(out: str | Path) -> Iterable[tuple[str, dict[str, Any]]]:
    """("done" | "failed", record) for every run directory under ``out``."""
    out = Path(out)
    if not out.is_dir():
        raise ConfigError(f"{out}: no results directory")
    for recipe_dir in sorted(p for p in out.iterdir() if p.is_dir() and p.name != CACHE_DIR):
        for directory in sorted(p for p in recipe_dir.iterdir() if p.is_dir()):
            for status, name in (("done", "result.json"), ("failed", "error.json")):
                file = directory / name
                if file.exists():
                    yield status, _read_run_record(file, status)
                    break


def _read_run_record(file: Path, status: str) -> dict[str, Any]:
    """A run record, checked for the fields the table reads: a corrupt or hand-edited one is one line."""
    try:
        record = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{file}: unreadable run record ({exc}); remove it to redo the run") from exc
    if not isinstance(record, dict):
        raise ConfigError(f"{file}: expected a JSON object, found {type(record).__name__}; remove it to redo the run")
    expected = {"recipe": str, "run_key": str, "axes": dict, **({"result": dict} if status == "done" else {})}
    for key, kind in expected.items():
        if not isinstance(record.get(key), kind):
            raise ConfigError(
                f"{file}: field {key!r} is {record.get(key)!r}, expected {'an object' if kind is dict else 'a text'}; "
                "remove the file to redo the run"
            )
    blocks = record.get("result", {}).get("blocks", {})
    if not isinstance(blocks, dict) or not all(isinstance(values, dict) for values in blocks.values()):
        raise ConfigError(f"{file}: field 'result.blocks' is not an object of objects; remove the file to redo the run")
    return record


def results_rows(out: str | Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for status, record in iter_run_records(out):
        base = {
            "recipe": record["recipe"],
            "run_key": record["run_key"],
            "status": status,
            **{f"{name}": value for name, value in record["axes"].items()},
        }
        if status == "failed":
            rows.append({**base, "block": None, "error": record.get("error")})
            continue
        blocks = record.get("result", {}).get("blocks", {})
        for block, values in sorted(blocks.items()):
            rows.append({**base, "block": block, "error": None, **values, "code_version": record.get("code_version")})
        if not blocks:
            rows.append({**base, "block": None, "error": None, "code_version": record.get("code_version")})
    return rows


def load_results_table(out: str | Path) -> pd.DataFrame:
    """The results table of ``out``: read from results.parquet, or rebuilt from the run records."""
    out = Path(out)
    file = out / f"{TABLE_NAME}.parquet"
    if file.exists():
        return pd.read_parquet(file)
    return _table(results_rows(out))


def _table(rows: list[dict[str, Any]]) -> pd.DataFrame:
    table = pd.DataFrame(rows)
    if table.empty:
        return table
    return table.sort_values(["recipe", "run_key", "block"], na_position="first", kind="stable").reset_index(drop=True)


def write_results_table(out: str | Path) -> Path:
    """Rebuild ``results.parquet`` and ``results.csv`` from every run record under ``out``."""
    out = Path(out)
    table = _table(results_rows(out))
    parquet = out / f"{TABLE_NAME}.parquet"
    for path, write in (
        (parquet, lambda p: table.to_parquet(p, index=False)),
        (out / f"{TABLE_NAME}.csv", lambda p: table.to_csv(p, index=False)),
    ):
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        write(tmp)
        os.replace(tmp, path)
    return parquet


def describe_failure(error: str) -> str:
    return error.splitlines()[0] if error else error


__all__ = [
    "BOOKKEEPING_COLUMNS",
    "GridSummary",
    "format_error",
    "load_results_table",
    "run_grid",
    "run_recipe",
    "write_results_table",
]
