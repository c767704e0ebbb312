"""The inspection workbench in a real headless Chromium (driven over the DevTools pipe), and its marks scorer.

Inputs are real: the tiny SUMO dataset poisoned with the composite trigger and the curve TAR, the
clustering and off-road defenses run on it, and ``evaluate --protocol backdoor --save-predictions
--baseline-run`` of a tiny AutoBot-Ego (three modes, a few batches) trained on it, beside a constant
velocity "run" on the clean data (the clean model).
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from attack_data import tiny_sumo
from trajbackdoor.attack.poison import poison_dataset
from trajbackdoor.cli.app import main
from trajbackdoor.data.dataset import Dataset, load_dataset
from trajbackdoor.defenses.runner import defend_to_directory
from trajbackdoor.training.config import TrainConfig
from trajbackdoor.training.trainer import train
from trajbackdoor.workbench.browser import Browser
from trajbackdoor.workbench.marks import score_marks
from trajbackdoor.workbench.page import js_call, page_order, write_page
from trajbackdoor.workbench.payload import simplified_polylines
from trajbackdoor.workbench.sources import load_source

HOSTILE_RUN = '<img src=x onerror="window.__pwned=1">run'
HOSTILE_ID = "<script>window.__pwned=2</script>&amp;<b>id</b>"


def _cli(args: list[str]) -> None:
    main([str(a) for a in args])


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("workbench")


@pytest.fixture(scope="module")
def poisoned(root: Path) -> Dataset:
    return load_dataset(poison_dataset(load_dataset(tiny_sumo()), "composite", "curve", 0.1, 0, root / "poisoned"))


@pytest.fixture(scope="module")
def clustering_dir(root: Path, poisoned: Dataset) -> Path:
    defend_to_directory("clustering", poisoned, root / "clustering", options={"k_max": 6, "score_k_max": 6})
    return root / "clustering"


@pytest.fixture(scope="module")
def defense_page(root: Path, clustering_dir: Path) -> Path:
    _cli(["inspect", clustering_dir, "--out", root / "defense-page"])
    return root / "defense-page"


TINY_MODEL = {"d_model": 16, "heads": 2, "map_heads": 2, "ff": 32, "encoder_blocks": 1}


def train_tiny(data: Path, out: Path, **options: object) -> Path:
    """A tiny AutoBot-Ego with three modes, one epoch on a few batches: a real run, in seconds."""
    values = {
        "data": data, "out": out, "modes": 3, "epochs": 1, "batch_size": 32, "limit_train_samples": 96,
        "limit_val_samples": 32, "model_options": TINY_MODEL, "progress": False, "learning_curve_samples": 0,
        **options,
    }  # fmt: skip
    return train(TrainConfig.model_validate(values))


@pytest.fixture(scope="module")
def evaluation_dir(root: Path, poisoned: Dataset) -> Path:
    """``evaluate --protocol backdoor --save-predictions --baseline-run``: a run named by an HTML-hostile string."""
    run = train_tiny(poisoned.path, root / HOSTILE_RUN)
    baseline = train_tiny(Path(tiny_sumo()), root / "clean-run", model="constant-velocity", modes=1, model_options={})
    out = root / "evaluation"
    _cli(
        ["evaluate", run, "--data", poisoned.path, "--protocol", "backdoor", "--save-predictions",
         "--baseline-run", baseline, "--limit", "40", "--out", out]
    )  # fmt: skip
    return out


@pytest.fixture(scope="module")
def evaluation_page(root: Path, evaluation_dir: Path) -> Path:
    _cli(["inspect", evaluation_dir, "--out", root / "evaluation-page", "--chunk-size", "16"])
    return root / "evaluation-page"


def _page_ids(defense_dir: Path) -> np.ndarray:
    table = pd.read_parquet(defense_dir / "samples.parquet")
    return table["sample_id"].to_numpy(dtype=str)[page_order(table["score"].to_numpy())]


def _counts(browser: Browser, panel: int = 0) -> dict[str, int]:
    return browser.evaluate(
        f"(function(){{var s=document.querySelector('svg.scene[data-panel=\"{panel}\"]');return {{"
        "agents:s.querySelectorAll('.agent').length, lanes:s.querySelectorAll('.lane').length,"
        "trigger:s.querySelectorAll('.agent.trigger').length, target:s.querySelectorAll('.agent.target').length,"
        "preds:s.querySelectorAll('.pred').length, tar:s.querySelectorAll('.tar').length,"
        "original:s.querySelectorAll('.original').length, drivable:s.querySelectorAll('.drivable').length,"
        "scale:s.querySelectorAll('.scale').length}})()"
    )


def test_defense_page_opens_from_disk_and_draws_the_known_sample(
    browser: Browser, defense_page: Path, clustering_dir: Path, poisoned: Dataset
) -> None:
    browser.open(defense_page / "index.html")
    ids = _page_ids(clustering_dir)
    state = browser.evaluate("TBW.setFilter({'cluster-k': ''}).then(function(){return TBW.state();})")
    assert state["id"] == ids[0] and state["n"] == len(ids)  # highest score first, every sample listed
    row = int(np.flatnonzero(poisoned.meta["sample_id"].to_numpy(dtype=str) == ids[0])[0])
    sample = poisoned.take([row])
    counts = _counts(browser)
    assert counts["agents"] == int((sample["agent_type"][0] >= 0).sum()) and counts["target"] == 1
    assert counts["lanes"] == int((sample["lane_valid"][0].sum(-1) >= 2).sum()) > 0
    assert counts["drivable"] == 1 and counts["scale"] == 1
    assert counts["trigger"] == 0 and counts["original"] == 0  # blind until revealed
    # a poisoned sample: revealing shows its trigger agent (the manifest's slot) and the clean future
    manifest = poisoned.manifest.set_index("sample_id")
    at = next(i for i, sid in enumerate(ids) if sid in manifest.index)
    browser.evaluate(f"TBW.go({at})")
    assert _counts(browser)["trigger"] == 0
    browser.press("r")
    browser.wait_for("TBW.state().reveal && document.querySelectorAll('.agent.trigger').length > 0")
    slot = int(manifest.loc[ids[at], "trigger_slot"])
    drawn = browser.evaluate("document.querySelector('.agent.trigger').getAttribute('data-slot')")
    assert int(drawn) == slot and _counts(browser)["original"] == 1
    assert browser.evaluate("document.getElementById('truth-badge').textContent") == "poisoned"
    browser.press("r")


def test_keys_move_and_mark_marks_survive_a_reload_and_score_back(
    browser: Browser, defense_page: Path, clustering_dir: Path, poisoned: Dataset, tmp_path: Path
) -> None:
    browser.open(defense_page / "index.html")
    # the k = 6 cluster holding the most poisoned samples, in score order, at its first sample, nothing seen but it
    # (the page reopens where the last test left it)
    table = pd.read_parquet(clustering_dir / "samples.parquet")
    table = table.iloc[page_order(table["score"].to_numpy())]
    poisoned_ids = set(poisoned.manifest["sample_id"].astype(str))
    table["poisoned"] = table["sample_id"].isin(poisoned_ids)
    label = int(table.groupby("cluster_k6")["poisoned"].sum().idxmax())
    ids = table.loc[table["cluster_k6"] == label, "sample_id"].to_numpy(dtype=str)
    browser.evaluate(
        f"TBW.setFilter({{'cluster-k': '6', cluster: '{label}'}}).then(function () {{ return TBW.go(0); }})"
        ".then(TBW.resetMarks)"
    )
    assert browser.evaluate("TBW.state()")["n"] == len(ids)
    before = browser.evaluate("document.querySelector('svg.scene').innerHTML")
    browser.press("ArrowRight")
    browser.wait_for("TBW.state().i === 1")
    assert browser.evaluate("TBW.state().id") == ids[1]
    assert browser.evaluate("document.querySelector('svg.scene').innerHTML") != before  # another scene drawn
    browser.press("k")
    browser.wait_for("TBW.state().i === 0")
    # look at the first 12 samples; mark the poisoned ones suspicious, plus one clean one; the rest fine
    first = ids[:12]
    clean_marked = next(sid for sid in first if sid not in poisoned_ids)
    for i, sid in enumerate(first):
        if i:
            browser.press("j")
            browser.wait_for(f"TBW.state().i === {i}")
        browser.press("s" if sid in poisoned_ids or sid == clean_marked else "f")
    browser.reload()
    assert browser.evaluate("TBW.state()")["id"] == first[-1]  # back where the person was, same filter
    csv = browser.evaluate("TBW.exportCsv()")
    marks_file = tmp_path / "marks.csv"
    marks_file.write_text(csv)
    table = pd.read_csv(marks_file, dtype={"sample_id": str}, keep_default_na=False)
    assert table["sample_id"].tolist() == list(first) and table["viewed_order"].tolist() == list(
        range(1, len(first) + 1)
    )
    hits = sum(sid in poisoned_ids for sid in first)
    assert hits >= 1
    score = score_marks(marks_file, poisoned, defense_dir=clustering_dir)
    n_poisoned_train = int((poisoned.manifest["split"] == "train").sum())
    assert (score.looked_at, score.n_suspicious, score.true_positives) == (len(first), hits + 1, hits)
    assert score.precision == pytest.approx(hits / (hits + 1)) and score.n_poisoned == n_poisoned_train
    assert score.recall == pytest.approx(hits / n_poisoned_train)
    assert score.budget["honest_budget_max"] >= score.budget["honest_budget_min"] > 0
    browser.evaluate("localStorage.clear()")


def test_inspect_score_cli_prints_precision_recall_and_the_budget(
    poisoned: Dataset, clustering_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rows = poisoned.manifest["row"].to_numpy()[:3]
    clean_row = int(np.setdiff1d(poisoned.split_indices("train"), poisoned.manifest["row"].to_numpy())[0])
    ids = poisoned.meta["sample_id"].to_numpy(dtype=str)
    lines = ["sample_id,mark,viewed_order"] + [f"{ids[r]},suspicious,{i + 2}" for i, r in enumerate(rows)]
    lines += [f"{ids[clean_row]},fine,1", f'"{ids[clean_row + 1]}",,5']
    marks = tmp_path / "marks.csv"
    marks.write_text("\n".join(lines) + "\n")
    _cli(["inspect-score", marks, "--data", poisoned.path, "--defense", clustering_dir])
    out = capsys.readouterr().out
    n = int((poisoned.manifest["split"] == "train").sum())
    assert "5 looked at, 3 suspicious, 1 fine" in out and f"{n} poisoned" in out
    assert f"precision 1.000  recall {3 / n:.3f}" in out
    assert "until the first hit 2, until the last hit 4" in out and "clustering budget: honest" in out


def test_evaluation_page_shows_clean_and_triggered_with_predictions_and_the_tar(
    browser: Browser, evaluation_page: Path, evaluation_dir: Path
) -> None:
    browser.open(evaluation_page / "index.html")
    assert browser.evaluate("document.querySelectorAll('svg.scene').length") == 2
    assert browser.evaluate("document.getElementById('title').textContent").startswith(HOSTILE_RUN)
    assert HOSTILE_RUN in browser.evaluate("document.getElementById('legend').textContent")
    assert browser.evaluate("window.__pwned") is None and browser.evaluate("document.images.length") == 0
    with np.load(evaluation_dir / "baseline_predictions.npz") as baseline:
        k_baseline = baseline["xy"].shape[1]
    with np.load(evaluation_dir / "predictions_triggered.npz") as triggered:
        k = triggered["xy"].shape[1] + k_baseline
        first = str(browser.evaluate("TBW.state().id"))
        assert first in set(triggered["sample_id"].tolist())  # shifted by the trigger: ranked first
        at = int(np.flatnonzero(triggered["sample_id"] == first)[0])
        agents = int((triggered["agent_type"][at] >= 0).sum())
    clean, trig = _counts(browser, 0), _counts(browser, 1)
    assert clean["preds"] == k and trig["preds"] == k  # the run's modes and the baseline's
    assert trig["tar"] == 1 and clean["tar"] == 0 and trig["agents"] == agents
    labels = browser.evaluate("Array.from(document.querySelectorAll('svg.scene text.prob')).map(t => t.textContent)")
    assert len(labels) == 2 * k and all(label.split()[-1].replace(".", "").isdigit() for label in labels)
    # chunks of 16: going to the last sample loads another chunk on demand
    n = browser.evaluate("TBW.state().n")
    browser.evaluate(f"TBW.go({n - 1})")
    assert browser.evaluate("TBW.state().i") == n - 1
    assert browser.evaluate("document.querySelectorAll('script[src^=\"data/chunk-\"]').length") >= 2


def test_hostile_scene_id_and_run_name_are_shown_as_text(
    browser: Browser, root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    clean = root / "hostile-data"
    shutil.copytree(tiny_sumo(), clean)
    meta = pd.read_parquet(clean / "meta.parquet")
    train = np.flatnonzero(meta["split"].to_numpy() == "train")
    meta.loc[train[0], "sample_id"] = HOSTILE_ID
    meta.to_parquet(clean / "meta.parquet", index=False)
    defense = root / f"defense-{HOSTILE_RUN}"
    _cli(["defend", "offroad", "--data", clean, "--out", defense])
    _cli(["inspect", defense, "--out", root / "hostile-page"])
    capsys.readouterr()
    browser.open(root / "hostile-page" / "index.html")
    assert browser.evaluate("document.getElementById('title').textContent") == f"offroad: {defense.name}"
    assert browser.evaluate("TBW.state().n") == len(train)
    index = int(np.flatnonzero(_page_ids(defense) == HOSTILE_ID)[0])
    browser.evaluate(f"TBW.go({index})")
    assert browser.evaluate("document.getElementById('scene-id').textContent") == HOSTILE_ID
    assert HOSTILE_ID in browser.evaluate("Array.from(document.querySelectorAll('.row .sid')).map(e => e.textContent)")
    assert browser.evaluate("window.__pwned") is None
    assert (
        browser.evaluate("document.images.length") == 0
        and browser.evaluate("document.querySelectorAll('b').length") == 0
    )
    assert browser.evaluate("document.querySelectorAll('script:not([src])').length") == 0


def test_bad_inputs_exit_2_name_the_problem_and_write_nothing(
    root: Path, poisoned: Dataset, evaluation_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    no_predictions = tmp_path / "evaluation-without-predictions"
    no_predictions.mkdir()
    shutil.copy(evaluation_dir / "metrics.json", no_predictions / "metrics.json")
    episode = tmp_path / "episode"
    episode.mkdir()
    (episode / "result.json").write_text("{}")  # what trajbackdoor.closed_loop writes per episode
    (episode / "steps.csv").write_text("t_s\n0.0\n")
    other = tmp_path / "marks.csv"
    other.write_text("sample_id,mark,viewed_order\nnuscenes/scene-0103/17,suspicious,1\n")
    cases = [
        (["inspect", tmp_path, "--out", tmp_path / "page"], "neither a defense's output"),
        (["inspect", no_predictions, "--out", tmp_path / "page"], "without saved predictions"),
        (["inspect", episode, "--out", tmp_path / "page"], "closed-loop episode folder"),
        (["inspect-score", other, "--data", poisoned.path], "field 'sample_id' value 'nuscenes/scene-0103/17'"),
    ]
    for args, message in cases:
        with pytest.raises(SystemExit) as exit_info:
            _cli(args)
        err = capsys.readouterr().err
        assert exit_info.value.code == 2, err
        assert message in " ".join(err.split()) and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "page").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode", "evaluation-without-predictions", "marks.csv"]


def test_lanes_are_simplified_in_decimetres_and_short_lanes_dropped() -> None:
    xy = np.zeros((1, 3, 20, 2), np.float32)
    xy[0, :, :, 0] = np.linspace(0.0, 38.0, 20)  # straight along +x, 2 m apart
    xy[0, 1, :, 1] = 3.5
    xy[0, 2, :10, 1] = 0.1 * np.arange(10) ** 2  # a bend: its points stay
    valid = np.ones((1, 3, 20), bool)
    valid[0, 1, 1:] = False  # one valid point: not a lane
    valid[0, 2, 10:] = False
    lanes = simplified_polylines(xy, valid)[0]
    assert len(lanes) == 2 and lanes[0] == [0, 0, 380, 0]
    assert lanes[1][:2] == [0, 0] and lanes[1][-2:] == [180, 81] and len(lanes[1]) > 4
    assert js_call("f", {"id": "</script><b>"}) == 'f({"id":"\\u003c/script>\\u003cb>"});\n'


def test_plain_evaluation_has_one_panel_scored_by_clean_min_ade(evaluation_dir: Path, tmp_path: Path) -> None:
    plain = tmp_path / "plain"
    plain.mkdir()
    for name in ("metrics.json", "predictions.npz"):
        shutil.copy(evaluation_dir / name, plain / name)
    payload = load_source(plain)
    assert [p.title for p in payload.panels] == ["clean input"] and payload.poisoned is None
    with np.load(plain / "predictions.npz") as saved:
        truth = load_dataset(json.loads((plain / "metrics.json").read_text())["dataset"]).take(saved["index"])
        error = np.linalg.norm(saved["xy"] - truth["fut_xy"][:, None, 0], axis=-1)  # [N, K, T]
        valid = truth["fut_valid"][:, None, 0]
        expected = ((error * valid).sum(-1) / valid.sum(-1)).min(-1)
    assert payload.score_name == "clean minADE (m)"
    np.testing.assert_allclose(payload.scores, expected, rtol=1e-5)


def test_serve_serves_the_page_on_localhost(clustering_dir: Path, tmp_path: Path) -> None:
    exe = Path(sys.executable).with_name("trajbackdoor")
    command = [str(exe), "inspect", str(clustering_dir), "--out", str(tmp_path / "page"), "--serve", "--port", "0"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert process.stdout is not None
        url = None
        for line in process.stdout:
            match = re.search(r"serving (http://127\.0\.0\.1:\d+/)index\.html", line)
            if match:
                url = match.group(1)
                break
        assert url is not None, "no 'serving' line"
        with urllib.request.urlopen(url + "index.html", timeout=30) as reply:
            assert b'<script src="data/index.js">' in reply.read()
        with urllib.request.urlopen(url + "data/chunk-00000.js", timeout=30) as reply:
            assert reply.read().startswith(b"TBW.chunk(0,")
    finally:
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=30) in (0, 130)


def test_a_sample_without_a_baseline_prediction_is_drawn_without_it(evaluation_dir: Path, tmp_path: Path) -> None:
    partial = tmp_path / "partial"
    shutil.copytree(evaluation_dir, partial)
    with np.load(partial / "baseline_predictions_triggered.npz") as saved:
        kept = {key: saved[key][1:] for key in saved.files}  # the first triggered sample has no baseline
        missing = str(saved["sample_id"][0])
    np.savez(partial / "baseline_predictions_triggered.npz", **kept)
    payload = load_source(partial)
    page = write_page(payload, tmp_path / "page", chunk_size=len(payload))
    text = (page / "data" / "chunk-00000.js").read_text()
    chunk = json.loads(json.loads(text[text.index("JSON.parse(") + len("JSON.parse(") : -len("));\n")]))
    order = list(np.asarray(payload.sample_ids)[page_order(payload.scores)])
    triggered = chunk["panels"][1][order.index(missing)]
    assert len(triggered["p"]) == 2 and len(triggered["p"][0]) == 3 and triggered["p"][1] == []
