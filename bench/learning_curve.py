"""Cost of the backdoor's learning curve (target: under 10 % of an epoch), on real training.

Usage: ``python bench/learning_curve.py [DATA] [--epochs N] [--samples N] [--limit-train N]``.
DATA is a poisoned dataset; without it, the SUMO ``demo`` preset is simulated once into
``$TRAJBACKDOOR_BENCH_DIR`` and poisoned (composite / curve, 10 %) into a temporary folder. Trains the
``small`` AutoBot-Ego (K = 1) with the curve on ``--samples`` val samples and prints, per epoch, the
epoch's time (training + validation), the curve's time and their ratio, and the one-off cost of
building the triggered subset.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import pandas as pd
import torch

from common import simulated_dataset
from trajbackdoor.attack import poison_dataset
from trajbackdoor.data.dataset import load_dataset
from trajbackdoor.evaluation.learning_curve import build_subset
from trajbackdoor.training.config import TrainConfig
from trajbackdoor.training.trainer import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", nargs="?", type=Path)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--samples", type=int, default=500)
    parser.add_argument("--limit-train", type=int, default=None)
    parser.add_argument("--limit-val", type=int, default=1000)
    args = parser.parse_args()
    print(f"torch threads: {torch.get_num_threads()}")
    with tempfile.TemporaryDirectory(prefix="trajbackdoor-bench-curve-") as tmp:
        data = args.data
        if data is None:
            clean = load_dataset(simulated_dataset("demo"))
            data = poison_dataset(clean, "composite", "curve", 0.1, 0, Path(tmp) / "poisoned")
        dataset = load_dataset(data)
        started = time.perf_counter()
        subset = build_subset(dataset, "val", args.samples, 0)
        if subset is None:
            raise SystemExit(f"{data}: not a poisoned dataset")
        print(
            f"data {data}: {subset.setting.trigger}/{subset.setting.response}; subset of {len(subset.indices)} val "
            f"samples ({len(subset.triggered_indices)} triggered) built in {time.perf_counter() - started:.2f} s"
        )
        config = TrainConfig(
            data=data, out=Path(tmp) / "run", modes=1, epochs=args.epochs, limit_train_samples=args.limit_train,
            limit_val_samples=args.limit_val, learning_curve_samples=args.samples, progress=False,
        )  # fmt: skip
        run = train(config)
        log = pd.read_csv(run / "log.csv")
        for row in log.itertuples():
            print(
                f"epoch {row.epoch}: epoch {row.time_s:.1f} s (train + val), learning curve {row.lc_time_s:.2f} s "
                f"= {100 * row.lc_time_s / row.time_s:.1f} % of the epoch; trigger minADE_1 "
                f"{row.lc_trigger_minADE_1:.2f} m, clean {row.lc_clean_minADE_1:.2f} m, "
                f"follow TAR {row.lc_follow_tar_share:.2f}"
            )


if __name__ == "__main__":
    main()
