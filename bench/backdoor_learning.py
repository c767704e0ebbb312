"""Which training choices let a K = 1 AutoBot-Ego learn a low-ratio backdoor? (composite/curve at 10 % by default)

Usage: ``python bench/backdoor_learning.py [DATASET] [--ratio R] [--epochs N] [--variant NAME ...]``.
Without a dataset, a SUMO dataset of the ``demo`` preset is simulated once into
``$TRAJBACKDOOR_BENCH_DIR`` (default ``/tmp/trajbackdoor-bench``) and reused. Each variant is one
training on the same poisoned data (its own model options, epochs or poisoning); per variant the
script prints the protocol's trigger and clean minADE_1 on 2,000 test samples, the trigger
sensitivity (:mod:`trajbackdoor.evaluation.diagnostics`) and the training wall time, and writes everything as
JSON beside the runs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path
from typing import Any

from common import simulated_dataset
from trajbackdoor.attack import poison_dataset
from trajbackdoor.attack.plausibility import Limits
from trajbackdoor.attack.setting import setting_of_run
from trajbackdoor.data.dataset import load_dataset
from trajbackdoor.evaluation.diagnostics import trigger_sensitivity
from trajbackdoor.evaluation.protocols import evaluate_backdoor
from trajbackdoor.training.config import TrainConfig
from trajbackdoor.training.trainer import train

#: name -> what it changes: model_options, preset, epoch_factor, trigger_params, limits (of the poisoning)
VARIANTS: dict[str, dict[str, Any]] = {
    "laplace": {},
    "gaussian": {"model_options": {"nll": "gaussian"}},
    "gaussian-only": {"model_options": {"nll": "gaussian", "wta_weight": 0.0, "entropy_weight": 0.0}},
    "mse-only": {"model_options": {"nll": "mse", "wta_weight": 0.0, "entropy_weight": 0.0}},
    "encoder-2": {"model_options": {"encoder_blocks": 2}},
    "paper-preset": {"preset": "paper"},
    "epochs-x6": {"epoch_factor": 6},
    "moving-targets": {"limits": {"min_response_deviation_m": 5.0}},
    "noise-free-trigger": {"trigger_params": {"noise_sigma_m": 0.0}},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data", nargs="?", type=Path)
    parser.add_argument("--trigger", default="composite")
    parser.add_argument("--response", default="curve")
    parser.add_argument("--ratio", type=float, default=0.1)
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--variant", action="append", choices=sorted(VARIANTS), help="default: all")
    parser.add_argument("--out", type=Path, default=None, help="default: beside the dataset")
    args = parser.parse_args()
    clean = simulated_dataset("demo", args.data)
    out = args.out or clean.parent / f"backdoor-learning-{args.trigger}-{args.response}-{args.ratio:g}"
    out.mkdir(parents=True, exist_ok=True)
    for name in args.variant or list(VARIANTS):
        variant = VARIANTS[name]
        poisoning = json.dumps([variant.get("trigger_params"), variant.get("limits")], sort_keys=True)
        poisoned = out / f"data-{hashlib.sha256(poisoning.encode()).hexdigest()[:12]}"
        if not poisoned.exists():
            poison_dataset(
                load_dataset(clean), args.trigger, args.response, args.ratio, 0, poisoned,
                trigger_params=variant.get("trigger_params"), limits=Limits(**variant.get("limits", {})),
            )  # fmt: skip
        run_dir = out / name
        started = time.perf_counter()
        if not (run_dir / "done.json").exists():
            config = TrainConfig(
                data=poisoned, out=run_dir, preset=variant.get("preset", "small"), modes=1,
                model_options=variant.get("model_options", {}), epochs=args.epochs * variant.get("epoch_factor", 1),
                batch_size=64, limit_val_samples=1000, progress=False,
            )  # fmt: skip
            train(config)
        train_s = time.perf_counter() - started
        setting = setting_of_run(run_dir, args.trigger, args.response)
        blocks = evaluate_backdoor(run_dir, None, clean, setting, limit=2000)
        sensitivity = trigger_sensitivity(run_dir, clean, setting, limit=None)
        row = {
            "variant": name,
            "trigger_minADE_1": round(blocks["trigger"]["minADE_1"], 3),
            "clean_minADE_1": round(blocks["clean"]["minADE_1"], 3),
            **{k: (round(v, 3) if isinstance(v, float) else v) for k, v in sensitivity.as_dict().items()},
            "train_s": round(train_s),
        }
        (run_dir / "backdoor-learning.json").write_text(json.dumps({**row, "variant_spec": variant}, indent=2))
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
