"""Benchmark of the inspection workbench: page load and scene switch for 20,000 samples in headless Chromium.

Usage: ``python bench/workbench.py [DATASET] [--samples 20000] [--turns 3] [--screenshots DIR]``.

Without a dataset, the SUMO ``demo`` preset (~20k train samples) is simulated once into
``$TRAJBACKDOOR_BENCH_DIR`` (default ``/tmp/trajbackdoor-bench``) and reused; it is poisoned (composite
trigger, curve TAR, 5 %), the off-road defense scores its train split, and ``--samples`` of its samples
(the first rows; tiled with suffixed ids when the split has fewer) become the page. Prints the time to
build the payload and write the page, the page's size, then in headless Chromium (the DevTools pipe):

- load: from navigation to the first scene drawn (``performance.now()`` in the page, the time origin
  being the navigation's start), per turn;
- switch: from the key's handler (``TBW.next`` / ``TBW.go``) to the next frame after the new scene's
  SVG is in the page (two ``requestAnimationFrame``), for 200 successive scenes (mostly from loaded
  chunks, a chunk crossed every 100) and 100 random jumps (mostly a chunk not yet loaded), median,
  95th percentile and max.

Goal: load < 2 s, switch < 100 ms. ``--screenshots DIR`` also trains a small model on the poisoned
tiny SUMO data and writes ``workbench-defense.png`` (clustering) and ``workbench-evaluation.png``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from common import simulated_dataset
from trajbackdoor.attack.poison import make_triggered, poison_dataset
from trajbackdoor.data.dataset import Dataset, load_dataset
from trajbackdoor.defenses.runner import defend_to_directory
from trajbackdoor.workbench.browser import Browser
from trajbackdoor.workbench.page import page_order, write_page
from trajbackdoor.workbench.payload import WorkbenchPayload
from trajbackdoor.workbench.sources import defense_payload, load_source

SWITCH = """(function (go) {
  var t0 = performance.now();
  return go().then(function () {
    return new Promise(function (resolve) {
      requestAnimationFrame(function () { requestAnimationFrame(function () { resolve(performance.now() - t0); }); });
    });
  });
})(function () { return %s; })"""


def sized(payload: WorkbenchPayload, n: int) -> WorkbenchPayload:
    """``n`` items of ``payload``: its first ones, or all of them tiled (ids suffixed ``#copy``)."""
    if len(payload) >= n:
        return payload.select(np.arange(n))
    tiled = payload.select(np.arange(n) % len(payload))
    copy = np.arange(n) // len(payload)
    tiled.sample_ids = np.array([f"{sid}#{c}" if c else sid for sid, c in zip(tiled.sample_ids, copy, strict=True)])
    return tiled


def stats(values: list[float]) -> str:
    a = np.asarray(values)
    return f"median {np.median(a):6.1f} ms  p95 {np.percentile(a, 95):6.1f} ms  max {a.max():6.1f} ms  (n = {len(a)})"


def bench_page(page: Path, turns: int) -> None:
    with Browser(width_px=1280, height_px=800) as browser:
        for turn in range(turns):
            start = time.perf_counter()
            browser.open(page / "index.html")
            seen_s = time.perf_counter() - start
            ready_ms = browser.evaluate("TBW.timings.readyMs")
            print(
                f"  load, turn {turn + 1}: {ready_ms:7.1f} ms in the page ({1000 * seen_s:7.1f} ms seen by the driver)"
            )
        browser.evaluate("TBW.setFilter({'cluster-k': ''}).then(function () { return TBW.go(0); })")
        n = browser.evaluate("TBW.state().n")
        rng = np.random.default_rng(0)
        for label, calls in (
            ("successive", ["TBW.next()"] * 200),
            ("random jump", [f"TBW.go({int(i)})" for i in rng.integers(0, n, 100)]),
        ):
            frames, drawn = [], []
            for call in calls:
                frames.append(browser.evaluate(SWITCH % call))
                drawn.append(browser.evaluate("TBW.timings.lastSwitchMs"))
            print(f"  switch, {label}, to the SVG in the page: {stats(drawn)}")
            print(f"  switch, {label}, to the 2nd frame after:  {stats(frames)}")
        browser.evaluate("localStorage.clear()")


def du_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 1e6


def poisoned_copy(data: Path, out: Path, ratio: float = 0.05) -> Dataset:
    if not out.exists():
        poison_dataset(load_dataset(data), "composite", "curve", ratio, 0, out, split="train")
    return load_dataset(out)


def run_bench(data: Path, samples: int, turns: int, work: Path) -> None:
    poisoned = poisoned_copy(data, work / "poisoned")
    start = time.perf_counter()
    defend_to_directory("offroad", poisoned, work / "offroad")
    n_train = len(poisoned.split_indices("train"))
    print(f"dataset {data} ({n_train} train samples); offroad {time.perf_counter() - start:.1f} s")
    start = time.perf_counter()
    payload = sized(defense_payload(work / "offroad"), samples)
    payload_s = time.perf_counter() - start
    start = time.perf_counter()
    page = write_page(payload, work / "page")
    write_s = time.perf_counter() - start
    chunks = len(list((page / "data").glob("chunk-*.js")))
    print(
        f"payload {payload_s:.1f} s, page {write_s:.1f} s: {len(payload)} samples, {du_mb(page):.0f} MB, "
        f"{chunks} chunks "
        f"(index {(page / 'data' / 'index.js').stat().st_size / 1e6:.2f} MB, a chunk "
        f"{(page / 'data' / 'chunk-00000.js').stat().st_size / 1e6:.2f} MB)"
    )
    print("headless Chromium (under load: 2 cores shared with other developers and a training grid):")
    bench_page(page, turns)


# ------------------------------------------------------------------------------ screenshots


def evaluation_folder(run: Path, dataset: Dataset, out: Path, n: int = 80) -> Path:
    """An evaluation folder in the backdoor protocol's format from ``run`` (and constant velocity as baseline)."""
    from trajbackdoor.evaluation.backdoor import evaluate_run

    from trajbackdoor.models.baselines import ConstantVelocity
    from trajbackdoor.training.inference import load_run, predict

    evaluate_run(run, dataset, "test", out, save_predictions=True)
    model, config = load_run(run, dataset, "best")
    metrics = json.loads((out / "metrics.json").read_text())
    with np.load(out / "predictions.npz") as clean:
        index = clean["index"][:n]
    triggered = make_triggered(dataset, index, "composite", "curve", 0)
    arrays = dict(triggered.arrays)
    tar = arrays["fut_xy"][:, 0].copy()
    arrays["fut_xy"] = arrays["fut_xy"].copy()
    arrays["fut_xy"][:, 0] = triggered.original_fut_xy
    ids = dataset.meta["sample_id"].to_numpy(dtype=str)
    names = ["hist_xy", "hist_valid", "fut_xy", "fut_valid", "agent_type", "lane_xy", "lane_valid"]
    np.savez(
        out / "predictions_triggered.npz", sample_id=ids[triggered.indices], index=triggered.indices,
        **predict(model, arrays, config=config), **{k: arrays[k] for k in names}, tar_xy=tar,
        trigger_slot=triggered.manifest["trigger_slot"].to_numpy(dtype=np.int64),
    )  # fmt: skip
    baseline = ConstantVelocity()
    for suffix, source in (("", dataset), ("_triggered", arrays)):
        rows = index if suffix == "" else None
        kept = index if suffix == "" else triggered.indices
        np.savez(
            out / f"baseline_predictions{suffix}.npz",
            sample_id=ids[kept],
            index=kept,
            **predict(baseline, source, rows),
        )
    metrics["baseline_run"] = "constant-velocity"
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return out


def screenshots(out_dir: Path, work: Path) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from attack_data import tiny_sumo
    from trajbackdoor.training.config import TrainConfig
    from trajbackdoor.training.trainer import train

    poisoned = poisoned_copy(tiny_sumo(), work / "tiny-poisoned", ratio=0.3)
    defend_to_directory("clustering", poisoned, work / "clustering", options={"k_max": 12})
    run = train(
        TrainConfig.model_validate(
            {"data": poisoned.path, "out": work / "run-curve-30pct", "modes": 3, "epochs": 6, "batch_size": 64,
             "progress": False}
        )
    )  # fmt: skip
    evaluation = evaluation_folder(run, poisoned, work / "evaluation")
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, source in (("defense", work / "clustering"), ("evaluation", evaluation)):
        page = write_page(load_source(source), work / f"page-{name}")
        with Browser(width_px=1200, height_px=720) as browser:
            browser.open(page / "index.html")
            if name == "defense":  # the most suspicious poisoned sample, revealed
                table = pd.read_parquet(source / "samples.parquet")
                ids = table["sample_id"].to_numpy(dtype=str)[page_order(table["score"].to_numpy())]
                at = int(np.flatnonzero(np.isin(ids, poisoned.manifest["sample_id"].astype(str)))[0])
                browser.evaluate(
                    f"TBW.setFilter({{'cluster-k': ''}}).then(function () {{ return TBW.go({at}); }})"
                    ".then(function () { return TBW.setReveal(true); })"
                )
            shot = browser.screenshot(out_dir / f"workbench-{name}.png")
            browser.evaluate("localStorage.clear()")
        print(f"wrote {shot} ({shot.stat().st_size / 1e3:.0f} KB)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", nargs="?", help="a dataset directory (default: the SUMO demo preset)")
    parser.add_argument("--samples", type=int, default=20000)
    parser.add_argument("--turns", type=int, default=3)
    parser.add_argument("--screenshots", type=Path, help="also write the README's screenshots into this folder")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="trajbackdoor-bench-workbench-"))
    try:
        run_bench(simulated_dataset("demo", args.dataset), args.samples, args.turns, work)
        if args.screenshots:
            screenshots(args.screenshots, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
