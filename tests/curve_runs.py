"""Tiny really trained runs on poisoned data for the weights and learning-curve tests, built once per session.

Real parts: the tiny SUMO data, the real attack (composite trigger, curve TAR with a non-default
lateral acceleration, so that reading the manifest matters), a tiny AutoBot-Ego trained 2 epochs.
The learning rate jumps x1000 after the first epoch (milestone 1) and the best epoch is chosen by
the val miss rate: the blown-up second epoch misses (nearly) everything, never fewer than the first
(a tie keeps the first), so the best (0) and last (1) weights differ (asserted by the tests).
"""

from __future__ import annotations

import functools
import shutil
from pathlib import Path

from attack_data import scratch, tiny_sumo
from trajbackdoor import load_dataset
from trajbackdoor.attack import poison_dataset
from trajbackdoor.training.config import TrainConfig
from trajbackdoor.training.trainer import train

TINY_MODEL = {"d_model": 16, "heads": 2, "map_heads": 2, "ff": 32, "encoder_blocks": 1}
#: the TAR parameter the data is poisoned with (not the default)
LATERAL_ACCEL_MPS2 = 1.25
CURVE_SAMPLES = 60


@functools.cache
def poisoned_data() -> Path:
    return poison_dataset(
        load_dataset(tiny_sumo()), "composite", "curve", 0.3, 0, scratch("poisoned"),
        response_params={"lateral_accel_mps2": LATERAL_ACCEL_MPS2},
    )  # fmt: skip


def train_tiny(data: Path, out: Path, epochs: int = 2, **options: object) -> Path:
    values: dict[str, object] = {
        "data": data, "out": out, "modes": 1, "epochs": epochs, "batch_size": 32, "limit_train_samples": 128,
        "limit_val_samples": 64, "model_options": TINY_MODEL, "progress": False, "lr_milestones": [1],
        "lr_gamma": 1000.0, "monitor": "miss_rate_2m_5", "learning_curve_samples": CURVE_SAMPLES, **options,
    }  # fmt: skip
    return train(TrainConfig.model_validate(values))


@functools.cache
def poisoned_run() -> Path:
    """The shared poisoned run: copy it (:func:`copy_run`) before changing it."""
    return train_tiny(poisoned_data(), scratch("poisoned-run"))


def copy_run(run: Path, name: str) -> Path:
    target = scratch(name)
    shutil.copytree(run, target)
    return target
