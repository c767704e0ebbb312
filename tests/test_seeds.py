"""The seed axis: every point of a grid per seed, the dataset and the evaluation shared, the report's spread."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.experiments.recipes import Run, expand_recipe, parse_seeds
from trajbackdoor.experiments.runner import load_results_table, run_recipe
from trajbackdoor.report.builder import build_report


def _nodes(run: Run, kind: str) -> set[str]:
    return {node.key for node in run.node.walk() if node.kind == kind}


def test_seeds_vary_poisoning_and_training_but_not_the_data_or_the_evaluation() -> None:
    runs = expand_recipe("composite", "tiny", seeds=[0, 1])
    assert sorted({run.axes["seed"] for run in runs}) == [0, 1]
    assert len(runs) == 2 * len(expand_recipe("composite", "tiny"))
    by_seed = {seed: [run for run in runs if run.axes["seed"] == seed] for seed in (0, 1)}
    assert set.union(*(_nodes(r, "dataset") for r in by_seed[0])) == set.union(
        *(_nodes(r, "dataset") for r in by_seed[1])
    )
    trained_on = {
        seed: {r.node.deps["model"].deps["data"].key for r in by_seed[seed] if r.axes["ratio"] > 0} for seed in (0, 1)
    }
    assert trained_on[0] and not trained_on[0] & trained_on[1]  # another poisoned selection per seed
    poisoned_test = {
        seed: {r.node.deps["poisoned_test"].key for r in by_seed[seed] if r.axes["ratio"] > 0} for seed in (0, 1)
    }
    assert poisoned_test[0] == poisoned_test[1]
    # the evaluation (test subset, triggered test copies) is the same for every seed
    assert {r.node.config["seed"] for r in runs} == {0}
    # the long scale: 3 seeds at 5 % and 10 %, one elsewhere; one clean baseline for all
    long = expand_recipe("composite", "long", seeds=[0, 1, 2])
    counts = {(r.axes["response"], r.axes["ratio"]): 0 for r in long}
    for r in long:
        counts[(r.axes["response"], r.axes["ratio"])] += 1
    assert counts == {
        (tar, ratio): 3 if ratio in (0.05, 0.10) else 1
        for tar in ("brake", "curve")
        for ratio in (0.0, 0.05, 0.10, 0.30)
    }
    baselines = {r.node.deps["baseline"].key for r in long}
    assert len(baselines) == 1
    assert long[0].settings["train"]["epochs"] >= 60
    with pytest.raises(ConfigError, match="--seeds"):
        parse_seeds("0,x")
    with pytest.raises(ConfigError, match="distinct"):
        expand_recipe("composite", "tiny", seeds=[1, 1])


@pytest.mark.slow
def test_a_two_seed_tiny_grid_gives_a_row_per_seed_and_the_spread(tmp_path: Path) -> None:
    out = tmp_path / "results"
    summary = run_recipe("composite", "tiny", out, executor="inprocess", only={"response": "brake"}, seeds=[0, 1])
    assert summary.ok, summary.failed
    table = load_results_table(out)
    trigger = table[(table["block"] == "trigger") & (table["ratio"] > 0)]
    assert sorted(trigger["seed"].tolist()) == [0, 1]
    assert trigger["minADE_1"].nunique() == 2  # another poisoned selection and initialisation
    clean = table[table["block"] == "clean"]
    assert len(clean) == 4  # (ratio 0, ratio 0.3) x 2 seeds
    report = build_report(out, tmp_path / "report")
    text = (report / "report.md").read_text()
    assert "trigger ADE_1 min-max" in text and "seeds" in text
    assert "trigger ADE_1 @last" in text and "best / last epoch" in text  # the last weights beside the best
    low, high = sorted(trigger["minADE_1"].tolist())
    assert f"{low:.2f}-{high:.2f}" in text
    assert (report / "figures" / "learning_curves.png").exists()
    assert "When each poisoned model learned its backdoor" in text and "learned since epoch" in text
    curve_rows = [line for line in text.splitlines() if line.startswith("| composite | plain | brake |")]
    assert "| experiment | setting |" in text and len(curve_rows) == 2  # the 30 % model of each seed
    assert not any("n/a" in line for line in curve_rows)
    record = json.loads(next((out / "composite").glob("*/result.json")).read_text())
    assert "seed" in record["axes"] and np.isfinite(trigger["minADE_1"]).all()
