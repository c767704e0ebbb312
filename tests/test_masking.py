"""Masking noise and mirror augmentation: they really mask (inspected on real batches), in training only."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
import torch
from torch import nn

from trajbackdoor.data.dataset import AGENT_PADDING, Dataset, load_dataset
from trajbackdoor.data.sources.sumo import simulate_dataset
from trajbackdoor.data.torch_data import BatchedSamples
from trajbackdoor.defenses.masking import MASK_AGENT_PROBABILITY, NOISES, drop_past, mask_agents, mask_half_past
from trajbackdoor.models.base import MODELS, Batch, Prediction
from trajbackdoor.training.config import TrainConfig
from trajbackdoor.training.inference import predict
from trajbackdoor.training.trainer import mirror_y, train


@pytest.fixture(scope="module")
def sumo_small(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    path = tmp_path_factory.mktemp("masking") / "sumo"
    simulate_dataset(path, minutes={"train": 0.5, "val": 0.5}, seed=3)
    return load_dataset(path)


def _real_batch(dataset: Dataset, n: int = 256) -> Batch:
    return BatchedSamples(dataset)[np.arange(min(n, len(dataset)))]


def test_drop_past_keeps_only_the_present(sumo_small: Dataset) -> None:
    batch = _real_batch(sumo_small)
    assert bool(batch.hist_valid[..., :-1].any()), "the real batch should have past points to drop"
    out = drop_past(batch, torch.Generator().manual_seed(0))
    assert not bool(out.hist_valid[..., :-1].any())
    assert torch.equal(out.hist_valid[..., -1], batch.hist_valid[..., -1])
    assert torch.equal(out.hist_xy[..., -1, :], batch.hist_xy[..., -1, :])
    assert not bool(out.hist_xy[..., :-1, :].abs().sum())
    assert torch.equal(out.fut_xy, batch.fut_xy) and torch.equal(out.lane_xy, batch.lane_xy)


def test_mask_half_past_masks_half_of_each_agents_past(sumo_small: Dataset) -> None:
    batch = _real_batch(sumo_small)
    out = mask_half_past(batch, torch.Generator().manual_seed(0))
    n_past = batch.hist_valid.shape[-1] - 1
    full = batch.hist_valid.all(dim=-1)  # agents observed over the whole history
    assert bool(full.any())
    kept_past = out.hist_valid[..., :-1].sum(dim=-1)
    assert bool((kept_past[full] == n_past - n_past // 2).all())
    assert torch.equal(out.hist_valid[..., -1], batch.hist_valid[..., -1])  # the present stays
    assert not bool((out.hist_valid & ~batch.hist_valid).any())  # nothing unobserved appears
    assert not bool(out.hist_xy[~out.hist_valid].abs().sum())
    # a different generator state masks different points
    other = mask_half_past(batch, torch.Generator().manual_seed(1))
    assert not torch.equal(other.hist_valid, out.hist_valid)


def test_mask_agents_removes_three_quarters_of_the_neighbours(sumo_small: Dataset) -> None:
    batch = _real_batch(sumo_small)
    out = mask_agents(batch, torch.Generator().manual_seed(0))
    present = batch.agent_type != AGENT_PADDING
    assert torch.equal(out.hist_valid[:, 0], batch.hist_valid[:, 0])  # the target is never masked
    assert torch.equal(out.fut_xy[:, 0], batch.fut_xy[:, 0])
    neighbours = present.clone()
    neighbours[:, 0] = False
    removed = neighbours & (out.agent_type == AGENT_PADDING)
    share = float(removed.sum()) / float(neighbours.sum())
    assert int(neighbours.sum()) > 200
    assert abs(share - MASK_AGENT_PROBABILITY) < 0.08
    assert not bool(out.hist_valid[removed].any()) and not bool(out.fut_valid[removed].any())
    assert not bool(out.hist_xy[removed].abs().sum())


def test_mirror_negates_y_of_agents_and_lanes(sumo_small: Dataset) -> None:
    batch = _real_batch(sumo_small, 8)
    flip = torch.tensor([True, False] * 4)
    out = mirror_y(batch, flip)
    for name in ("hist_xy", "fut_xy", "lane_xy"):
        before, after = getattr(batch, name), getattr(out, name)
        assert torch.equal(after[flip][..., 1], -before[flip][..., 1])
        assert torch.equal(after[flip][..., 0], before[flip][..., 0])
        assert torch.equal(after[~flip], before[~flip])


class _Recorder(nn.Module):
    """A tiny trainable model that remembers how many past points each batch it saw had."""

    trainable = True
    seen: ClassVar[list[tuple[bool, int]]] = []

    def __init__(self, future_frames: int = 12, **_: object):
        super().__init__()
        self.head = nn.Linear(1, future_frames * 2)
        self.future_frames = future_frames

    def forward(self, batch: Batch) -> Prediction:
        _Recorder.seen.append((self.training, int(batch.hist_valid[..., :-1].sum())))
        xy = self.head(torch.ones(len(batch), 1)).view(len(batch), 1, self.future_frames, 2)
        return Prediction(xy=xy, scale=torch.ones_like(xy), probs=torch.ones(len(batch), 1))

    def loss(self, prediction: Prediction, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        error = (prediction.xy[:, 0] - batch.fut_xy[:, 0]).abs().mean()
        return error, {"l1": error}

    def embed(self, batch: Batch) -> torch.Tensor:
        return torch.zeros(len(batch), 1)


def test_noise_applies_to_training_batches_only(sumo_small: Dataset, tmp_path: Path) -> None:
    MODELS["test-recorder"] = _Recorder
    try:
        _Recorder.seen = []
        config = TrainConfig(
            data=sumo_small.path, out=tmp_path / "run", model="test-recorder", epochs=1, batch_size=64,
            noise="drop-past", limit_train_samples=128, limit_val_samples=128, progress=False,
        )  # fmt: skip
        run_dir = train(config)
        training = [past for is_training, past in _Recorder.seen if is_training]
        evaluating = [past for is_training, past in _Recorder.seen if not is_training]
        assert len(training) == 2 and len(evaluating) == 1
        assert all(past == 0 for past in training)  # every training batch lost its past
        assert all(past > 0 for past in evaluating)  # validation saw the real past
        _Recorder.seen = []
        model = _Recorder()
        predict(model, sumo_small, np.arange(64))
        assert _Recorder.seen and all(past > 0 for _, past in _Recorder.seen)
        assert (run_dir / "best.pt").exists()
    finally:
        del MODELS["test-recorder"]


def test_noise_names_are_registered() -> None:
    assert set(NOISES) == {"drop-past", "mask-half-past", "mask-agents"}
    with pytest.raises(ValueError, match="unknown noise"):
        TrainConfig(data=Path("x"), out=Path("y"), noise="gaussian")
