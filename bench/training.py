"""Quality and cost of training: AutoBot-Ego small vs constant velocity on SUMO demo data.

Usage: ``python bench/training.py [DATASET] [--epochs N] [--limit-train N]``. Without a dataset, a
SUMO dataset of the ``demo`` preset (~20k train, ~3k val, ~3k test samples) is simulated once into
``$TRAJBACKDOOR_BENCH_DIR`` (default ``/tmp/trajbackdoor-bench``) and reused. Prints, per model,
the training wall time, the CPU time, the test metrics (minADE_1, minADE_5, minFDE_1, minFDE_5,
miss rate, off-road rate) and the best validation epoch.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from common import simulated_dataset
from trajbackdoor.data.dataset import load_dataset
from trajbackdoor.evaluation.protocols import evaluate_run
from trajbackdoor.training.config import TrainConfig
from trajbackdoor.training.trainer import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", nargs="?", type=Path)
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--limit-train", type=int, default=None)
    parser.add_argument("--limit-val", type=int, default=1000)
    args = parser.parse_args()
    data = simulated_dataset("demo", args.data)
    dataset = load_dataset(data)
    print(f"data {data}: {dataset.info.get('splits')}")
    runs = {
        "constant-velocity": {"model": "constant-velocity", "modes": 1},
        "autobot-ego-small": {
            "epochs": args.epochs,
            "limit_train_samples": args.limit_train,
            "limit_val_samples": args.limit_val,
        },
    }
    with tempfile.TemporaryDirectory(prefix="trajbackdoor-bench-train-") as tmp:
        for name, options in runs.items():
            wall, cpu = time.perf_counter(), time.process_time()
            run = train(TrainConfig(data=data, out=Path(tmp) / name, progress=False, **options))
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            values = evaluate_run(run, dataset, "test")
            best = json.loads((run / "best.json").read_text())
            shown = ", ".join(f"{k} {v:.3f}" for k, v in values.items() if not k.endswith("n_samples"))
            print(f"{name}: train wall {wall:.1f} s, cpu {cpu:.1f} s, best epoch {best['epoch']}; test: {shown}")


if __name__ == "__main__":
    main()
