"""Benchmark of the inspection workbench: page load and scene switch for 20,000 samples in headless Chromium.

Usage: ``python bench/workbench.py [DATASET] [--samples 20000] [--turns 3] [--screenshots DIR] [--no-bench]``.

Without a dataset, the SUMO ``demo`` preset (~20k train samples) is simulated once into
``$TRAJBACKDOOR_BENCH_DIR`` (default ``/tmp/trajbackdoor-bench``) and reused; it is poisoned (composite
trigger, curve TAR, 5 %), the off-road defense scores its train split, and ``--samples`` of its samples
(the first rows; tiled with suffixed ids when the split has fewer) become the page. Prints the time to
build the payload and write the page, the page's size, then in headless Chromium (the DevTools pipe):

- load: from navigation to the first scene drawn (``performance.now()`` in the page, the time origin
  being the navigation's start), per turn;
- switch: from the key's handler (``TBW.next`` / ``TBW.go``) to the new scene's SVG in the page
  (``TBW.timings.lastSwitchMs``), and to the second frame after it (two ``requestAnimationFrame``:
  the scene painted), for 200 successive scenes (mostly from loaded chunks, a chunk crossed every
  100) and 100 random jumps (mostly a chunk not yet loaded): median, 95th percentile and max.

``--replay GRID`` measures the closed-loop replay instead: ``--episodes`` episodes of a grid folder
(``trajbackdoor closed-loop --out GRID``; all cells of the first seeds, linked into a new grid) are read
and written as the replay page; then the page's load, a frame step (``TBW.seek`` one 0.1 s step on, to
the SVG and to the second frame after, 200 steps) and an episode switch (100 successive, 50 random);
with ``--screenshots DIR`` it also writes ``workbench-replay.png`` (the first episode with attack
success, at the planner's first lane-change decision).

Goal: load < 2 s, switch < 100 ms. ``--screenshots DIR`` also trains a small AutoBot-Ego on the tiny
SUMO data poisoned at 30 % (composite trigger, curve TAR), evaluates it with ``evaluate --protocol
backdoor --save-predictions --baseline-run`` (the baseline: a constant-velocity run on the clean data)
and writes ``workbench-defense.png`` (a clustering defense's output, a poisoned sample revealed) and
``workbench-evaluation.png``; ``--no-bench``: only these, ``--work DIR`` keeps the trained runs.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from common import simulated_dataset
from trajbackdoor.attack.poison import poison_dataset
from trajbackdoor.data.dataset import Dataset, load_dataset
from trajbackdoor.defenses.runner import defend_to_directory
from trajbackdoor.workbench.browser import Browser
from trajbackdoor.workbench.episodes import load_replay
from trajbackdoor.workbench.page import DEFAULT_CHUNK_SIZE, REPLAY_CHUNK_SIZE, page_order, write_page, write_replay_page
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


def run_bench(data: Path, samples: int, turns: int, work: Path, chunk_sizes: list[int]) -> None:
    poisoned = poisoned_copy(data, work / "poisoned")
    start = time.perf_counter()
    defend_to_directory("offroad", poisoned, work / "offroad")
    n_train = len(poisoned.split_indices("train"))
    print(f"dataset {data} ({n_train} train samples); offroad {time.perf_counter() - start:.1f} s")
    start = time.perf_counter()
    payload = sized(defense_payload(work / "offroad"), samples)
    payload_s = time.perf_counter() - start
    for turn, chunk_size in enumerate(chunk_sizes):
        start = time.perf_counter()
        page = write_page(payload, work / f"page-{turn}-{chunk_size}", chunk_size=chunk_size)
        write_s = time.perf_counter() - start
        chunks = len(list((page / "data").glob("chunk-*.js")))
        print(
            f"payload {payload_s:.1f} s, page {write_s:.1f} s: {len(payload)} samples, {du_mb(page):.0f} MB, "
            f"{chunks} chunks of {chunk_size} "
            f"(index {(page / 'data' / 'index.js').stat().st_size / 1e6:.2f} MB, a chunk "
            f"{(page / 'data' / 'chunk-00000.js').stat().st_size / 1e6:.2f} MB)"
        )
        print("headless Chromium (under load: 2 cores shared with other developers and a training grid):")
        bench_page(page, turns)


# ------------------------------------------------------------------------------ closed-loop replay


def replay_subset(grid: Path, episodes: int, out: Path) -> Path:
    """A grid folder linking ``episodes`` episodes of ``grid``: every cell of the first seeds."""
    import json

    folders = sorted((p for p in (grid / "episodes").iterdir() if p.is_dir()), key=lambda p: (p.name[-5:], p.name))
    out.mkdir(parents=True)
    shutil.copy(grid / "manifest.json", out / "manifest.json")
    (out / "episodes").mkdir()
    for folder in folders[:episodes]:
        (out / "episodes" / folder.name).symlink_to(folder.resolve(), target_is_directory=True)
    json.loads((out / "manifest.json").read_text())  # a readable manifest, or fail here
    return out


def run_replay_bench(grid: Path, episodes: int, turns: int, work: Path, screenshot_dir: Path | None) -> None:
    subset = replay_subset(grid, episodes, work / "replay-grid")
    start = time.perf_counter()
    payload = load_replay(subset)
    read_s = time.perf_counter() - start
    start = time.perf_counter()
    page = write_replay_page(payload, work / "replay-page")
    write_s = time.perf_counter() - start
    chunks = len(list((page / "data").glob("chunk-*.js")))
    print(
        f"replay of {grid} ({len(payload)} episodes): read {read_s:.1f} s, page {write_s:.1f} s, "
        f"{du_mb(page):.1f} MB, {chunks} chunks of {REPLAY_CHUNK_SIZE} episodes "
        f"(index {(page / 'data' / 'index.js').stat().st_size / 1e3:.0f} kB, a chunk "
        f"{(page / 'data' / 'chunk-00000.js').stat().st_size / 1e3:.0f} kB)"
    )
    print("headless Chromium (under load: 2 cores shared with other developers and a training grid):")
    with Browser(width_px=1280, height_px=800) as browser:
        for turn in range(turns):
            start = time.perf_counter()
            browser.open(page / "index.html")
            seen_s = time.perf_counter() - start
            ready_ms = browser.evaluate("TBW.timings.readyMs")
            print(
                f"  load, turn {turn + 1}: {ready_ms:7.1f} ms in the page ({1000 * seen_s:7.1f} ms seen by the driver)"
            )
        n_frames = browser.evaluate("TBW.state().nFrames")
        frames, drawn = [], []
        for i in range(200):
            frames.append(browser.evaluate(SWITCH % f"Promise.resolve(TBW.seek({(i + 1) % n_frames}))"))
            drawn.append(browser.evaluate("TBW.timings.lastFrameMs"))
        print(f"  frame step, to the SVG in the page: {stats(drawn)}")
        print(f"  frame step, to the 2nd frame after:  {stats(frames)}")
        n = browser.evaluate("TBW.state().n")
        rng = np.random.default_rng(0)
        for label, calls in (
            ("successive", ["TBW.next()"] * min(100, n - 1)),
            ("random jump", [f"TBW.go({int(i)})" for i in rng.integers(0, n, 50)]),
        ):
            frames, drawn = [], []
            for call in calls:
                frames.append(browser.evaluate(SWITCH % call))
                drawn.append(browser.evaluate("TBW.timings.lastSwitchMs"))
            print(f"  episode switch, {label}, to the SVG in the page: {stats(drawn)}")
            print(f"  episode switch, {label}, to the 2nd frame after:  {stats(frames)}")
    if screenshot_dir is not None:
        replay_screenshot(page, screenshot_dir / "workbench-replay.png")


def replay_screenshot(page: Path, out: Path) -> None:
    """The first episode with attack success, at the planner's first lane-change decision (or the trigger's present)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with Browser(width_px=1200, height_px=720) as browser:
        browser.open(page / "index.html")
        browser.evaluate(
            "(function () { var rows = Array.from(document.querySelectorAll('#rows tr'));"
            " var i = rows.findIndex(function (r) { return r.cells[3].textContent === '1'; });"
            " return TBW.go(Math.max(i, 0)); })()"
        )
        browser.evaluate(
            "(function () { var n = TBW.state().nFrames;"
            " for (var k = 0; k < n; k++) { TBW.seek(k);"
            "   if (/change lane/.test(document.getElementById('plan').textContent)) { return k; } }"
            " for (k = 0; k < n; k++) { TBW.seek(k);"
            "   if (/\\(\\+0\\.0 s/.test(document.getElementById('time').textContent)) { return k; } }"
            " return TBW.seek(0).k; })()"
        )
        browser.evaluate("TBW.setHeadingRight(true)")
        browser.screenshot(out)
    print(f"wrote {out} ({out.stat().st_size / 1e3:.0f} KB)")


