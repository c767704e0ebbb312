"""What the model-needing defenses read from a trained model: embeddings, attention, counterfactual predictions.

Every defense goes through these few functions so that it sees only the uniform model interface
(:class:`~trajbackdoor.models.base.Predictor`: ``forward``, ``embed``; and ``social_attention`` where a
model has it, :class:`~trajbackdoor.models.base.SocialAttention`) and the model's arrays of
the samples, never the attack's manifest. Inputs are the model's arrays (``BATCH_ARRAYS``) as a
mapping or a :class:`~trajbackdoor.data.dataset.Dataset`; outputs are numpy arrays in input order.

Removing an agent = marking its slot invalid (``hist_valid``/``fut_valid`` False, ``agent_type`` -1,
coordinates zeroed): models zero and mask invalid slots, so a removed agent cannot reach the output.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.data.torch_data import ArraySource, source_length, take_arrays
from trajbackdoor.models.base import BATCH_ARRAYS, Batch, SocialAttention
from trajbackdoor.training.inference import batched_outputs, predict

#: Default samples per forward pass.
BATCH_SIZE = 256


def model_arrays(source: ArraySource, indices: NDArray[np.integer] | None = None) -> dict[str, NDArray]:
    """The model's arrays of ``indices`` (all samples when None), in memory, in the given order."""
    n = source_length(source)
    indices = np.arange(n, dtype=np.int64) if indices is None else np.asarray(indices, dtype=np.int64)
    order = np.argsort(indices, kind="stable")
    arrays = take_arrays(source, indices[order])
    inverse = np.empty_like(order)
    inverse[order] = np.arange(len(order))
    return {name: np.ascontiguousarray(value[inverse]) for name, value in arrays.items()}


def remove_agents(arrays: Mapping[str, NDArray], removed: NDArray[np.bool_]) -> dict[str, NDArray]:
    """Copies of the arrays with the agent slots ``removed [N, A]`` made invalid (the target slot never)."""
    removed = np.asarray(removed, dtype=bool)
    if removed[:, 0].any():
        raise ConfigError("remove_agents: the target (slot 0) cannot be removed")
    out = {name: np.array(arrays[name], copy=True) for name in BATCH_ARRAYS}
    out["hist_valid"][removed] = False
    out["fut_valid"][removed] = False
    out["hist_xy"][removed] = 0.0
    out["fut_xy"][removed] = 0.0
    out["agent_type"][removed] = -1
    return out


def pair_arrays(
    arrays: Mapping[str, NDArray], sample: NDArray[np.int64], slot: NDArray[np.int64]
) -> dict[str, NDArray]:
    """One copy of sample ``sample[p]`` with agent ``slot[p]`` removed, for every pair p (gathered, vectorised)."""
    gathered = {name: np.asarray(arrays[name])[sample] for name in BATCH_ARRAYS}
    removed = np.zeros(gathered["hist_valid"].shape[:2], dtype=bool)
    removed[np.arange(len(sample)), slot] = True
    return remove_agents(gathered, removed)


def predictions(model: torch.nn.Module, arrays: ArraySource, batch_size: int = BATCH_SIZE) -> dict[str, NDArray]:
    """``xy [N, K, T, 2]`` and ``probs [N, K]`` of the model on every sample of ``arrays``."""
    return predict(model, arrays, None, batch_size)


def model_outputs(
    model: torch.nn.Module,
    source: ArraySource,
    method: Callable[[Batch], torch.Tensor],
    indices: NDArray[np.integer] | None = None,
    batch_size: int = BATCH_SIZE,
) -> NDArray[np.float32]:
    """``method(batch)`` (a bound method of ``model``, e.g. ``model.embed``) over ``indices``, in eval mode."""
    n = source_length(source)
    indices = np.arange(n, dtype=np.int64) if indices is None else np.asarray(indices, dtype=np.int64)
    parts = batched_outputs(model, source, indices, lambda batch: method(batch).float().cpu().numpy(), batch_size)
    if not parts:
        return np.zeros((0,), dtype=np.float32)
    return np.concatenate(parts).astype(np.float32)


def embeddings(
    model: torch.nn.Module, source: ArraySource, indices: NDArray[np.integer] | None = None, batch_size: int = 512
) -> NDArray[np.float32]:
    """The target's context vectors ``[N, D]`` (``model.embed``) of ``indices``."""
    method: Any = getattr(model, "embed", None)
    if method is None:
        raise ConfigError(f"model {type(model).__name__} has no embed(batch): embedding defenses need one")
    return model_outputs(model, source, method, indices, batch_size)


def social_attention(
    model: torch.nn.Module, source: ArraySource, indices: NDArray[np.integer] | None = None, batch_size: int = 512
) -> NDArray[np.float32]:
    """The target's attention weights over the agents ``[N, A]`` (``model.social_attention``, a
    :class:`~trajbackdoor.models.base.SocialAttention` model)."""
    if not isinstance(model, SocialAttention):
        raise ConfigError(
            f"model {type(model).__name__} has no social_attention(batch); the social-attention filter needs "
            "a model that exposes it (autobot-ego)"
        )
    return model_outputs(model, source, model.social_attention, indices, batch_size)


def present_positions(arrays: Mapping[str, NDArray]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Each agent's last observed position ``[N, A, 2]`` (target frame) and whether it has one ``[N, A]``.

    The target is at the origin at the present; a neighbour's last valid history frame stands in
    for the present when it was not observed then.
    """
    hist_xy = np.asarray(arrays["hist_xy"], dtype=np.float64)
    valid = np.asarray(arrays["hist_valid"], dtype=bool)
    h = valid.shape[-1]
    last = np.where(valid, np.arange(h), -1).max(axis=-1)  # [N, A]
    seen = last >= 0
    xy = np.take_along_axis(hist_xy, np.maximum(last, 0)[..., None, None].repeat(2, -1), axis=2)[:, :, 0]
    return np.where(seen[..., None], xy, 0.0), seen
