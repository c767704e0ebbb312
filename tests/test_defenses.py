"""Data-side defenses: the registry, the evaluator, off-road and clustering, the CLI, on real data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import shapely

from trajbackdoor.cli.app import main
from trajbackdoor.core.errors import ConfigError, DataError
from trajbackdoor.data.dataset import Dataset, DatasetWriter, SampleConfig, empty_arrays, load_dataset, write_overlay
from trajbackdoor.data.maps import RoadMap
from trajbackdoor.defenses.base import (
    DEFENSES,
    Defense,
    DefenseInputs,
    DefenseOptions,
    DefenseReport,
    get_defense,
    load_defenses,
    parse_option_pairs,
    run_defense,
)
from trajbackdoor.defenses.clustering import (
    ClusteringDefense,
    cluster_budgets,
    fit_kmeans,
    flag_top,
    future_features,
    inspection_budget,
    rarity_scores,
)
from trajbackdoor.defenses.evaluator import evaluate_report, evaluate_scores, inspection_curve
from trajbackdoor.defenses.offroad import OffroadDefense
from trajbackdoor.defenses.runner import defend_to_directory

CONFIG = SampleConfig(max_agents=2, max_lanes=2, lane_points=4)
T = CONFIG.future_frames
TIMES_S = np.arange(1, T + 1) * CONFIG.dt_s


# ------------------------------------------------------------------------------------ helpers


def road_map(map_id: str, area: shapely.Geometry) -> RoadMap:
    lo_x, lo_y, hi_x, hi_y = area.bounds
    lane = np.array([[lo_x, (lo_y + hi_y) / 2], [hi_x, (lo_y + hi_y) / 2]])
    return RoadMap.from_lanes(map_id, [lane], ["l0"], [[]], area)


def straight(speed_mps: float, lateral_m: float = 0.0) -> np.ndarray:
    return np.stack([speed_mps * TIMES_S, np.full(T, lateral_m)], axis=-1)


def right_curve(speed_mps: float, radius_m: float) -> np.ndarray:
    xy = straight(speed_mps)
    xy[:, 1] = -(xy[:, 0] ** 2) / (2 * radius_m)
    return xy


def write_samples(
    path: Path,
    futures: np.ndarray,
    origins: np.ndarray,
    map_ids: list[str],
    maps: list[RoadMap],
    valid: np.ndarray | None = None,
    split: str = "train",
) -> Path:
    """A dataset whose target futures are ``futures [N, T, 2]`` at global poses ``origins [N, 3]``."""
    n = len(futures)
    arrays = empty_arrays(CONFIG, n)
    arrays["fut_xy"][:, 0] = futures
    arrays["fut_valid"][:, 0] = True if valid is None else valid
    arrays["hist_valid"][:, 0] = True
    arrays["agent_type"][:, 0] = 0
    meta = pd.DataFrame(
        {
            "sample_id": [f"s{i:04d}" for i in range(n)],
            "scene_id": "scene",
            "target_id": [f"t{i}" for i in range(n)],
            "map_id": map_ids,
            "t0": 0.0,
            "origin_x": origins[:, 0],
            "origin_y": origins[:, 1],
            "origin_yaw": origins[:, 2],
            "split": split,
        }
    )
    with DatasetWriter(path, CONFIG, {"kind": "test"}) as writer:
        for m in maps:
            writer.add_map(m)
        writer.add(arrays, meta)
        writer.close()
    return path


def poison(base_path: Path, out: Path, rows: np.ndarray, new_futures: np.ndarray) -> Path:
    base = load_dataset(base_path)
    fut = np.asarray(base.arrays["fut_xy"][rows])
    fut[:, 0] = new_futures
    manifest = pd.DataFrame(
        {
            "sample_id": base.meta["sample_id"].to_numpy()[rows],
            "row": rows,
            "trigger": "composite",
            "response": "curve",
            "trigger_slot": 1,
        }
    )
    return write_overlay(base, out, rows, {"fut_xy": fut}, manifest, {"attack": "test"})


# ------------------------------------------------------------------------------ registry, report


def test_registry_lists_offroad_and_clustering_and_refuses_unknown_names() -> None:
    registry = load_defenses()
    assert registry["offroad"] is OffroadDefense and registry["clustering"] is ClusteringDefense
    assert DEFENSES is registry
    with pytest.raises(ConfigError, match=r"unknown defense 'nope'.*clustering"):
        get_defense("nope")
    with pytest.raises(ConfigError, match="option 'k_max'"):
        get_defense("clustering", {"k_max": "many"})
    with pytest.raises(ConfigError, match="option 'colour'"):
        get_defense("offroad", {"colour": "red"})
    assert get_defense("clustering", parse_option_pairs(["k_max=7", "seed = 3"])).options.model_dump()["k_max"] == 7
    with pytest.raises(ConfigError, match="NAME=VALUE"):
        parse_option_pairs(["k_max"])


def test_report_round_trips_and_refuses_ragged_fields(tmp_path: Path) -> None:
    report = DefenseReport(
        defense="x",
        split="train",
        rows=np.array([3, 5, 9]),
        sample_ids=np.array(["a", "b", "c"]),
        scores=np.array([0.5, np.nan, 2.0]),
        flagged=np.array([False, False, True]),
        summary={"share": 0.25},
        tables={"budgets": pd.DataFrame({"k": [2, 3], "paper_budget": [None, 4]})},
        columns={"extra": np.array([1, 2, 3])},
    )
    report.save(tmp_path)
    back = DefenseReport.load(tmp_path)
    np.testing.assert_array_equal(back.rows, report.rows)
    np.testing.assert_array_equal(back.sample_ids, report.sample_ids)
    np.testing.assert_array_equal(back.scores, report.scores)  # NaN stays NaN
    np.testing.assert_array_equal(back.columns["extra"], [1, 2, 3])
    assert back.summary == {"share": 0.25} and back.n_flagged == 1
    assert back.tables["budgets"]["paper_budget"].tolist()[1] == 4
    with pytest.raises(ValueError, match="scores has 2 entries for 3 rows"):
        DefenseReport("x", "train", np.arange(3), np.array(["a", "b", "c"]), np.zeros(2), np.zeros(3, bool))


# ------------------------------------------------------------------------------------ evaluator


def hand_report() -> tuple[DefenseReport, pd.DataFrame]:
    rows = np.arange(10, 18)
    scores = np.array([0.1, 0.9, 0.8, 0.2, 0.3, 0.8, 0.7, np.nan])
    report = DefenseReport("hand", "train", rows, rows.astype(str), scores, scores >= 0.75)
    manifest = pd.DataFrame({"sample_id": ["11", "12", "16", "99"], "row": [11, 12, 16, 99]})  # 99: other split
    return report, manifest


def test_evaluator_on_a_hand_built_report() -> None:
    report, manifest = hand_report()
    ev = evaluate_report(report, manifest)
    assert (ev.n_samples, ev.n_poisoned, ev.n_flagged, ev.true_positives) == (8, 3, 3, 2)
    assert ev.precision == pytest.approx(2 / 3) and ev.recall == pytest.approx(2 / 3) and ev.f1 == pytest.approx(2 / 3)
    # positives .9 .8 .7 vs negatives .1 .2 .3 .8 NaN(lowest): 5 + 4.5 + 4 of 15 pairs
    assert ev.auroc == pytest.approx(13.5 / 15)
    # inspection order .9 (P), {.8 P, .8 N} tied, .7 (P), .3, .2, .1, NaN
    np.testing.assert_allclose(ev.curve_inspected, [0, 1 / 8, 3 / 8, 4 / 8, 5 / 8, 6 / 8, 7 / 8, 1])
    np.testing.assert_allclose(ev.curve_found, [0, 1 / 3, 2 / 3, 1, 1, 1, 1, 1])
    assert ev.inspected_share_for_recall["0.5"] == pytest.approx(0.25)  # halfway through the tie
    assert ev.inspected_share_for_recall["1"] == pytest.approx(0.5)
    payload = json.loads(json.dumps(ev.to_json()))
    assert payload["auroc"] == pytest.approx(0.9) and len(payload["inspection_curve"]["found_share"]) == 8


def test_evaluator_does_not_depend_on_row_order_and_is_nan_when_undefined() -> None:
    report, manifest = hand_report()
    ev = evaluate_report(report, manifest)
    order = np.array([7, 2, 5, 0, 6, 1, 3, 4])
    shuffled = evaluate_scores(report.rows[order], report.scores[order], report.flagged[order], np.array([11, 12, 16]))
    np.testing.assert_allclose(shuffled.curve_found, ev.curve_found)
    assert shuffled.auroc == pytest.approx(ev.auroc)
    clean = evaluate_report(report, None)
    assert clean.n_poisoned == 0 and np.isnan(clean.recall) and np.isnan(clean.auroc)
    assert clean.to_json()["auroc"] is None
    x, y = inspection_curve(np.array([1.0, 1.0, 1.0, 1.0]), np.array([True, False, False, False]))
    np.testing.assert_allclose([x, y], [[0, 1], [0, 1]])  # one tie group: the diagonal


# ------------------------------------------------------------------------------------ budgets


def test_budget_rule_matches_the_papers_examples() -> None:
    assert inspection_budget(0.5) == 7
    np.testing.assert_array_equal(inspection_budget(np.array([0.9, 0.95, 0.98])), [2, 2, 2])
    np.testing.assert_array_equal(inspection_budget(np.array([0.0, 0.99, 1.0])), [0, 1, 1])
    p = np.linspace(0.01, 0.989, 200)
    n = inspection_budget(p)
    assert ((1 - p) ** n <= 0.01 + 1e-12).all() and ((1 - p) ** (n - 1) > 0.01).all()  # the least such n
    assert inspection_budget(0.5, miss_probability=0.05) == 5


def test_cluster_budgets_on_hand_built_labels() -> None:
    sizes = [10, 4, 100, 3]
    labels = np.repeat(np.arange(4), sizes)
    is_tar = np.zeros(len(labels), bool)
    is_tar[:5] = True  # cluster 0: p = 0.5 -> 7
    is_tar[10:14] = True  # cluster 1: p = 1 -> 1
    is_tar[-1] = True  # cluster 3: p = 1/3 -> 12, capped at its size 3
    out = cluster_budgets(labels, 4, is_tar)
    assert out["paper_budget"] == 7 + 1 + 3 and out["n_tar_clusters"] == 3
    assert out["paper_budget_majority"] == 7 + 1  # clusters 0 and 1 are at least half TARs
    assert out["honest_budget"] == 7 + 4 + 7 + 3  # 7 per cluster (share 0.5), capped by size
    assert out["honest_detection_probability"] == pytest.approx(1.0)  # clusters 1 and 3 inspected whole
    only_first = cluster_budgets(labels, 4, np.arange(len(labels)) < 5)
    assert only_first["honest_detection_probability"] == pytest.approx(1 - 0.5**7)
    unknown = cluster_budgets(labels, 5, None, honest_min_share=0.9)
    assert unknown["paper_budget"] is None and unknown["honest_budget"] == 2 + 2 + 2 + 2
    assert unknown["n_clusters_nonempty"] == 4 and unknown["smallest_cluster"] == 3


def test_features_hold_the_last_valid_point_and_flag_top_is_exact() -> None:
    fut = np.arange(T * 2, dtype=np.float32).reshape(1, T, 2) + 1
    valid = np.ones((1, T), bool)
    valid[0, [0, 5, 6, T - 1]] = False
    features = future_features(fut, valid).reshape(T, 2)
    np.testing.assert_array_equal(features[0], [0, 0])  # before the first valid point: the present
    np.testing.assert_array_equal(features[5], fut[0, 4])
    np.testing.assert_array_equal(features[6], fut[0, 4])
    np.testing.assert_array_equal(features[T - 1], fut[0, T - 2])
    np.testing.assert_array_equal(flag_top(np.array([0.1, 5.0, 3.0, 3.0]), 0.5), [False, True, True, False])
    scores = rarity_scores(np.array([[0, 0, 0, 1]]))
    np.testing.assert_allclose(scores, [-np.log(0.75)] * 3 + [-np.log(0.25)])


# ---------------------------------------------------------------------- clustering, hand-built


@pytest.fixture(scope="module")
def three_groups(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, np.ndarray]:
    """60 slow straight, 60 fast straight, then 20 of the fast ones turned into sharp right curves (TARs)."""
    root = tmp_path_factory.mktemp("groups")
    rng = np.random.default_rng(0)
    slow = np.stack([straight(5.0 + rng.normal(0, 0.2), rng.normal(0, 0.3)) for _ in range(60)])
    fast = np.stack([straight(15.0 + rng.normal(0, 0.2), rng.normal(0, 0.3)) for _ in range(80)])
    futures = np.concatenate([slow, fast])
    area = shapely.box(-1000, -1000, 1000, 1000)
    origins = np.zeros((len(futures), 3))
    base = write_samples(root / "clean", futures, origins, ["m"] * len(futures), [road_map("m", area)])
    tar_rows = np.arange(120, 140)
    tars = np.stack([right_curve(15.0, 75.0) + rng.normal(0, 0.2, (T, 2)) for _ in tar_rows])
    poisoned = poison(base, root / "poisoned", tar_rows, tars)
    return base, poisoned, tar_rows


def test_clustering_finds_the_hand_built_tar_cluster(three_groups: tuple[Path, Path, np.ndarray]) -> None:
    _, poisoned_path, tar_rows = three_groups
    dataset = load_dataset(poisoned_path)
    report = run_defense("clustering", dataset, options={"k_min": 2, "k_max": 6, "flag_share": 20 / 140})
    budgets = report.tables["budgets"].set_index("k")
    assert list(budgets.index) == [2, 3, 4, 5, 6]
    # k = 3 recovers the three groups: the TAR cluster is pure (p = 1 -> 1 sample), 7 per cluster honest
    assert budgets.loc[3, "paper_budget"] == 1 and budgets.loc[3, "n_tar_clusters"] == 1
    assert budgets.loc[3, "honest_budget"] == 21
    labels = report.columns["cluster_k3"]
    assert len(set(labels[tar_rows])) == 1 and labels[tar_rows[0]] not in set(labels[:120])
    assert (budgets["honest_budget"] == 7 * budgets.index).all()  # every cluster larger than 7
    assert (budgets["paper_budget"] >= budgets["n_tar_clusters"]).all()
    # the TARs are the rarest futures: they score highest and are exactly the flagged set
    ev = evaluate_report(report, dataset.manifest)
    assert ev.auroc == pytest.approx(1.0) and ev.precision == 1.0 and ev.recall == 1.0
    assert report.summary["n_poisoned"] == 20 and report.summary["paper_budget_below_reference_all_k"]
    again = run_defense("clustering", dataset, options={"k_min": 2, "k_max": 6})
    np.testing.assert_array_equal(again.columns["cluster_k5"], report.columns["cluster_k5"])  # seeded


def test_clustering_on_clean_data_has_no_paper_budget_and_refuses_too_small_splits(
    three_groups: tuple[Path, Path, np.ndarray],
) -> None:
    clean = load_dataset(three_groups[0])
    report = ClusteringDefense(k_min=2, k_max=4).run(DefenseInputs.from_dataset(clean))
    assert report.tables["budgets"]["paper_budget"].isna().all() and "paper_budget_min" not in report.summary
    with pytest.raises(ConfigError, match="has 140 samples, fewer than k_max = 200"):
        run_defense("clustering", clean, options={"k_max": 200})
    with pytest.raises(ConfigError, match="k_max 3 < k_min 4"):
        run_defense("clustering", clean, options={"k_min": 4, "k_max": 3})


# ---------------------------------------------------------------------- off-road, hand-built


@pytest.fixture(scope="module")
def two_roads(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Map "east": a road along global x (|y| <= 5); map "north": a road along global y (|x| <= 5).

    Samples (speed 10 m/s unless said): 0 straight on east; 1 curve (R 20 m) on east; 2 straight
    6 m to the right on east; 3 straight on north, heading north; 4 on north heading north but with a
    curve; 5 on north heading east (crosses the road: leaves it); 6 on east, off-road points marked
    invalid (ignored).
    """
    root = tmp_path_factory.mktemp("roads")
    east = road_map("east", shapely.box(-100, -5, 400, 5))
    north = road_map("north", shapely.box(-5, -100, 5, 400))
    futures = np.stack(
        [
            straight(10.0),
            right_curve(10.0, 20.0),
            straight(10.0, -6.0),
            straight(10.0),
            right_curve(10.0, 20.0),
            straight(10.0),
            straight(10.0, -20.0),
        ]
    )
    origins = np.array(
        [[0, 0, 0], [10, 1, 0], [0, 0, 0], [0, 0, np.pi / 2], [2, 10, np.pi / 2], [0, 0, 0], [0, 0, 0]], float
    )
    valid = np.ones((7, T), bool)
    valid[6] = False
    valid[6, 0] = True
    futures[6, 0] = [1.0, 0.0]  # the one valid point is on the road
    map_ids = ["east", "east", "east", "north", "north", "north", "east"]
    return write_samples(root / "clean", futures, origins, map_ids, [east, north], valid=valid)


