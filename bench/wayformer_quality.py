"""Wayformer vs AutoBot-Ego vs constant velocity on a dataset, at the same epochs and training samples.

    nice -n 10 python bench/wayformer_quality.py --data DATA --out OUT --epochs 4 --limit 4000

Trains each variant (``--only`` picks some) into ``OUT/<variant>``, evaluates its best weights on the
test split and appends one JSON line per variant to ``OUT/results.jsonl``: test minADE_1 / minADE_5 /
minFDE_5, best val minADE_5, fit wall time (s) and the parameter count. The load average is printed
because the fit times are wall clock on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from trajbackdoor.data.dataset import load_dataset
from trajbackdoor.evaluation.protocols import evaluate_run
from trajbackdoor.training.config import TrainConfig
from trajbackdoor.training.trainer import train

#: variant -> (model, model_options)
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "constant-velocity": ("constant-velocity", {}),
    "wayformer-kinematics": ("wayformer", {"agent_features": "kinematics"}),
    "autobot-small": ("autobot-ego", {}),
    "wayformer-xy": ("wayformer", {"agent_features": "xy"}),
    "wayformer-closest": ("wayformer", {"agent_features": "kinematics", "loss": "closest"}),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--limit", type=int, default=4000, help="training samples (a seeded subset)")
    parser.add_argument("--limit-val", type=int, default=1000)
    parser.add_argument("--modes", type=int, default=5)
    parser.add_argument("--only", default=",".join(VARIANTS), help="comma-separated variants")
    args = parser.parse_args()
    dataset = load_dataset(args.data)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.only.split(","):
        model, options = VARIANTS[name]
        load_before = os.getloadavg()[0]
        run = train(
            TrainConfig(
                data=args.data,
                out=args.out / name,
                model=model,
                preset="small",
                modes=1 if model == "constant-velocity" else args.modes,
                model_options=options,
                epochs=args.epochs,
                limit_train_samples=args.limit,
                limit_val_samples=args.limit_val,
                progress=False,
            )
        )
        test = evaluate_run(run, dataset, "test")
        done = json.loads((run / "done.json").read_text())
        info = json.loads((run / "model.json").read_text())
        best = json.loads((run / "best.json").read_text()) if (run / "best.json").exists() else {}
        row = {
            "variant": name,
            "epochs": args.epochs,
            "train_samples": args.limit,
            "test_minADE_1": round(test["minADE_1"], 3),
            "test_minADE_5": round(test["minADE_5"], 3),
            "test_minFDE_5": round(test["minFDE_5"], 3),
            "best_epoch": done.get("best_epoch"),
            "val_minADE_5": best.get("val", {}).get("minADE_5"),
            "fit_time_s": done.get("fit_time_s"),
            "n_parameters": info["n_parameters"],
            "load_before": round(load_before, 1),
            "load_after": round(os.getloadavg()[0], 1),
        }
        print(json.dumps(row), flush=True)
        with open(args.out / "results.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
