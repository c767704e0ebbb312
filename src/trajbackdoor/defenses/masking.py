"""Training-side defense: masking noise on the training batches (paper section "Masking").

Three kinds, registered by name in :data:`NOISES` (``trajbackdoor train --noise NAME``):

- ``drop-past``: keep only the present position of every agent (the whole past is masked);
- ``mask-half-past``: for every agent, mask a random half of its past points (the present, which
  anchors the target frame, is kept; with H = 5 that is 2 of the 4 past points);
- ``mask-agents``: remove each non-target agent with probability 0.75 (history, future and type).

Masked points get ``valid = False`` and zero coordinates, which is exactly what padding looks like,
so a model cannot tell masked from unobserved. The noise is applied to training batches only
(:class:`trajbackdoor.training.trainer.TrajectoryModule`), never to validation, evaluation or prediction.
Randomness comes from an explicit ``torch.Generator`` so a run (and its resume) is reproducible.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import torch

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.data.dataset import AGENT_PADDING
from trajbackdoor.models.base import Batch

#: Probability that ``mask-agents`` removes a non-target agent.
MASK_AGENT_PROBABILITY = 0.75

NoiseFn = Callable[[Batch, torch.Generator], Batch]


def _mask_history(batch: Batch, keep: torch.Tensor) -> Batch:
    """Keep history points where ``keep [B, A, H]`` is True (and they were observed)."""
    keep = keep.to(batch.hist_valid.device)
    valid = batch.hist_valid & keep
    return replace(batch, hist_valid=valid, hist_xy=batch.hist_xy * valid[..., None])


def drop_past(batch: Batch, generator: torch.Generator) -> Batch:
    """Only the present position of every agent survives."""
    keep = torch.zeros_like(batch.hist_valid, device="cpu")
    keep[..., -1] = True
    return _mask_history(batch, keep)


def mask_half_past(batch: Batch, generator: torch.Generator) -> Batch:
    """Per agent, a random half (rounded down) of the past points is masked; the present is kept."""
    b, a, h = batch.hist_valid.shape
    n_past = h - 1
    scores = torch.rand((b, a, n_past), generator=generator)
    ranks = scores.argsort(dim=-1).argsort(dim=-1)  # a random permutation rank of each past point
    keep_past = ranks >= n_past // 2
    keep = torch.cat([keep_past, torch.ones((b, a, 1), dtype=torch.bool)], dim=-1)
    return _mask_history(batch, keep)


def mask_agents(batch: Batch, generator: torch.Generator) -> Batch:
    """Each non-target agent is removed with probability :data:`MASK_AGENT_PROBABILITY`."""
    b, a = batch.agent_type.shape
    removed = torch.rand((b, a), generator=generator) < MASK_AGENT_PROBABILITY
    removed[:, 0] = False  # slot 0 is the target
    keep = (~removed).to(batch.hist_valid.device)
    hist_valid = batch.hist_valid & keep[..., None]
    fut_valid = batch.fut_valid & keep[..., None]
    return replace(
        batch,
        hist_valid=hist_valid,
        hist_xy=batch.hist_xy * hist_valid[..., None],
        fut_valid=fut_valid,
        fut_xy=batch.fut_xy * fut_valid[..., None],
        agent_type=torch.where(keep, batch.agent_type, torch.full_like(batch.agent_type, AGENT_PADDING)),
    )


#: name -> noise function (batch, generator) -> noised copy of the batch.
NOISES: dict[str, NoiseFn] = {
    "drop-past": drop_past,
    "mask-half-past": mask_half_past,
    "mask-agents": mask_agents,
}


def noise_by_name(name: str) -> NoiseFn | None:
    """The noise function registered as ``name``; ``"none"`` gives ``None``."""
    if name == "none":
        return None
    if name not in NOISES:
        raise ConfigError(f"unknown noise {name!r}; choose one of {['none', *NOISES]}")
    return NOISES[name]