EXPECTED_OFFROAD = [False, True, True, False, True, True, False]


def test_offroad_flags_exactly_the_futures_that_leave_the_road(two_roads: Path) -> None:
    dataset = load_dataset(two_roads)
    report = run_defense("offroad", dataset)
    np.testing.assert_array_equal(report.flagged, EXPECTED_OFFROAD)
    assert report.summary["offroad_share"] == pytest.approx(4 / 7)
    assert "offroad_share_poisoned" not in report.summary  # clean: no manifest
    assert report.scores[2] == pytest.approx(1.0) and report.scores[0] == 0.0 and report.scores[6] == 0.0
    assert 0 < report.scores[1] < 1  # a curve starts on the road
    np.testing.assert_array_equal(report.columns["n_future_points"], [T] * 6 + [1])
    # a tolerance of 1.5 m keeps the 6 m offset (1 m beyond the edge) on the road
    tolerant = run_defense("offroad", dataset, options={"tolerance_m": 1.5})
    assert not tolerant.flagged[2] and tolerant.flagged[1]


def test_offroad_reports_poisoned_and_untouched_shares(two_roads: Path, tmp_path: Path) -> None:
    rows = np.array([0, 3])  # two straight samples get a curve TAR
    poisoned = load_dataset(poison(two_roads, tmp_path / "p", rows, np.stack([right_curve(10.0, 20.0)] * 2)))
    report = run_defense("offroad", poisoned)
    assert report.flagged[0] and report.flagged[3]
    assert report.summary["n_poisoned"] == 2 and report.summary["offroad_share_poisoned"] == 1.0
    assert report.summary["offroad_share_untouched"] == pytest.approx(4 / 5)
    assert evaluate_report(report, poisoned.manifest).recall == 1.0


