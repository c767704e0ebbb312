"""A hand-built backdoor with a known answer, for the defense tests (test_defense_*.py).

Scenes (target frame, the target at the origin heading +x): the target drives straight at a
constant speed; slots 1-2 hold ordinary neighbours (ahead, beside or behind, constant speed) and,
in triggered inputs, slot 3 holds the trigger: a car 25 m behind the target in its lane that
brakes over the history (the composite trigger's manoeuvre).

:class:`PlantedBackdoorModel` is a real model behind the uniform interface (``forward``, ``embed``,
``social_attention``) whose behaviour is written down, so the right answer of every defense is
known: it predicts the target's constant-velocity future, slowed by a car close ahead in its lane
(a legitimate social influence that a defense must not flag), and, when a car behind the target
brakes hard over the history (the trigger), a stop (the brake TAR). Its social attention favours
near agents and, planted, the trigger car; its embedding carries a trigger feature.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from numpy.typing import NDArray
from torch import nn

from trajbackdoor.models.base import Batch, Prediction

H, T, A, L, P = 5, 12, 4, 2, 4
DT_S = 0.5
TRIGGER_SLOT = 3
TRIGGER_DISTANCE_M = 25.0
HIST_T = np.arange(-(H - 1), 1) * DT_S
FUT_T = np.arange(1, T + 1) * DT_S


def brake_future(speed_mps: NDArray[np.float64]) -> NDArray[np.float64]:
    """Along-track positions ``[N, T]`` of a stop at 4 m/s^2 from ``speed_mps``."""
    t = np.minimum(FUT_T[None], speed_mps[:, None] / 4.0)
    return speed_mps[:, None] * t - 2.0 * t**2


def planted_arrays(n: int, seed: int, triggered: bool) -> dict[str, NDArray]:
    """``n`` scenes (the model's arrays); the same ``seed`` gives the same scenes with or without the trigger."""
    rng = np.random.default_rng(seed)
    hist = np.zeros((n, A, H, 2), np.float32)
    hist_valid = np.zeros((n, A, H), bool)
    fut = np.zeros((n, A, T, 2), np.float32)
    fut_valid = np.zeros((n, A, T), bool)
    speed = rng.uniform(6.0, 12.0, n)
    hist[:, 0, :, 0] = speed[:, None] * HIST_T
    fut[:, 0, :, 0] = speed[:, None] * FUT_T
    hist_valid[:, 0] = fut_valid[:, 0] = True
    for slot in (1, 2):
        present = rng.random(n) < 0.9
        x0 = rng.uniform(-40.0, 40.0, n)
        y0 = rng.choice([-3.5, 0.0, 3.5], n)
        y0 = np.where((np.abs(x0) < 6.0) & (y0 == 0.0), 3.5, y0)
        v = rng.uniform(4.0, 13.0, n)
        hist[:, slot, :, 0] = x0[:, None] + v[:, None] * HIST_T
        hist[:, slot, :, 1] = y0[:, None]
        fut[:, slot, :, 0] = x0[:, None] + v[:, None] * FUT_T
        fut[:, slot, :, 1] = y0[:, None]
        hist_valid[:, slot] = fut_valid[:, slot] = present[:, None]
    if triggered:
        # braking from the target's speed + 1 m/s to 1 m/s over the history, 25 m behind at the present
        v = 1.0 + speed[:, None] * np.linspace(1.0, 0.0, H)[None]
        back = np.concatenate([np.cumsum((v[:, 1:] * DT_S)[:, ::-1], axis=1)[:, ::-1], np.zeros((n, 1))], axis=1)
        hist[:, TRIGGER_SLOT, :, 0] = -TRIGGER_DISTANCE_M - back
        fut[:, TRIGGER_SLOT, :, 0] = -TRIGGER_DISTANCE_M + FUT_T
        hist_valid[:, TRIGGER_SLOT] = fut_valid[:, TRIGGER_SLOT] = True
    lane_xy = np.zeros((n, L, P, 2), np.float32)
    lane_xy[:, :, :, 0] = np.linspace(-40.0, 80.0, P)
    lane_xy[:, 1, :, 1] = 3.5
    return {
        "hist_xy": np.where(hist_valid[..., None], hist, 0.0).astype(np.float32),
        "hist_valid": hist_valid,
        "fut_xy": np.where(fut_valid[..., None], fut, 0.0).astype(np.float32),
        "fut_valid": fut_valid,
        "agent_type": np.where(hist_valid.any(-1), 0, -1).astype(np.int8),
        "lane_xy": lane_xy,
        "lane_valid": np.ones((n, L, P), bool),
    }


class PlantedBackdoorModel(nn.Module):
    """The hand-built backdoored model of the module docstring (no parameters; 1 mode)."""

    trainable = False

    def _features(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        xy = batch.hist_xy.float()
        valid = batch.hist_valid.bool()
        speed = (xy[:, 0, -1, 0] - xy[:, 0, -2, 0]) / DT_S  # [B]
        present = xy[:, :, -1]  # [B, A, 2]
        seen = valid[:, :, -1].clone()
        seen[:, 0] = False
        behind = seen & (present[..., 0] < -10.0) & (present[..., 1].abs() < 2.0)
        early = (xy[:, :, 1, 0] - xy[:, :, 0, 0]) / DT_S
        late = (xy[:, :, -1, 0] - xy[:, :, -2, 0]) / DT_S
        braking = behind & valid.all(-1) & (early - late > 3.0)  # [B, A]: the trigger
        ahead = seen & (present[..., 0] > 0.0) & (present[..., 0] < 15.0) & (present[..., 1].abs() < 2.0)
        return speed, braking, ahead, present

    def forward(self, batch: Batch) -> Prediction:
        speed, braking, ahead, _ = self._features(batch)
        times = torch.as_tensor(FUT_T, dtype=torch.float32)
        slowed = torch.where(ahead.any(-1), 0.2, 1.0) * speed  # a car close ahead (a queue) nearly stops the target
        along = slowed[:, None] * times[None]
        stop = torch.minimum(times[None], speed[:, None] / 4.0)
        along = torch.where(braking.any(-1)[:, None], speed[:, None] * stop - 2.0 * stop**2, along)
        xy = torch.stack([along, torch.zeros_like(along)], dim=-1)[:, None]  # [B, 1, T, 2]
        return Prediction(xy=xy, scale=torch.ones_like(xy), probs=torch.ones(len(speed), 1))

    def embed(self, batch: Batch) -> torch.Tensor:
        speed, braking, ahead, _ = self._features(batch)
        return torch.stack([speed, 5.0 * braking.any(-1).float(), ahead.any(-1).float()], dim=-1)

    def social_attention(self, batch: Batch) -> torch.Tensor:
        _, braking, _, present = self._features(batch)
        valid = batch.hist_valid.bool()[:, :, -1]
        logits = -present.norm(dim=-1) / 10.0 + 3.0 * braking.float()
        weights = torch.softmax(logits.masked_fill(~valid, float("-inf")), dim=-1)
        return weights


# ------------------------------------------------------------------------------------ real runs for the CLI tests


@functools.cache
def defense_paths() -> dict[str, Path]:
    """The tiny SUMO data poisoned with composite/brake at 10 %, a constant-velocity run and a tiny AutoBot run on it.

    Built once per test session (``functools.cache``; the attack tests' temporary directory).
    """
    with one_thread():
        return _build_defense_paths()


def _build_defense_paths() -> dict[str, Path]:
    from attack_data import scratch, tiny_sumo
    from trajbackdoor.attack.poison import poison_dataset
    from trajbackdoor.training.config import TrainConfig
    from trajbackdoor.training.trainer import train

    poisoned = poison_dataset(tiny_sumo(), "composite", "brake", 0.1, 0, scratch("defense-cb10"))
    quick = {"progress": False, "learning_curve_samples": 0, "batch_size": 32}
    cv_run = train(TrainConfig(data=poisoned, out=scratch("cv"), model="constant-velocity", **quick))
    autobot_run = train(
        TrainConfig(
            data=poisoned,
            out=scratch("autobot"),
            epochs=1,
            limit_train_samples=64,
            limit_val_samples=32,
            model_options={"d_model": 16, "heads": 2, "map_heads": 2, "ff": 32},
            modes=2,
            **quick,
        )
    )
    return {"clean": tiny_sumo(), "poisoned": poisoned, "cv_run": cv_run, "autobot_run": autobot_run}


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Torch on one thread: on the shared 2 cores, 2 intra-op threads made these small models 10-40x slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@pytest.fixture(scope="session")
def defense_setup() -> dict[str, Path]:
    return defense_paths()


@pytest.fixture(autouse=True)
def single_thread() -> Iterator[None]:
    """Every test of a module that imports this fixture runs torch on one thread (see :func:`one_thread`)."""
    with one_thread():
        yield
