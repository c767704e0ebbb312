"""Time the ScenarioNet import of the 43 real nuScenes samples (../shared/data/nuscenes-scenarionet).

Run: .venv/bin/python bench/data_scenarionet.py [--repeat N]
Prints the wall time of each import (read + parse + maps + samples + write) and samples per second.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from trajbackdoor.data.sources.scenarionet import import_scenarionet, load_scenario_pickle, scenario_files

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    shared = Path(os.environ.get("TRAJBACKDOOR_SHARED_DATA", REPO.parent / "shared" / "data"))
    src = shared / "nuscenes-scenarionet"
    files = scenario_files(src)
    size_mb = sum(f.stat().st_size for f in files) / 1e6
    start = time.perf_counter()
    for f in files:
        load_scenario_pickle(f)
    unpickle_s = time.perf_counter() - start
    print(f"{len(files)} files, {size_mb:.1f} MB; restricted unpickling alone: {unpickle_s:.2f} s")
    times = []
    for run in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            start, cpu_start = time.perf_counter(), time.process_time()
            report = import_scenarionet(src, Path(tmp) / "out")
            elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu_start
        times.append(elapsed)
        rate = report.n_samples / elapsed
        print(f"run {run + 1}: {report.n_samples} samples, {elapsed:.2f} s wall, {cpu:.2f} s CPU: {rate:.1f} samples/s")
    best, median = min(times), statistics.median(times)
    print(f"import: best {best:.2f} s ({report.n_samples / best:.1f} samples/s), median {median:.2f} s")
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} (wall times grow with the load)")


if __name__ == "__main__":
    main()
