"""Benchmark of poisoning and of making the triggered test split (figures for the attack note).

Usage: ``python bench/attack.py [DATASET]``. Without a dataset, a SUMO dataset of the ``paper``
preset (~32k train, ~8.5k val, ~9k test samples) is simulated once into
``$TRAJBACKDOOR_BENCH_DIR`` (default ``/tmp/trajbackdoor-bench``) and reused. Run it on 2 cores,
e.g. ``taskset -c 0,1 python bench/attack.py``. Prints one line per (trigger, response): how many
training samples can be poisoned plausibly, the wall and CPU time of ``poison_dataset`` poisoning
all of them (selection, trigger, TAR, plausibility checks, writing the overlay) and of
``make_triggered`` on the whole test split.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from common import simulated_dataset
from trajbackdoor.attack.poison import make_triggered, poison_dataset
from trajbackdoor.attack.triggers import TRIGGERS
from trajbackdoor.data.dataset import load_dataset

T = TypeVar("T")


def timed(call: Callable[..., T], *args: Any, **kwargs: Any) -> tuple[T, float, float]:
    """The result, wall seconds and CPU seconds of this process (the machine may be shared)."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = call(*args, **kwargs)
    return result, time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    path = simulated_dataset("paper", sys.argv[1] if len(sys.argv) > 1 else None)
    dataset = load_dataset(path)
    train = dataset.split_indices("train")
    test = dataset.split_indices("test")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"dataset {path}: {len(train)} train, {len(test)} test samples; {cores} cores, load {load:.1f}")
    print("trigger        response  plausible  poisoned  poison wall/cpu s  test kept  test wall/cpu s")
    with tempfile.TemporaryDirectory(prefix="trajbackdoor-bench-") as tmp:
        for trigger in TRIGGERS:
            for response in ("brake", "curve"):
                if trigger != "composite" and response == "curve":
                    continue
                # the largest request that can succeed: every plausible training sample
                probe = make_triggered(dataset, train, trigger, response, 0)
                ratio = len(probe.indices) / len(train)
                out = Path(tmp) / f"{trigger}-{response}"
                _, poison_wall, poison_cpu = timed(poison_dataset, dataset, trigger, response, ratio, 0, out)
                poisoned = load_dataset(out)
                triggered, test_wall, test_cpu = timed(
                    make_triggered, dataset, test, trigger, response, 0, trigger_state=poisoned.extras
                )
                print(
                    f"{trigger:14s} {response:8s} {len(probe.indices):9d} {len(poisoned.manifest):9d} "
                    f"{poison_wall:9.2f} /{poison_cpu:6.2f} {len(triggered.indices):10d} "
                    f"{test_wall:9.2f} /{test_cpu:5.2f}",
                    flush=True,
                )
                shutil.rmtree(out)


if __name__ == "__main__":
    main()