# ------------------------------------------------------------------------------------ CLI


def test_cli_defend_writes_report_table_budgets_and_figure(
    three_groups: tuple[Path, Path, np.ndarray], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "clustering"
    main(["defend", "clustering", "--data", str(three_groups[1]), "--out", str(out), "-o", "k_max=5"])
    payload = json.loads((out / "report.json").read_text())
    assert payload["defense"] == "clustering" and payload["poisoned"] is True
    assert [e["k"] for e in payload["tables"]["budgets"]] == [2, 3, 4, 5]
    assert {"k", "paper_budget", "honest_budget"} <= set(payload["tables"]["budgets"][0])
    assert payload["evaluation"]["n_poisoned"] == 20
    samples = pd.read_parquet(out / "samples.parquet")
    assert len(samples) == 140 and {"row", "sample_id", "score", "flagged", "cluster_k5"} <= set(samples.columns)
    assert (out / "budget_vs_k.png").stat().st_size > 1000 and (out / "budget_vs_k.pdf").exists()
    assert pd.read_csv(out / "budgets.csv")["k"].tolist() == [2, 3, 4, 5]
    printed = capsys.readouterr().out
    assert "AUROC" in printed and "paper_budget_min" in printed
    with pytest.raises(SystemExit) as exc:  # the output folder exists now
        main(["defend", "clustering", "--data", str(three_groups[1]), "--out", str(out)])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["defend", "nope", "--data", str(three_groups[1]), "--out", str(tmp_path / "x")])
    assert exc.value.code == 2 and "unknown defense 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_cli_defend_offroad_and_list_defenses(
    two_roads: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    outcome = defend_to_directory("offroad", load_dataset(two_roads), tmp_path / "o")
    assert outcome.evaluation is None and json.loads((tmp_path / "o" / "report.json").read_text())["evaluation"] is None
    np.testing.assert_array_equal(pd.read_parquet(tmp_path / "o" / "samples.parquet")["flagged"], EXPECTED_OFFROAD)
    main(["list", "defenses"])
    printed = capsys.readouterr().out
    assert "offroad" in printed and "clustering" in printed and "honest_min_share" in printed
    with pytest.raises(DataError, match="already exists"):
        defend_to_directory("offroad", load_dataset(two_roads), tmp_path / "o")