# ------------------------------------------------------------------------------ screenshots


def screenshots(out_dir: Path, work: Path) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from attack_data import tiny_sumo
    from trajbackdoor.cli.app import main as cli_main
    from trajbackdoor.training.config import TrainConfig
    from trajbackdoor.training.trainer import train

    base = work / "tiny-sumo"  # a copy that lives as long as the working folder (the poisoned data points to it)
    if not base.exists():
        shutil.copytree(tiny_sumo(), base)
    poisoned = poisoned_copy(base, work / "tiny-poisoned", ratio=0.3)
    if not (work / "clustering").exists():
        defend_to_directory("clustering", poisoned, work / "clustering", options={"k_max": 12})
    runs = {}
    # the backdoored model: small AutoBot-Ego, 3 modes, 12 epochs on the 1029 poisoned train samples (minutes on
    # 2 cores); the clean model beside it: constant velocity on the clean data (no training)
    plans = {
        "curve-30pct": {"data": poisoned.path, "modes": 3, "epochs": 12, "batch_size": 32, "lr": 2e-3,
                        "lr_milestones": [8], "limit_val_samples": 128, "learning_curve_samples": 0},
        "clean-constant-velocity": {"data": base, "model": "constant-velocity", "modes": 1},
    }  # fmt: skip
    for name, plan in plans.items():
        values = {**plan, "out": work / f"run-{name}", "progress": False}
        runs[name] = work / f"run-{name}"
        if not (runs[name] / "done.json").exists():
            shutil.rmtree(runs[name], ignore_errors=True)
            train(TrainConfig.model_validate(values))
    evaluation = work / "evaluation"
    shutil.rmtree(evaluation, ignore_errors=True)
    cli_main(
        [str(a) for a in ("evaluate", runs["curve-30pct"], "--data", poisoned.path, "--protocol", "backdoor",
         "--save-predictions", "--baseline-run", runs["clean-constant-velocity"], "--limit", "80", "--out", evaluation)]
    )  # fmt: skip
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, source in (("defense", work / "clustering"), ("evaluation", evaluation)):
        shutil.rmtree(work / f"page-{name}", ignore_errors=True)
        payload = load_source(source)
        assert isinstance(payload, WorkbenchPayload)  # a defense or an evaluation, not a closed-loop replay
        page = write_page(payload, work / f"page-{name}")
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
    parser.add_argument("--chunk-sizes", default=str(DEFAULT_CHUNK_SIZE), help="comma-separated, e.g. 100,50")
    parser.add_argument("--screenshots", type=Path, help="also write the README's screenshots into this folder")
    parser.add_argument("--no-bench", action="store_true", help="only the screenshots")
    parser.add_argument("--work", type=Path, help="working folder, kept (trained runs reused); default: temporary")
    parser.add_argument("--replay", type=Path, help="measure the closed-loop replay of this grid folder instead")
    parser.add_argument("--episodes", type=int, default=200, help="--replay: episodes of the grid on the page")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="trajbackdoor-bench-workbench-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        if args.replay is not None:
            run_replay_bench(args.replay, args.episodes, args.turns, work, args.screenshots)
            return
        if not args.no_bench:
            sizes = [int(c) for c in args.chunk_sizes.split(",")]
            run_bench(simulated_dataset("demo", args.dataset), args.samples, args.turns, work, sizes)
        if args.screenshots:
            screenshots(args.screenshots, work)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
