"""Benchmark of the data-side defenses: off-road check and k-means for k = 2..50 on ~30k futures.

Usage: ``python bench/defenses.py [DATASET] [--ratios 0.05,0.1,0.3] [--responses brake,curve]``.
Without a dataset, the SUMO dataset of the ``paper`` preset (~32k train samples) that
``bench/attack.py`` uses is simulated once into ``$TRAJBACKDOOR_BENCH_DIR`` (default
``/tmp/trajbackdoor-bench``) and reused. Run it on 2 cores, e.g.
``taskset -c 0,1 python bench/defenses.py``.

Prints, for the clean train split and for each composite/TAR poisoning ratio: the off-road share
(poisoned / untouched) and its wall time, and for clustering (k = 2..50 on the train split) the
wall and CPU time, the paper's budget (min / max over k), the honest budget (min / max) and the AUROC of the
rarity score. Targets: off-road < 5 s, clustering < 60 s.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from common import simulated_dataset
from trajbackdoor.data.dataset import Dataset, load_dataset
from trajbackdoor.defenses.base import load_defenses, run_defense
from trajbackdoor.defenses.evaluator import evaluate_report


def _fmt(value: object) -> str:
    return "-" if value is None else (f"{value:.3f}" if isinstance(value, float) else str(value))


def bench_one(label: str, dataset: Dataset, clustering: bool) -> None:
    start, cpu = time.perf_counter(), time.process_time()
    offroad = run_defense("offroad", dataset)
    offroad_s, offroad_cpu = time.perf_counter() - start, time.process_time() - cpu
    s = offroad.summary
    line = (
        f"{label:16s} {len(offroad):6d} {_fmt(s['offroad_share']):>7s} {_fmt(s.get('offroad_share_poisoned')):>8s} "
        f"{_fmt(s.get('offroad_share_untouched')):>9s} {offroad_s:6.2f} {offroad_cpu:6.2f}"
    )
    if clustering:
        start, cpu = time.perf_counter(), time.process_time()
        report = run_defense("clustering", dataset)
        clustering_s, clustering_cpu = time.perf_counter() - start, time.process_time() - cpu
        b = report.tables["budgets"]
        paper = b["paper_budget"].dropna()
        paper_range = f"{int(paper.min())}-{int(paper.max())}" if len(paper) else "-"
        auroc = evaluate_report(report, dataset.manifest).auroc if dataset.manifest is not None else float("nan")
        line += (
            f" {clustering_s:8.1f} {clustering_cpu:8.1f} {paper_range:>11s} "
            f"{int(b['honest_budget'].min())}-{int(b['honest_budget'].max()):<6d} {_fmt(auroc):>6s}"
        )
    print(line, flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", nargs="?", help="clean dataset (default: the SUMO paper-preset bench dataset)")
    parser.add_argument("--ratios", default="0.05,0.1,0.3")
    parser.add_argument("--responses", default="brake,curve")
    parser.add_argument("--no-clustering-on-poisoned", action="store_true", help="cluster the clean split only")
    args = parser.parse_args()
    path = simulated_dataset("paper", args.dataset)
    load_defenses()  # import the defense modules (torch, via masking) before any timing
    clean = load_dataset(path)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"dataset {path}: {len(clean.split_indices('train'))} train samples; {cores} cores, load {load:.1f}")
    print("wall s and process CPU s (CPU s / cores ~ wall s on an idle machine)")
    print(
        f"{'data':16s} {'n':>6s} {'offroad':>7s} {'poisoned':>8s} {'untouched':>9s} {'off s':>6s} {'cpu s':>6s}"
        f" {'kmeans s':>8s} {'cpu s':>8s} {'paper 2..50':>11s} {'honest':<9s} {'AUROC':>6s}"
    )
    bench_one("clean", clean, clustering=True)
    from trajbackdoor.attack.poison import poison_dataset

    with tempfile.TemporaryDirectory(prefix="trajbackdoor-bench-defenses-") as tmp:
        for response in args.responses.split(","):
            for ratio in (float(r) for r in args.ratios.split(",")):
                out = Path(tmp) / f"composite-{response}-{ratio}"
                poison_dataset(clean, "composite", response, ratio, 0, out)
                bench_one(f"{response} {ratio:g}", load_dataset(out), clustering=not args.no_clustering_on_poisoned)


if __name__ == "__main__":
    main()
