"""The predictors the ego can trust: the true future, constant velocity, a trained run.

A predictor maps the live samples (target frames) to one future per sample ``[N, T, 2]``; with
several modes the most probable one is the plan's input (the planner is single-hypothesis).
Trained runs and constant velocity go through :func:`trajbackdoor.training.inference.predict`,
one batched call per planning step.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from numpy.typing import NDArray

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.data.dataset import SampleConfig


class Predictor(Protocol):
    name: str
    #: the loop must fill the samples' future from a copy of the simulation run ahead
    needs_future: bool

    def __call__(self, arrays: Mapping[str, NDArray]) -> NDArray[np.float32]: ...


@dataclass
class OraclePredictor:
    """The true future (``fut_xy`` of the target, filled by the loop from a copy run ahead).

    Where the target leaves the simulation before the horizon ends, its last true position is held.
    """

    name: str = "oracle"
    needs_future: bool = True

    def __call__(self, arrays: Mapping[str, NDArray]) -> NDArray[np.float32]:
        xy = np.asarray(arrays["fut_xy"][:, 0], dtype=np.float32).copy()
        valid = np.asarray(arrays["fut_valid"][:, 0])
        last = np.zeros((xy.shape[0], 2), dtype=np.float32)
        for k in range(xy.shape[1]):  # T = 12 steps: hold the last valid position
            last = np.where(valid[:, k, None], xy[:, k], last)
            xy[:, k] = last
        return xy


@dataclass
class ModelPredictor:
    """A torch model behind :func:`~trajbackdoor.training.inference.predict` (most probable mode)."""

    name: str
    model: torch.nn.Module
    config: Any = None  # the run's TrainConfig (shapes checked on every call), None for constant velocity
    needs_future: bool = False

    def __call__(self, arrays: Mapping[str, NDArray]) -> NDArray[np.float32]:
        from trajbackdoor.training.inference import predict

        out = predict(self.model, dict(arrays), batch_size=len(arrays["hist_xy"]), config=self.config)
        best = np.argmax(out["probs"], axis=1)
        return np.asarray(out["xy"][np.arange(len(best)), best], dtype=np.float32)


def constant_velocity(config: SampleConfig) -> ModelPredictor:
    import trajbackdoor.models  # noqa: F401  (registers the models)
    from trajbackdoor.models.base import MODELS

    model = MODELS["constant-velocity"](history_frames=config.history_frames, future_frames=config.future_frames)
    return ModelPredictor("constant-velocity", model.eval())


def run_predictor(run_dir: str | Path, name: str, config: SampleConfig, weights: str = "best") -> ModelPredictor:
    """A trained run's model; refuses a run whose sample shapes are not the loop's (ConfigError naming both)."""
    from trajbackdoor.training.inference import load_run

    model, train_config = load_run(run_dir, weights=weights)
    shapes = getattr(train_config, "shapes", None) or {}
    have = {
        "history_frames": config.history_frames,
        "future_frames": config.future_frames,
        "max_agents": config.max_agents,
        "max_lanes": config.max_lanes,
        "lane_points": config.lane_points,
    }
    for field_name, value in have.items():
        if field_name in shapes and int(shapes[field_name]) != value:
            raise ConfigError(
                f"{Path(run_dir) / 'config.yaml'}: shapes.{field_name} = {shapes[field_name]}, "
                f"but the closed loop builds samples with {field_name} = {value}"
            )
    return ModelPredictor(name, model, train_config)
