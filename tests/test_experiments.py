"""Experiments: recipes are the paper's grids, the runner shares and caches work, resumes after a kill
and records failures; the Ray and the local executor give the same table (a tiny grid, real parts)."""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterable
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from tiny_grid import CLI_ARGS, cli, ray_results
from trajbackdoor.cli.app import build_app
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.experiments.executors import InProcessExecutor
from trajbackdoor.experiments.recipes import (
    EXTRA_RECIPES,
    NOISES,
    RECIPES,
    RESPONSES,
    TRIGGERS,
    Run,
    dataset_node,
    expand_recipe,
    filter_runs,
    get_scale,
)
from trajbackdoor.experiments.runner import BOOKKEEPING_COLUMNS, load_results_table, run_grid, write_results_table
from trajbackdoor.experiments.tasks import Node, config_key

RATIOS_COMPOSITE = (0.0, 0.05, 0.10, 0.30, 0.50, 0.70, 1.0)


def _axes(recipe: str, *names: str, scale: str = "demo") -> set[tuple[object, ...]]:
    return {tuple(run.axes[n] for n in names) for run in expand_recipe(recipe, scale)}


def _first_seen(values: Iterable[object]) -> list[object]:
    """The distinct values in the order they first appear."""
    return list(dict.fromkeys(values))


def test_the_grids_axes_are_the_registries_in_registry_order(monkeypatch: pytest.MonkeyPatch) -> None:
    from trajbackdoor.attack import responses, triggers
    from trajbackdoor.defenses import masking

    assert TRIGGERS == tuple(triggers.TRIGGERS) and RESPONSES == tuple(responses.RESPONSES)
    assert NOISES == ("none", *masking.NOISES)
    for scale in ("demo", "paper"):
        assert _first_seen(r.axes["trigger"] for r in expand_recipe("trigger-types", scale)) == list(TRIGGERS)
        assert _first_seen(r.axes["response"] for r in expand_recipe("composite", scale)) == list(RESPONSES)
        assert _first_seen(r.axes["noise"] for r in expand_recipe("masking", scale)) == list(NOISES)
    # read when the grid is expanded: a trigger registered now joins the trigger-types grid, last
    monkeypatch.setitem(triggers.TRIGGERS, "test-late", triggers.TRIGGERS["brake"])
    grid = expand_recipe("trigger-types", "demo")
    assert _first_seen(r.axes["trigger"] for r in grid) == [*TRIGGERS, "test-late"]


def test_recipes_are_the_grids_of_the_paper_spec() -> None:
    assert _axes("trigger-types", "trigger", "ratio", "response", "k_modes") == set(
        itertools.product(TRIGGERS, (0.10, 0.30), ("brake",), (1,))
    )
    assert _axes("composite", "trigger", "response", "ratio", "k_modes") == set(
        itertools.product(("composite",), RESPONSES, RATIOS_COMPOSITE, (1,))
    )
    assert _axes("multimodal", "response", "ratio", "k_modes") == set(itertools.product(RESPONSES, (0.10, 0.30), (5,)))
    assert _axes("qualitative", "response", "ratio", "k_modes") == set(itertools.product(RESPONSES, (0.30,), (5,)))
    assert _axes("offroad", "response", "ratio") == set(itertools.product(RESPONSES, (0.0, 0.10, 0.30)))
    assert _axes("masking", "response", "ratio", "noise") == set(
        itertools.product(("curve", "brake"), (0.0, 0.10, 0.30), NOISES)
    )
    assert _axes("clustering", "response", "ratio") == set(itertools.product(RESPONSES, (0.05, 0.10, 0.30)))
    clustering = expand_recipe("clustering", "demo")[0].node.config
    assert (clustering["k_min"], clustering["k_max"]) == (2, 50)
    # paper = every other recipe, each run filed under its own recipe
    paper = expand_recipe("paper", "demo")
    skipped = {"paper", "demo", *EXTRA_RECIPES}  # the defenses leaderboard is not an experiment of the paper
    assert len(paper) == sum(len(expand_recipe(name, "demo")) for name in RECIPES if name not in skipped)
    assert {run.recipe for run in paper} == set(RECIPES) - skipped
    # the demo's runs are runs of the paper's grids (same keys), so `make demo` work is reused
    demo = expand_recipe("demo", "demo")
    assert {run.recipe for run in demo} == {"composite", "offroad", "clustering"}
    assert {run.key for run in demo} <= {run.key for run in paper}
    assert {run.axes["ratio"] for run in demo if run.recipe == "composite"} == {0.0, 0.30}
    assert {run.axes["response"] for run in demo} == {"brake"}
    # the tiny scale runs reduced grids of the same recipes
    tiny = expand_recipe("composite", "tiny")
    assert {run.axes["ratio"] for run in tiny} == set(get_scale("tiny").reduced["ratios"])