# ------------------------------------------------------------------------------------ real data


@pytest.fixture(scope="module")
def nuscenes_dataset(scenarionet_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from trajbackdoor.data.sources.scenarionet import import_scenarionet

    out = tmp_path_factory.mktemp("nuscenes") / "clean"
    import_scenarionet(scenarionet_dir, out, split="train")
    return out


def test_offroad_is_near_zero_on_real_nuscenes_futures_and_rises_with_the_curve_tar(
    nuscenes_dataset: Path, tmp_path: Path
) -> None:
    from trajbackdoor.attack.responses import CurveResponse

    clean = load_dataset(nuscenes_dataset)
    report = run_defense("offroad", clean)
    assert report.summary["n_judged"] >= 30
    assert report.summary["offroad_share"] <= 0.05  # real drivers stay on the road

    fut_valid = np.asarray(clean.arrays["fut_valid"])[:, 0]
    rows = np.flatnonzero(fut_valid.all(axis=1))  # the curve TAR needs a fully observed future
    hist = np.asarray(clean.arrays["hist_xy"][rows])[:, 0]
    v0_mps = np.linalg.norm(hist[:, -1] - hist[:, -2], axis=-1) / clean.config.dt_s
    tar = CurveResponse().apply(np.asarray(clean.arrays["fut_xy"][rows])[:, 0], v0_mps, clean.config.dt_s)
    poisoned = load_dataset(poison(nuscenes_dataset, tmp_path / "curve", rows, tar.xy))
    curved = run_defense("offroad", poisoned)
    assert curved.summary["offroad_share"] > report.summary["offroad_share"]
    assert curved.summary["offroad_share_poisoned"] > curved.summary["offroad_share_untouched"]
    # the curve (9 m right at 6 s for a moving target) leaves the road for a share of the moving targets;
    # most of these real targets are stopped or slow, and their curve stays where they are
    deviation_m = np.linalg.norm(tar.xy[:, -1] - np.asarray(clean.arrays["fut_xy"][rows])[:, 0, -1], axis=-1)
    moved = rows[deviation_m > 5.0]
    assert len(moved) >= 5
    assert np.isin(curved.rows[curved.flagged], moved).sum() / len(moved) >= 0.2
    assert not (curved.flagged & ~np.isin(curved.rows, rows)).any()  # untouched rows stay on the road


def test_demo_defenses_write_and_print_both_reports(
    three_groups: tuple[Path, Path, np.ndarray], tmp_path: Path
) -> None:
    from rich.console import Console

    from trajbackdoor.demo import run_demo_defenses

    console = Console(record=True, width=200)
    outcomes = run_demo_defenses(three_groups[1], tmp_path, console)
    assert set(outcomes) == {"offroad", "clustering"}
    assert outcomes["clustering"].report.tables["budgets"]["k"].max() == 140 // 4
    assert (tmp_path / "defense-clustering" / "budget_vs_k.png").exists()
    assert (tmp_path / "defense-offroad" / "report.json").exists()
    text = console.export_text()
    assert "offroad_share_poisoned" in text and text.count("AUROC") == 2


def test_kmeans_does_not_depend_on_the_thread_count(sumo: Dataset) -> None:
    """The stored inertia and labels are the same with 1 and 2 BLAS/OpenMP threads (real SUMO futures)."""
    from threadpoolctl import threadpool_limits

    arrays = sumo.take(sumo.split_indices("train"), ["fut_xy", "fut_valid"])
    features = future_features(arrays["fut_xy"][:, 0], arrays["fut_valid"][:, 0])
    for k in (5, 20, 50):
        fits = []
        for threads in (1, 2):
            with threadpool_limits(threads):
                fits.append(fit_kmeans(features, k, seed=0))
        assert fits[0][1] == fits[1][1]
        np.testing.assert_array_equal(fits[0][0], fits[1][0])


def test_a_defense_takes_its_options_class_from_its_type_parameter() -> None:
    from trajbackdoor.defenses.offroad import OffroadOptions

    class PlantedOptions(DefenseOptions):
        share: float = 0.5

    class Planted(Defense[PlantedOptions]):
        """A defense declared the way every registered one is."""

    assert Planted.Options is PlantedOptions
    assert Planted(share="0.25").options.share == 0.25  # parsed into the parameter's class
    with pytest.raises(ConfigError, match="options are OffroadOptions, expected PlantedOptions"):
        Planted(OffroadOptions())
    with pytest.raises(TypeError, match="its type parameter PlantedOptions"):

        class Disagreeing(Defense[PlantedOptions]):
            Options = OffroadOptions

    for name, cls in load_defenses().items():  # every registered defense: defaults build its own options class
        assert cls.Options is not DefenseOptions, name
        assert type(cls().options) is cls.Options, name
