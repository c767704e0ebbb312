"""The masking grid with both TARs (the curve runs keep their keys) and the leaderboard against the realistic attack:
every defense against the moving-targets backdoors, a random-removal control per retraining defense, the floor,
and leaderboard.csv (one row per defense x backdoored model)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from trajbackdoor.defenses.leaderboard import CONTROL_SUFFIX, PLANS
from trajbackdoor.defenses.retrain import FILTERED_DATASET
from trajbackdoor.experiments.pack import FILTERED_DATASET as PACKED_OUT_FILTERED
from trajbackdoor.experiments.pack import pack_results
from trajbackdoor.experiments.recipes import (
    FLOOR,
    LEADERBOARD_POINTS,
    MASKING_RESPONSES,
    NOISES,
    expand_recipe,
)
from trajbackdoor.experiments.runner import CACHE_DIR, load_results_table, run_recipe
from trajbackdoor.report.builder import build_report
from trajbackdoor.report.leaderboard import (
    CSV_COLUMNS,
    plot_realistic_leaderboard,
    realistic_figure_rows,
    realistic_leaderboard,
    realistic_sections,
    realistic_summary,
    target_met,
)

#: digest of the masking grid's curve runs (run key and node key), from the code before the brake TAR joined it
CURVE_DIGESTS = {("demo", None, None): "8f4872b67fc3ea58", ("long", (0, 1), "moving-targets"): "3b75ccca903e3bd8"}
RETRAINING = [plan.label for plan in PLANS if plan.retrain]


def test_masking_runs_both_tars_and_keeps_the_curve_runs_keys() -> None:
    runs = expand_recipe("masking", "demo")
    assert {(r.axes["response"], r.axes["ratio"], r.axes["noise"]) for r in runs} == {
        (response, ratio, noise) for response in MASKING_RESPONSES for ratio in (0.0, 0.10, 0.30) for noise in NOISES
    }
    assert set(MASKING_RESPONSES) == {"curve", "brake"}
    for (scale, seeds, factor), digest in CURVE_DIGESTS.items():
        grid = expand_recipe("masking", scale, seeds=seeds, factor=factor)
        curve = [r for r in grid if r.axes["response"] == "curve"]
        text = "\n".join(sorted(f"{r.key} {r.node.key}" for r in curve))
        assert hashlib.sha256(text.encode()).hexdigest()[:16] == digest, (scale, factor)
    # the clean models (ratio 0, one per noise) are shared by both TARs: the brake adds no clean training
    clean = {(r.axes["response"], r.axes["noise"]): r.node.deps["model"].key for r in runs if r.axes["ratio"] == 0.0}
    assert all(clean[("brake", noise)] == clean[("curve", noise)] for noise in NOISES)


def test_the_leaderboard_grid_defends_the_moving_targets_models_without_training_them_again() -> None:
    runs = expand_recipe("leaderboard", "long", seeds=[0, 1, 2])
    per_model = len(PLANS) + len(RETRAINING) + 1  # the defenses, the controls, the floor
    assert len(runs) == len(LEADERBOARD_POINTS) * 3 * per_model
    assert {(r.axes["response"], r.axes["ratio"], r.axes["seed"]) for r in runs} == {
        (response, ratio, seed) for response, ratio in LEADERBOARD_POINTS for seed in (0, 1, 2)
    }
    labels = {r.axes["defense"] for r in runs}
    assert labels == {p.label for p in PLANS} | {f"{label}{CONTROL_SUFFIX}" for label in RETRAINING} | {FLOOR}
    # the models are the composite grid's with --factor moving-targets (done in the long store): no new training
    composite = expand_recipe("composite", "long", seeds=[0, 1, 2], factor="moving-targets")
    composite_trainings = {n.key for r in composite for n in r.node.walk() if n.kind == "train"}
    trainings = {n.key for r in runs for n in r.node.walk() if n.kind == "train"}
    assert trainings <= composite_trainings and len(trainings) == 9 + 1  # 3 points x 3 seeds, the clean model
    for run in runs:
        node = run.node
        if run.axes["defense"] == FLOOR:
            assert node.kind == "effect" and node.deps["model"].deps["data"].kind == "dataset"  # the clean model
            assert node.deps["data"].config["limits"] == {"min_response_deviation_m": 5.0}
        elif run.axes["defense"].endswith(CONTROL_SUFFIX):
            # the control of the same defense against the same model
            assert node.kind == "defense-control" and node.config["of"] == run.axes["defense"][: -len(CONTROL_SUFFIX)]
            assert node.deps["defense"].config["label"] == node.config["of"] and node.deps["defense"].config["retrain"]
            assert node.deps["model"].key == node.deps["defense"].deps["model"].key
        else:
            assert node.kind == "defense" and node.deps["model"].deps["data"].config["ratio"] == run.axes["ratio"]
    # the plain defenses recipe is untouched: its nodes are still the 30 % demo backdoor's
    assert {r.node.deps["data"].config["ratio"] for r in expand_recipe("defenses", "long")} == {0.30}


def test_the_leaderboard_grid_at_the_tiny_scale_expands() -> None:
    runs = expand_recipe("leaderboard", "tiny")
    assert len(runs) == len(LEADERBOARD_POINTS) * (len(PLANS) + len(RETRAINING) + 1)
    assert len({r.key for r in runs}) == len(runs)
    options = {r.axes["defense"]: r.node.config.get("options") for r in runs if r.node.kind == "defense"}
    assert options["spectral"] == {"pseudo_classes": 2, "min_class_size": 5}  # the tiny scale's defense options


def _synthetic_table() -> pd.DataFrame:
    rows = []
    for seed, asr_after in ((0, 0.10), (1, 0.30)):
        common = {"recipe": "leaderboard", "status": "done", "response": "brake", "ratio": 0.05, "seed": seed}
        rows.append({**common, "defense": FLOOR, "block": "floor", "asr_2m_moved": 0.15, "clean_minADE_1": 2.7})
        for label, kind_figures in (
            ("counterfactual", {"auroc": 0.97, "asr_2m_moved_after": 0.17, "clean_minADE_1_after": 2.55}),
            ("spectral", {"auroc": 0.6, "asr_2m_moved_after": asr_after, "clean_minADE_1_after": 2.6}),
            ("spectral (random removal)", {"auroc": 0.5, "asr_2m_moved_after": 0.7, "clean_minADE_1_after": 2.5}),
        ):
            rows.append(
                {
                    **common,
                    "defense": label,
                    "block": "leaderboard",
                    "asr_2m_moved_before": 0.72,
                    "clean_minADE_1_before": 2.5,
                    "clean_minADE_1_rise": kind_figures["clean_minADE_1_after"] / 2.5 - 1,
                    **kind_figures,
                }
            )
    return pd.DataFrame(rows)


def test_leaderboard_csv_has_a_row_per_defense_and_model_with_the_floor() -> None:
    frame = realistic_leaderboard(_synthetic_table())
    assert list(frame.columns) == list(CSV_COLUMNS)
    assert len(frame) == 3 * 2  # three defenses x two seeds; the floor is a column, not a row
    assert set(frame["asr_floor"]) == {0.15}
    assert dict(zip(frame["defense"], frame["kind"], strict=False)) == {
        "counterfactual": "test-time",
        "spectral": "data-side",
        "spectral (random removal)": "control",
    }
    assert list(frame["defense"][:4]) == ["counterfactual", "counterfactual", "spectral", "spectral"]  # plan order
    spectral = frame[frame["defense"] == "spectral"].set_index("seed")
    assert spectral.loc[1, "asr_after"] == 0.30 and spectral.loc[0, "asr_before"] == 0.72

    summary = realistic_summary(frame).set_index("defense")
    assert summary.loc["spectral", "asr_after"] == "0.20 (0.10-0.30)" and summary.loc["spectral", "seeds"] == 2
    assert summary.loc["counterfactual", "target"] == "yes"  # AUROC 0.97, 2 points above the floor, rise 2 %
    assert summary.loc["spectral", "target"] == "no"  # data-side at 5 %: AUROC 0.6 < 0.9
    assert summary.loc["spectral (random removal)", "target"] == "n/a"
    assert target_met("test-time", 0.05, 0.99, 0.25, 0.15, 0.01) == "no"  # 10 points above the floor
    assert realistic_leaderboard(pd.DataFrame()).empty


def test_the_realistic_leaderboard_figure_has_a_row_per_defense_and_the_same_bytes_twice(tmp_path: Path) -> None:
    frame = realistic_leaderboard(_synthetic_table())
    assert realistic_figure_rows(frame) == [
        ("counterfactual", "test-time"),
        ("spectral", "data-side"),
        ("spectral (random removal)", "control"),
    ]
    first = plot_realistic_leaderboard(frame, tmp_path / "a")
    second = plot_realistic_leaderboard(frame, tmp_path / "b")
    assert [p.name for p in first] == ["defenses_realistic.png", "defenses_realistic.pdf"]
    assert all(a.read_bytes() == b.read_bytes() and a.stat().st_size > 5000 for a, b in zip(first, second, strict=True))
    sections = realistic_sections(_synthetic_table(), tmp_path / "c")
    assert [s.kind for s in sections] == ["heading", "text", "table", "figure"]


@pytest.mark.slow
def test_a_tiny_control_retrains_a_random_removal_of_the_defense_s_size(tmp_path: Path) -> None:
    out = tmp_path / "results"
    only = {"response": "brake", "ratio": "0.05", "defense": f"spectral,spectral{CONTROL_SUFFIX},{FLOOR}"}
    summary = run_recipe("leaderboard", "tiny", out, executor="inprocess", progress=False, only=only)
    assert summary.ok and len(summary.completed) == 3, summary.failed
    cache = out / CACHE_DIR
    (control,) = [p.parent for p in (cache / "defense-control").glob("*/node.json")]
    (defense,) = [p.parent for p in (cache / "defense").glob("*/node.json")]
    ours = json.loads((control / "control" / "retrain.json").read_text())
    theirs = json.loads((defense / "defense" / "retrain.json").read_text())
    assert ours["n_removed"] == theirs["n_removed"] > 0  # the same size, other rows
    flagged = pd.read_parquet(control / "control" / "samples.parquet")
    flagged_by_defense = pd.read_parquet(defense / "defense" / "samples.parquet")
    assert flagged["flagged"].sum() == flagged_by_defense["flagged"].sum()
    assert not np.array_equal(flagged["flagged"].to_numpy(), flagged_by_defense["flagged"].to_numpy())
    assert (control / "control" / "retrained-run" / "best.pt").exists()  # retrained the same way

    table = load_results_table(out)
    report = build_report(out, tmp_path / "report")
    csv = pd.read_csv(report / "leaderboard.csv")
    assert list(csv["defense"]) == ["spectral", f"spectral{CONTROL_SUFFIX}"]
    assert list(csv["kind"]) == ["data-side", "control"]
    floor = table[(table["recipe"] == "leaderboard") & (table["block"] == "floor")]["asr_2m_moved"]
    assert np.allclose(csv["asr_floor"], float(floor.iloc[0]))
    assert csv["asr_before"].nunique() == 1  # the same model before either removal
    text = (report / "report.md").read_text()
    assert "## Defenses against the realistic attack" in text and "figures/defenses_realistic.png" in text

    # a pack keeps what the report and the control read (report.json, samples.parquet), not the datasets the
    # defense and its control retrained on, nor their retrained weights; its report gives the same rows
    assert FILTERED_DATASET == PACKED_OUT_FILTERED and (defense / "defense" / FILTERED_DATASET).is_dir()
    packed = pack_results(out, tmp_path / "packed")
    assert packed.dropped_filtered_files > 0 and packed.dropped_model_files > 0
    for node in (defense, control):
        copy = tmp_path / "packed" / node.relative_to(out)
        assert not list(copy.rglob(FILTERED_DATASET)) and not list(copy.rglob("*.pt"))
        assert list(copy.rglob("report.json")) and list(copy.rglob("samples.parquet"))
    again = build_report(tmp_path / "packed", tmp_path / "report-packed")
    assert (again / "leaderboard.csv").read_text() == (report / "leaderboard.csv").read_text()