def test_shared_work_is_one_node() -> None:
    """One dataset per scale, one clean model per (K, noise): equal steps hash to equal nodes."""
    nodes = {node.key: node for run in expand_recipe("paper", "demo") for node in run.node.walk()}
    datasets = [n for n in nodes.values() if n.kind == "dataset"]
    assert len(datasets) == 1
    clean_models = {
        (n.config["modes"], n.config["noise"])
        for n in nodes.values()
        if n.kind == "train" and n.deps["data"].kind == "dataset"
    }
    n_clean = sum(1 for n in nodes.values() if n.kind == "train" and n.deps["data"].kind == "dataset")
    assert n_clean == len(clean_models) == 1 + 1 + (len(NOISES) - 1)  # K=1, K=5, K=1 with each noise
    # trigger-types composite@30 % and composite brake@30 % are the same protocol node
    tt = {r.axes["trigger"]: r for r in expand_recipe("trigger-types", "demo") if r.axes["ratio"] == 0.30}
    comp = [r for r in expand_recipe("composite", "demo") if r.axes["response"] == "brake" and r.axes["ratio"] == 0.30]
    assert tt["composite"].node.key == comp[0].node.key


def test_run_keys_hash_the_resolved_config() -> None:
    runs = expand_recipe("composite", "demo")
    keys = [run.key for run in runs]
    assert len(set(keys)) == len(keys)
    again = expand_recipe("composite", "demo")
    assert [run.key for run in again] == keys
    assert runs[0].key == config_key(runs[0].config)
    assert expand_recipe("composite", "tiny")[0].key not in keys  # other scale settings, other key
    node = Node("dataset", {"a": 1, "b": [1, 2]})
    assert node.key == Node("dataset", {"b": [1, 2], "a": 1}).key != Node("dataset", {"a": 2, "b": [1, 2]}).key


def test_filter_runs_and_unknown_names() -> None:
    runs = filter_runs(expand_recipe("composite", "demo"), {"response": "brake", "ratio": "0.3"})
    assert [(r.axes["response"], r.axes["ratio"]) for r in runs] == [("brake", 0.30)]
    either = filter_runs(expand_recipe("composite", "long", seeds=[0, 1, 2]), {"ratio": "0.05, 0.1", "seed": "0,1"})
    assert sorted((r.axes["response"], r.axes["ratio"], r.axes["seed"]) for r in either) == [
        (response, ratio, seed) for response in ("brake", "curve") for ratio in (0.05, 0.1) for seed in (0, 1)
    ]
    with pytest.raises(ConfigError, match="unknown axis 'colour'"):
        filter_runs(runs, {"colour": "red"})
    with pytest.raises(ConfigError, match="unknown experiment 'nope'"):
        expand_recipe("nope", "demo")
    with pytest.raises(ConfigError, match="unknown scale 'huge'"):
        expand_recipe("composite", "huge")


def test_experiment_list_command_names_every_recipe() -> None:
    result = CliRunner().invoke(build_app(), ["experiment", "list", "--scale", "tiny"])
    assert result.exit_code == 0, result.output
    for name in RECIPES:
        assert name in result.output


def _comparable(table: pd.DataFrame) -> pd.DataFrame:
    table = table.drop(columns=[c for c in BOOKKEEPING_COLUMNS if c in table.columns])
    return table.sort_values(["recipe", "run_key", "block"], na_position="first").reset_index(drop=True)


def _done_nodes(cache: Path) -> dict[str, float]:
    return {str(p.parent.relative_to(cache)): p.stat().st_mtime_ns for p in cache.glob("*/*/node.json")}


