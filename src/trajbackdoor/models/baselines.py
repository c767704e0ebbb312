"""Constant velocity: the target keeps the velocity of its last two valid history frames.

It sits behind the same interface as the learned models (``forward`` -> :class:`Prediction`,
``embed``), so every metric, attack and defense can run on it unchanged; it has no parameters and
``trainable`` is False.
"""

from __future__ import annotations

import torch
from torch import nn

from trajbackdoor.core.errors import ConfigError, ModelError
from trajbackdoor.models.base import Batch, Prediction, register_model


class ConstantVelocity(nn.Module):
    """p(t) = p_last + v (t - t_last), v from the last two valid frames of the target (0 with one frame)."""

    trainable = False

    def __init__(self, history_frames: int = 5, future_frames: int = 12, modes: int = 1, scale_m: float = 1.0):
        super().__init__()
        if history_frames < 1 or future_frames < 1 or modes < 1 or scale_m <= 0.0:
            raise ConfigError(
                f"constant velocity: history_frames={history_frames}, future_frames={future_frames}, "
                f"modes={modes}, scale_m={scale_m} must all be positive"
            )
        self.history_frames = history_frames
        self.future_frames = future_frames
        self.modes = modes
        self.scale_m = scale_m

    def _last_two(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Last valid position [B, 2], velocity per frame [B, 2] and the last valid frame index [B]."""
        xy, valid = batch.hist_xy[:, 0].float(), batch.hist_valid[:, 0].bool()  # [B, H, 2], [B, H]
        if xy.dim() != 3 or xy.shape[1] != self.history_frames or valid.shape != xy.shape[:2]:
            raise ModelError(
                f"batch hist_xy has shape {tuple(batch.hist_xy.shape)}; constant velocity was built for "
                f"history_frames={self.history_frames}"
            )
        if not bool(valid.any(-1).all()):
            raise ModelError("batch hist_valid: a sample's target has no valid history frame")
        frames = torch.arange(self.history_frames, device=xy.device)
        masked = torch.where(valid, frames, -1)
        last = masked.max(-1).values  # [B]
        before = torch.where(valid & (frames < last[:, None]), frames, -1).max(-1).values
        p_last = xy.gather(1, last[:, None, None].expand(-1, 1, 2)).squeeze(1)
        p_before = xy.gather(1, before.clamp_min(0)[:, None, None].expand(-1, 1, 2)).squeeze(1)
        gap = (last - before).clamp_min(1).to(xy.dtype)[:, None]
        velocity = torch.where((before >= 0)[:, None], (p_last - p_before) / gap, 0.0)
        if not bool(torch.isfinite(p_last).all() and torch.isfinite(velocity).all()):
            raise ModelError("batch hist_xy: non-finite value at a valid frame of the target")
        return p_last, velocity, last

    def forward(self, batch: Batch) -> Prediction:
        p_last, velocity, last = self._last_two(batch)
        steps = torch.arange(1, self.future_frames + 1, device=p_last.device, dtype=p_last.dtype)
        ahead = steps[None] + (self.history_frames - 1 - last)[:, None].to(p_last.dtype)  # [B, T] frames
        xy = p_last[:, None] + ahead[..., None] * velocity[:, None]  # [B, T, 2]
        b = xy.shape[0]
        xy = xy[:, None].expand(b, self.modes, self.future_frames, 2)
        scale = torch.full_like(xy, self.scale_m) * steps[None, None, :, None]
        probs = torch.full((b, self.modes), 1.0 / self.modes, dtype=xy.dtype, device=xy.device)
        return Prediction(xy=xy, scale=scale, probs=probs)

    def embed(self, batch: Batch) -> torch.Tensor:
        """The target's context vector [B, 4]: last valid position and velocity (m per frame)."""
        p_last, velocity, _ = self._last_two(batch)
        return torch.cat([p_last, velocity], dim=-1)


@register_model(
    "constant-velocity", description="constant velocity of the target's last two observed frames (nothing to train)"
)
def build_constant_velocity(
    history_frames: int = 5, future_frames: int = 12, modes: int = 1, scale_m: float = 1.0, **_: object
) -> ConstantVelocity:
    """Constant velocity; further keywords (dataset shapes a caller passes to every model) are ignored."""
    return ConstantVelocity(history_frames, future_frames, modes, scale_m)
