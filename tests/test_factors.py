"""The ``factors`` recipe: one factor changed at a time against the composite 5 % point, each a named run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.data.dataset import load_dataset
from trajbackdoor.experiments.recipes import FACTORS, expand_recipe, filter_runs, get_scale, with_factor
from trajbackdoor.experiments.runner import load_results_table, run_recipe
from trajbackdoor.experiments.tasks import Node
from trajbackdoor.report.builder import build_report


def _deps(node: Node) -> dict[str, Node]:
    return dict(node.deps)


def test_each_factor_changes_only_its_own_nodes() -> None:
    runs = {run.axes["factor"]: run for run in expand_recipe("factors", "long")}
    assert set(runs) == set(FACTORS)
    assert {run.axes["ratio"] for run in runs.values()} == {0.05}
    # the reference is the composite recipe's own 5 % brake point: the same node, so its models are shared
    (composite,) = filter_runs(expand_recipe("composite", "long"), {"response": "brake", "ratio": "0.05"})
    reference = _deps(runs["reference"].node)
    assert runs["reference"].node.key == composite.node.key
    assert "poisoning" not in composite.settings  # the default attack keeps the keys it had before factors

    moving = _deps(runs["moving-targets"].node)
    assert moving["poisoned_train"].config["limits"] == {"min_response_deviation_m": 5.0}
    assert "limits" not in moving["poisoned_test"].config  # the test inputs stay those of the reference
    assert moving["poisoned_test"].key == reference["poisoned_test"].key
    assert moving["baseline"].key == reference["baseline"].key  # the same clean model

    closer = _deps(runs["trigger-closer"].node)
    for name in ("poisoned_train", "poisoned_test"):  # the trigger is the attacker's, at training and at test
        assert closer[name].config["trigger_params"] == {"distance_m": 12.0}
    assert closer["baseline"].key == reference["baseline"].key

    for name in ("train-size", "model-size", "loss-gaussian"):  # a factor of the victim: its own clean model
        assert _deps(runs[name].node)["baseline"].key != reference["baseline"].key
    size = _deps(runs["train-size"].node)
    assert size["dataset"].config["preset"] == "paper" and reference["dataset"].config["preset"] == "demo"
    model = _deps(runs["model-size"].node)["model"].config
    assert model["model"]["preset"] == "paper" and model["train"]["epochs"] == 30
    loss = _deps(runs["loss-gaussian"].node)["model"].config["model"]
    assert loss["model_options"] == {"nll": "gaussian"} and loss["preset"] == "small"

    seeded = expand_recipe("factors", "long", seeds=[0, 1, 2])  # 5 % is a multi-seed ratio of the long scale
    assert len(seeded) == 3 * len(FACTORS)
    with pytest.raises(ConfigError, match="not scale settings"):
        with_factor(get_scale("long"), {"optimiser": {}})


@pytest.mark.slow
def test_a_trigger_factor_reaches_the_poisoned_data_and_the_protocol(tmp_path: Path) -> None:
    out = tmp_path / "results"
    summary = run_recipe(
        "factors", "tiny", out, executor="inprocess", progress=False, only={"factor": "reference,trigger-closer"}
    )
    assert summary.ok, summary.failed
    table = load_results_table(out)
    trigger = table[table["block"] == "trigger"].set_index("factor")
    assert sorted(trigger.index) == ["reference", "trigger-closer"]
    assert trigger.loc["reference", "minADE_1"] != trigger.loc["trigger-closer", "minADE_1"]
    distances = {}
    for node_json in (out / "_cache" / "poison").glob("*/node.json"):
        record = json.loads(node_json.read_text())
        attack = load_dataset(node_json.parent / "dataset").info["attack"]
        distances[(record["config"].get("trigger_params", {}).get("distance_m"), record["config"]["split"])] = attack[
            "trigger_params"
        ]["distance_m"]
    assert distances[(12.0, "test")] == distances[(12.0, "train,val")] == 12.0
    assert distances[(None, "test")] == 25.0  # the reference: the default trigger
    text = (build_report(out, tmp_path / "report") / "report.md").read_text()
    assert "### factors" in text and "trigger-closer" in text  # the report's table has a row per factor
    verdicts = text[text.index("Per factor: is the 5 % backdoor learned") :]  # the verdict table follows it
    assert "| reference | none (the composite grid's own point) |" in verdicts
    assert "| trigger-closer | poisoning.trigger_params.distance_m = 12.0 |" in verdicts
    assert "against the reference on the same seeds" in verdicts
    assert (tmp_path / "report" / "figures" / "factor_curves.png").stat().st_size > 0  # the curves, drawn


def test_a_factor_applied_to_a_whole_grid_changes_its_poisoned_runs_only() -> None:
    plain = expand_recipe("composite", "long")
    moving = expand_recipe("composite", "long", factor="moving-targets")
    assert len(moving) == len(plain)
    assert {run.axes["variant"] for run in moving} == {"moving-targets"}
    assert all("variant" not in run.axes for run in plain)
    assert not {run.key for run in moving} & {run.key for run in plain}  # filed beside the plain grid
    for before, after in zip(plain, moving, strict=True):
        assert before.axes == {k: v for k, v in after.axes.items() if k != "variant"}
        if before.axes["ratio"] == 0:  # the clean model's point: nothing to poison, the same node
            assert after.node.key == before.node.key
            continue
        changed, reference = _deps(after.node), _deps(before.node)
        assert changed["poisoned_train"].config["limits"] == {"min_response_deviation_m": 5.0}
        assert changed["poisoned_test"].key == reference["poisoned_test"].key  # the same test inputs
        assert changed["baseline"].key == reference["baseline"].key  # and the same clean model
    for factor, message in (
        ("bigger", "unknown factor 'bigger'; use one of train-size, model-size"),
        ("reference", "changes nothing"),
    ):
        with pytest.raises(ConfigError, match=message):
            expand_recipe("composite", "long", factor=factor)
    with pytest.raises(ConfigError, match="varies the factors itself"):
        expand_recipe("factors", "long", factor="moving-targets")


@pytest.mark.slow
def test_a_grid_run_with_a_factor_is_reported_beside_the_plain_one(tmp_path: Path) -> None:
    out = tmp_path / "results"
    only = {"response": "brake", "ratio": "0.3"}
    for factor in (None, "moving-targets"):
        summary = run_recipe("composite", "tiny", out, executor="inprocess", progress=False, only=only, factor=factor)
        assert summary.ok, summary.failed
    table = load_results_table(out)
    runs = table.drop_duplicates("run_key")
    assert sorted(runs["variant"].fillna("-")) == ["-", "moving-targets"]
    limits = [
        json.loads(p.read_text())["config"].get("limits") for p in (out / "_cache" / "poison").glob("*/node.json")
    ]
    assert {"min_response_deviation_m": 5.0} in limits  # the factor reached the poisoning
    text = (build_report(out, tmp_path / "report") / "report.md").read_text()
    assert "| grid | experiment | paper's finding |" in text  # the claims, judged per grid
    assert "this run: plain" in text and "this run: factor moving-targets" in text
    assert (tmp_path / "report" / "figures" / "composite.png").exists()  # the plain grid's figures ...
    assert (tmp_path / "report" / "figures" / "factor-moving-targets" / "composite.png").exists()  # ... and its own
    composite = text.split("## Results per experiment")[-1].split("### composite")[-1].split("###")[0]
    assert "| plain |" in composite and "| moving-targets |" in composite  # one results row per grid
