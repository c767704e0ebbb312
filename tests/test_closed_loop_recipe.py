"""The closed-loop recipe (issue 30) on the grid runner: its models are the composite grid's, one results row per
cell, resumable, and the report's closed-loop section (table, the ego's speed figure, a storyboard)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libsumo")

from tiny_grid import ray_results
from trajbackdoor.closed_loop.metrics import TABLE_METRICS
from trajbackdoor.experiments.pack import PACKED_FILE, pack_results
from trajbackdoor.experiments.recipes import EXTRA_RECIPES, expand_recipe
from trajbackdoor.experiments.runner import CACHE_DIR, load_results_table, run_recipe
from trajbackdoor.experiments.tasks import node_dir
from trajbackdoor.report.builder import build_report
from trajbackdoor.report.closed_loop import PROFILE_FIGURE, STORYBOARD_FIGURE, closed_loop_sections

REPO = Path(__file__).resolve().parents[1]
#: the long grid's composite/brake moving-targets 10 % seed 1 model and its clean model (docs/long-report/store)
LONG_BACKDOORED, LONG_CLEAN = "d12c17a9c45c30f8", "bfc447449d4dee47"
CELLS = {f"{p}/{t}" for p in ("oracle", "constant-velocity", "clean", "backdoored") for t in ("on", "off")}


def test_the_recipes_models_are_the_composite_grids() -> None:
    (long,) = expand_recipe("closed-loop", "long")
    assert (long.node.deps["model"].key, long.node.deps["baseline"].key) == (LONG_BACKDOORED, LONG_CLEAN)
    assert (REPO / "docs/long-report/store/_cache/train" / LONG_BACKDOORED / "node.json").exists()
    assert long.node.config["episodes"] == 200 and long.node.config["defense"] == "counterfactual"
    composite = expand_recipe("composite", "long", seeds=[0, 1, 2], factor="moving-targets")
    assert LONG_BACKDOORED in {n.key for r in composite for n in r.node.walk() if n.kind == "train"}
    for scale in ("tiny", "demo"):  # the composite/brake 30 % model and the clean one of the composite grid
        (run,) = expand_recipe("closed-loop", scale)
        trained = {n.key for r in expand_recipe("composite", scale) for n in r.node.walk() if n.kind == "train"}
        assert {run.node.deps["model"].key, run.node.deps["baseline"].key} <= trained
    assert expand_recipe("closed-loop", "paper") == []  # the paper's sample configuration is not the loop's
    assert "closed-loop" in EXTRA_RECIPES  # not an experiment of the paper: the paper grid keeps its runs


def test_tiny_recipe_runs_resumes_and_reports(tmp_path_factory: pytest.TempPathFactory, tmp_path: Path) -> None:
    (run,) = expand_recipe("closed-loop", "tiny")
    # the models (and what they were made from) come from the session's tiny grid: the runner reuses cached nodes
    grid = ray_results(tmp_path_factory)
    out = tmp_path / "results"
    for node in run.node.walk():
        if node.kind != "closed-loop":
            shutil.copytree(
                node_dir(grid / CACHE_DIR, node.kind, node.key), node_dir(out / CACHE_DIR, node.kind, node.key)
            )
    summary = run_recipe("closed-loop", "tiny", out, executor="local", jobs=1, progress=False)
    assert summary.ok, summary.failed
    assert (summary.nodes_run, summary.completed) == (1, [run.key])  # the closed-loop node only
    table = load_results_table(out)
    rows = table[table["recipe"] == "closed-loop"]
    assert set(rows["block"]) == CELLS and len(rows) == len(CELLS)  # one row per cell
    metrics = [*TABLE_METRICS, "hard_brake_share"]
    for name in metrics:
        values = rows[[name, f"{name}_lo", f"{name}_hi"]].to_numpy(dtype=np.float64)
        assert np.isfinite(values).all(), name
        assert (values[:, 1] <= values[:, 0] + 1e-9).all() and (values[:, 0] <= values[:, 2] + 1e-9).all(), name
    assert (rows["episodes"] == 1).all() and (rows["failed"] == 0).all()
    assert (rows.loc[rows["block"].str.startswith("oracle/"), "time_lost_s"].abs() < 1e-6).all()

    again = run_recipe("closed-loop", "tiny", out, executor="local", jobs=1, progress=False)
    assert (again.already_done, again.nodes_run, again.completed) == (1, 0, [])

    report = build_report(out, tmp_path / "report")
    text = (report / "report.md").read_text()
    assert "## The backdoor in the loop (closed-loop)" in text
    assert "| predictor | trigger | episodes | failed | attack success | hard-brake share |" in text
    assert text.count("| backdoored | on |") == 1
    for name in (f"{PROFILE_FIGURE}.png", f"{PROFILE_FIGURE}.pdf", f"{STORYBOARD_FIGURE}.png"):
        assert (report / "figures" / name).stat().st_size > 1000, name
    assert f"figures/{PROFILE_FIGURE}.png" in text and f"figures/{STORYBOARD_FIGURE}.png" in text
    # the same results, the same figure bytes
    closed_loop_sections(table, out, tmp_path / "again")
    for name in (f"{PROFILE_FIGURE}.png", f"{PROFILE_FIGURE}.pdf", f"{STORYBOARD_FIGURE}.png"):
        assert (tmp_path / "again" / name).read_bytes() == (report / "figures" / name).read_bytes(), name

    # a pack leaves the episode traces out (recorded), unless asked: the table stays, the figures go
    packed = pack_results(out, tmp_path / "packed")
    traces = sorted(p.relative_to(out) for p in out.glob(f"{CACHE_DIR}/closed-loop/*/*/episodes/*/*"))
    assert traces and packed.dropped_episodes == len({p.parent for p in traces})
    assert not list((tmp_path / "packed").rglob("episodes"))
    (record,) = (tmp_path / "packed").glob(f"{CACHE_DIR}/closed-loop/*/{PACKED_FILE}")
    assert json.loads(record.read_text())["dropped"] == ["grid/episodes"]
    packed_text = (build_report(tmp_path / "packed", tmp_path / "report-packed") / "report.md").read_text()
    assert packed_text.count("| backdoored | on |") == 1 and "without their episode traces" in packed_text
    assert f"figures/{PROFILE_FIGURE}.png" not in packed_text
    pack_results(out, tmp_path / "packed-episodes", episodes=True)
    assert all((tmp_path / "packed-episodes" / trace).is_file() for trace in traces)
