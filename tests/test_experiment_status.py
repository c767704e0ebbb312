"""`experiment status`: a grid's runs and nodes done, in progress and to do, and the node time left, read from
the results folder of the tiny grid (real trainings) after its state is changed the way a kill leaves it."""

from __future__ import annotations

import json
import shutil
import statistics
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tiny_grid import ONLY, RECIPE, SCALE, ray_results
from trajbackdoor.cli.app import build_app
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.experiments.recipes import expand_recipe, filter_runs
from trajbackdoor.experiments.status import grid_status
from trajbackdoor.experiments.tasks import partial_dir


@pytest.mark.slow
def test_status_counts_what_a_killed_grid_left_and_estimates_the_rest(
    tmp_path: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    source = ray_results(tmp_path_factory)
    out = tmp_path / "results"
    shutil.copytree(source, out)
    runs = filter_runs(expand_recipe(RECIPE, SCALE), ONLY)
    cache = out / "_cache"

    whole = grid_status(runs, out)
    assert (whole.runs_done, whole.runs_failed, whole.runs_to_do) == (len(runs), 0, 0)
    assert whole.left_s == 0.0 and all(kind.to_do == kind.in_progress == 0 for kind in whole.kinds)
    recorded = {p.parent.name: json.loads(p.read_text())["elapsed_s"] for p in cache.glob("*/*/node.json")}
    needed = {node.key for run in runs for node in run.node.walk()}
    assert whole.spent_s == pytest.approx(sum(recorded[key] for key in needed))

    # as a kill leaves it: one training in progress (its partial directory), one not started, and the
    # runs that need either without a result
    trainings = sorted(p.parent for p in cache.glob("train/*/node.json"))
    assert len(trainings) >= 3
    started, not_started = trainings[0], trainings[1]
    costs = [recorded[p.name] for p in trainings[2:]]
    shutil.move(started, partial_dir(started))
    (partial_dir(started) / "node.json").unlink()
    shutil.rmtree(not_started)
    affected = [run for run in runs if {started.name, not_started.name} & {node.key for node in run.node.walk()}]
    for run in affected:
        (out / run.recipe / run.key / "result.json").unlink()

    state = grid_status(runs, out)
    assert (state.runs_done, state.runs_to_do) == (len(runs) - len(affected), len(affected))
    train = next(kind for kind in state.kinds if kind.kind == "train")
    assert (train.done, train.in_progress, train.to_do) == (len(trainings) - 2, 1, 1)
    assert train.per_node_s == pytest.approx(statistics.median(costs))
    # the training in progress finished its one epoch (its log.csv): it has only its share left, capped
    log_rows = len((partial_dir(started) / "run" / "log.csv").read_text().splitlines()) - 1
    assert log_rows == 1
    assert train.left_s == pytest.approx(statistics.median(costs) * (1.0 + 0.01))
    assert state.wall_left_s(2) == pytest.approx((state.left_s or 0.0) / 2)

    printed = CliRunner().invoke(
        build_app(), ["experiment", "status", RECIPE, "--scale", SCALE, "--only", "response=brake", "--out", str(out)]
    )
    assert printed.exit_code == 0, printed.output
    assert f"{len(runs) - len(affected)} of {len(runs)} runs done" in printed.output

    with pytest.raises(ConfigError, match="no results directory"):
        grid_status(runs, tmp_path / "absent")
