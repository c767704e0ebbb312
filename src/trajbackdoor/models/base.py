"""The uniform model interface: a batch of tensors in, a :class:`Prediction` out.

Every model (AutoBot-Ego, constant velocity, ...) takes a :class:`Batch` and returns a
:class:`Prediction`; ``embed(batch)`` returns the target's context vector, so defenses never need
per-model hooks. :class:`Predictor` is that contract; what only some models offer is a capability
protocol of its own (:class:`Trainable`, :class:`SocialAttention`, :class:`Prunable`), which the
parts that need it check with ``isinstance``. Models are registered by name in :data:`MODELS`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import torch

from trajbackdoor.core.errors import ModelError

# The batch lives with the data (the ground floor): models read it, the data layer builds it.
from trajbackdoor.data.batch import BATCH_ARRAYS, Batch

__all__ = [
    "BATCH_ARRAYS",
    "MODELS",
    "MODEL_INFO",
    "Batch",
    "InputShapes",
    "ModelInfo",
    "Prediction",
    "Predictor",
    "Prunable",
    "SocialAttention",
    "Trainable",
    "checked_masks",
    "register_model",
]


@dataclass
class Prediction:
    """K future hypotheses of the target: positions, per-step scales and mode probabilities."""

    xy: torch.Tensor  # [B, K, T, 2] metres, target frame
    scale: torch.Tensor  # [B, K, T, 2] (Laplace b or Gaussian sigma), metres
    probs: torch.Tensor  # [B, K], sums to 1 over K
    rho: torch.Tensor | None = None  # [B, K, T] correlation, where the model has one


@runtime_checkable
class Predictor(Protocol):
    """What every registered model is (a ``torch.nn.Module`` besides): a batch in, a :class:`Prediction` out."""

    #: whether training fits it (False: a fixed rule such as constant velocity, which has no loss)
    trainable: bool

    def forward(self, batch: Batch) -> Prediction: ...

    def embed(self, batch: Batch) -> torch.Tensor:
        """The target's context vector ``[B, D]`` (what the embedding defenses compare)."""
        ...


@runtime_checkable
class Trainable(Protocol):
    """A model with its own loss (training and fine-tuning call it)."""

    def loss(self, prediction: Prediction, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]: ...


@runtime_checkable
class SocialAttention(Protocol):
    """A model that exposes the target's attention over the agents (the social-attention filter reads it)."""

    def social_attention(self, batch: Batch) -> torch.Tensor:
        """The target's attention weights over the agent slots ``[B, A]`` (rows sum to 1; invalid slots 0)."""
        ...


@runtime_checkable
class Prunable(Protocol):
    """A model that names the layer whose ReLU units fine-pruning prunes."""

    def prunable_layer(self) -> tuple[torch.nn.Linear, torch.nn.Linear]:
        """The (input, output) linear layers around the ReLU units of the encoder's last layer."""
        ...


ModelFactory = Callable[..., Any]
#: name -> factory(**config) -> a ``torch.nn.Module`` that is a :class:`Predictor` (and, where it can be
#: trained, :class:`Trainable`; optionally :class:`SocialAttention`, :class:`Prunable`)
MODELS: dict[str, ModelFactory] = {}


@dataclass(frozen=True)
class ModelInfo:
    """What the registry tells about a model besides its factory (``trajbackdoor list models`` shows it)."""

    #: one line; empty: the factory's docstring
    description: str = ""
    #: preset name -> hyperparameters (the factory's ``preset`` choices); empty: the factory takes no preset
    presets: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)


#: name -> what :func:`register_model` was told about the model.
MODEL_INFO: dict[str, ModelInfo] = {}


def register_model(
    name: str, *, description: str = "", presets: Mapping[str, Mapping[str, Any]] | None = None
) -> Callable[[ModelFactory], ModelFactory]:
    def decorate(factory: ModelFactory) -> ModelFactory:
        MODELS[name] = factory
        MODEL_INFO[name] = ModelInfo(description, presets if presets is not None else {})
        return factory

    return decorate


class InputShapes(Protocol):
    """The data shapes a model was built for, as its config holds them (named in shape errors)."""

    @property
    def history_frames(self) -> int: ...

    @property
    def max_agents(self) -> int: ...

    @property
    def max_lanes(self) -> int: ...

    @property
    def lane_points(self) -> int: ...


def checked_masks(
    batch: Batch, expected: Mapping[str, tuple[int, ...]], config: InputShapes, model: str = "model"
) -> tuple[torch.Tensor, torch.Tensor]:
    """``batch.hist_valid`` and ``batch.lane_valid`` as bool, once the batch is fit for the model.

    Fit: every array named in ``expected`` is ``[B, *shape]`` with the same B as ``hist_xy`` (checked
    in that order), B > 0, and every target (slot 0) valid at the present frame. Otherwise a
    :class:`ModelError` that names the array, its shape and ``config``'s shapes ("this ``model`` was
    built for ..."), so that a batch of another data set fails alike in every model that checks here.
    """
    size = batch.hist_xy.shape[0] if batch.hist_xy.dim() else -1
    for name, shape in expected.items():
        tensor = getattr(batch, name)
        if tuple(tensor.shape[1:]) != shape or tensor.shape[0] != size:
            raise ModelError(
                f"batch {name} has shape {tuple(tensor.shape)}; this {model} was built for "
                f"[B, {', '.join(map(str, shape))}] (history_frames={config.history_frames}, "
                f"max_agents={config.max_agents}, max_lanes={config.max_lanes}, lane_points={config.lane_points})"
            )
    if size == 0:
        raise ModelError("batch is empty")
    hist_valid, lane_valid = batch.hist_valid.bool(), batch.lane_valid.bool()
    if not bool(hist_valid[:, 0, -1].all()):
        bad = int((~hist_valid[:, 0, -1]).nonzero()[0, 0])
        raise ModelError(f"batch hist_valid: the target (slot 0) is not valid at the present frame in sample {bad}")
    return hist_valid, lane_valid