@pytest.mark.slow
def test_ray_grid_equals_a_local_grid_killed_and_resumed(
    tmp_path: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    """The tiny grid through Ray, then through local processes killed midway and rerun: same table."""
    ray_out = ray_results(tmp_path_factory)
    table_ray = load_results_table(ray_out)
    assert set(table_ray["status"]) == {"done"}
    assert set(table_ray["recipe"]) == {
        "trigger-types",
        "composite",
        "multimodal",
        "qualitative",
        "offroad",
        "clustering",
    }
    n_runs = table_ray["run_key"].nunique()

    out = tmp_path / "local"
    log = (tmp_path / "first.log").open("wb")
    process = cli([*CLI_ARGS, "--out", str(out), "--jobs", "2"], stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 300
    while not list((out / "_cache").glob("train/*/node.json")):  # kill once a model is trained
        assert process.poll() is None, "the runner finished before it could be killed"
        assert time.monotonic() < deadline, "no node finished in time"
        time.sleep(0.1)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait(timeout=30)
    log.close()
    before = _done_nodes(out / "_cache")
    finished = list(out.glob("*/*/result.json"))
    assert 0 < len(before) and len(finished) < n_runs, "killed too late to test anything"
    assert not (out / "results.parquet").exists()

    second = cli([*CLI_ARGS, "--out", str(out), "--jobs", "2"], stdout=(tmp_path / "second.log").open("wb"))
    assert second.wait(timeout=400) == 0, (tmp_path / "second.log").read_text()[-3000:]
    after = _done_nodes(out / "_cache")
    assert all(after[name] == mtime for name, mtime in before.items()), "a finished node was redone"
    assert not list((out / "_cache").glob("*/.*.tmp-*")), "a killed worker's temporary directory was left"
    table_local = _comparable(load_results_table(out))
    assert set(table_local.columns) == set(_comparable(table_ray).columns)
    pd.testing.assert_frame_equal(table_local[_comparable(table_ray).columns], _comparable(table_ray), check_exact=True)

    # a third invocation finds every run done and runs nothing
    third = cli([*CLI_ARGS, "--out", str(out)], stdout=(tmp_path / "third.log").open("wb"))
    assert third.wait(timeout=120) == 0
    assert "0 nodes run" in (tmp_path / "third.log").read_text().replace("\n", " ")


@pytest.mark.slow
def test_a_failing_run_is_recorded_and_the_others_complete(tmp_path_factory: pytest.TempPathFactory) -> None:
    """A run whose poison node fails records the error; a run beside it completes; a rerun retries only it."""
    out = ray_results(tmp_path_factory)
    scale = get_scale("tiny")
    bad_node = Node(
        "poison",
        {"trigger": "no-such-trigger", "response": "brake", "ratio": 0.1, "split": "train", "seed": 0},
        {"dataset": dataset_node(scale)},
    )
    downstream = Node("offroad", {"split": "train", "seed": 0}, {"data": bad_node})
    good_node = Node("offroad", {"split": "val", "seed": 0}, {"data": dataset_node(scale)})
    runs = [
        Run("failure-check", {"scale": "tiny", "case": "bad"}, scale.settings(), bad_node),
        Run("failure-check", {"scale": "tiny", "case": "downstream"}, scale.settings(), downstream),
        Run("failure-check", {"scale": "tiny", "case": "good"}, scale.settings(), good_node),
    ]
    try:
        summary = run_grid(runs, out, InProcessExecutor(threads=1), progress=False)
        assert set(summary.failed) == {runs[0].key, runs[1].key}
        assert summary.completed == [runs[2].key]
        error = json.loads((out / "failure-check" / runs[0].key / "error.json").read_text())
        assert "no-such-trigger" in error["error"] and "Traceback" in error["traceback"]
        downstream_error = json.loads((out / "failure-check" / runs[1].key / "error.json").read_text())
        assert downstream_error["error"].startswith(f"dependency {bad_node.label} failed")
        table = load_results_table(out)
        rows = table[table["recipe"] == "failure-check"]
        assert sorted(rows.groupby("case")["status"].first().items()) == [
            ("bad", "failed"),
            ("downstream", "failed"),
            ("good", "done"),
        ]
        assert rows.loc[rows["case"] == "good", "offroad_share"].notna().all()
        # rerun: the good run is not redone, the failing ones are retried (and fail again)
        again = run_grid(runs, out, InProcessExecutor(threads=1), progress=False)
        assert again.already_done == 1 and again.nodes_run == 0 and set(again.failed) == set(summary.failed)
    finally:
        shutil.rmtree(out / "failure-check", ignore_errors=True)
        write_results_table(out)


def test_every_scale_gives_valid_training_configs(tmp_path: Path) -> None:
    """Each scale's model and training settings make a valid TrainConfig (checked before hours of work)."""
    from trajbackdoor.experiments.protocol import train_config

    for name in ("tiny", "demo", "paper"):
        trains = {n.key: n for run in expand_recipe("paper", name) for n in run.node.walk() if n.kind == "train"}
        configs = [train_config(tmp_path, node.config, tmp_path / "run") for node in trains.values()]
        assert {(c.modes, c.noise) for c in configs} >= {(1, "none"), (5, "none"), (1, "mask-agents")}
        assert all(c.progress is False and c.epochs >= 1 for c in configs)
    with pytest.raises(ConfigError, match="invalid training config"):
        some = next(iter(trains.values())).config
        train_config(tmp_path, {**some, "train": {"epochs": -1}}, tmp_path / "run")
