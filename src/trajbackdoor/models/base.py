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

# The batch lives with the data (the ground floor): models read it, the data layer builds it.
from trajbackdoor.data.batch import BATCH_ARRAYS, Batch

__all__ = [
    "BATCH_ARRAYS",
    "MODELS",
    "MODEL_INFO",
    "Batch",
    "ModelInfo",
    "Prediction",
    "Predictor",
    "Prunable",
    "SocialAttention",
    "Trainable",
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
