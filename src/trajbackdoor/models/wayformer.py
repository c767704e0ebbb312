"""Wayformer (Nayakanti et al., "Wayformer: Motion Forecasting via Simple & Efficient Attention Networks",
arXiv 2207.05844), written for this project behind the same interface as AutoBot-Ego.

Early fusion: every input becomes a token of one set, projected to d by a small MLP of its modality:

* agent tokens, one per (agent, history frame): the (x, y) in the target frame, and with
  ``agent_features="kinematics"`` also the step since the previous valid frame (a velocity in metres
  per frame, whose direction is the heading: the Batch carries neither yaw nor size) and the agent
  type one-hot; plus a learned time encoding of the frame and a modality encoding (target or
  neighbour). Neighbours get no slot encoding, so the model is invariant to their order.
* lane tokens: with ``lane_tokens="polylines"`` one per lane segment: an MLP over its points'
  (x, y, cos yaw, sin yaw, valid) concatenated in driving order (a per-point MLP max-pooled over the
  points, PointNet style, kept [B, L, P, d] activations and was most of a training step on this
  CPU); with ``"points"`` one per lane point through a per-point MLP (the paper's roadgraph
  segments are short point pairs); plus the lane modality encoding.

Scene encoder (latent query attention): ``latents`` learned queries cross-attend to the tokens
(padding masked), then ``encoder_layers`` self-attention layers over the latents, so the cost grows
with tokens x latents instead of tokens squared. Decoder: one learned query per mode; ``decoder_layers``
layers of self-attention over the modes, cross-attention to the latents and a feed-forward. Head, per
mode: an MLP to the whole trajectory's per-step mean, scale and correlation (AutoBot's
parametrisation: softplus + 0.01, 0.9 tanh) and a linear mode logit; the positions are the head's
outputs times ``xy_scale_m`` (10 m: with 1, after 60 steps of batch 64 on the demo data minADE_5 was
19.8 m against 6.4 m). Pre-norm layers throughout.

Loss (``loss``): ``autobot`` (the project's family, :func:`trajbackdoor.models.losses.autobot_loss`)
or ``closest`` (the paper's: NLL of the mode closest to the truth by ADE, hard assignment, plus the
cross-entropy of classifying that mode).

Invalid inputs (``*_valid`` False) are zeroed and masked out of every attention, so padding never
changes the output. The attention kernel and the dropout are AutoBot's (:func:`attend`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from trajbackdoor.core.errors import ConfigError, ModelError
from trajbackdoor.models import presets
from trajbackdoor.models.base import Batch, Prediction, checked_masks, register_model
from trajbackdoor.models.layers import attend, fast_dropout, lane_features
from trajbackdoor.models.losses import NLL_FAMILIES, autobot_loss, checked_target_future, displacement, nll_per_mode

AGENT_FEATURES = ("xy", "kinematics")
LANE_TOKENS = ("polylines", "points")
LOSSES = ("autobot", "closest")
#: agent_type values with a one-hot column (trajbackdoor.data.dataset.AGENT_TYPES); padding -1 gets none.
N_AGENT_TYPES = 4


@dataclass(frozen=True)
class WayformerConfig:
    """Data shapes, sizes, input features and loss of a Wayformer."""

    history_frames: int = 5
    future_frames: int = 12
    max_agents: int = 8
    max_lanes: int = 64
    lane_points: int = 20
    modes: int = 5
    d_model: int = 64
    heads: int = 4
    latents: int = 32
    encoder_layers: int = 1
    decoder_layers: int = 2
    ff: int = 256
    dropout: float = 0.1
    agent_features: str = "kinematics"
    lane_tokens: str = "polylines"
    loss: str = "autobot"
    #: the head's positions are multiplied by this (metres): futures span tens of metres, and a head
    #: of unit-scale outputs took many steps to reach them
    xy_scale_m: float = 10.0
    nll: str = "laplace"
    entropy_weight: float = 40.0
    kl_weight: float = 20.0
    wta_weight: float = 100.0

    def __post_init__(self) -> None:
        positive = ("history_frames", "future_frames", "max_agents", "max_lanes", "lane_points", "modes")
        for name in (*positive, "d_model", "heads", "latents", "ff"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"Wayformer config {name} = {getattr(self, name)}: must be >= 1")
        for name in ("encoder_layers", "decoder_layers"):
            if int(getattr(self, name)) < 0:
                raise ConfigError(f"Wayformer config {name} = {getattr(self, name)}: must be >= 0")
        if self.d_model % self.heads:
            raise ConfigError(f"Wayformer config d_model = {self.d_model} is not divisible by heads = {self.heads}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"Wayformer config dropout = {self.dropout}: must be in [0, 1)")
        if not self.xy_scale_m > 0.0:
            raise ConfigError(f"Wayformer config xy_scale_m = {self.xy_scale_m}: must be > 0")
        for name, allowed in (
            ("agent_features", AGENT_FEATURES),
            ("lane_tokens", LANE_TOKENS),
            ("loss", LOSSES),
            ("nll", NLL_FAMILIES),
        ):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"Wayformer config {name} = {getattr(self, name)!r}: choose one of {allowed}")

    @property
    def agent_feature_count(self) -> int:
        return 2 if self.agent_features == "xy" else 5 + N_AGENT_TYPES  # xy, step xy, step length, type


# ------------------------------------------------------------------------------------ layers


def _mlp(n_in: int, d: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, d), nn.ReLU(), nn.Linear(d, d))


class AttentionLayer(nn.Module):
    """Pre-norm layer: [self-attention] + [cross-attention to a memory] + feed-forward, each residual."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float, self_attention: bool, cross_attention: bool):
        super().__init__()
        self.p = dropout
        self.self_norm = nn.LayerNorm(d) if self_attention else None
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout) if self_attention else None
        self.cross_norm = nn.LayerNorm(d) if cross_attention else None
        self.memory_norm = nn.LayerNorm(d) if cross_attention else None
        self.cross_attn = nn.MultiheadAttention(d, heads, dropout=dropout) if cross_attention else None
        self.ff_norm = nn.LayerNorm(d)
        self.linear1 = nn.Linear(d, ff)
        self.linear2 = nn.Linear(ff, d)

    def _drop(self, x: torch.Tensor) -> torch.Tensor:
        return fast_dropout(x, self.p, self.training)

    def forward(
        self, x: torch.Tensor, memory: torch.Tensor | None = None, memory_valid: torch.Tensor | None = None
    ) -> torch.Tensor:
        """x [N, S, d]; memory [N, M, d] with memory_valid [N, M] (no row all False) -> [N, S, d]."""
        if self.self_attn is not None and self.self_norm is not None:
            q = self.self_norm(x)
            x = x + self._drop(attend(self.self_attn, q, q, None, True))
        if self.cross_attn is not None and self.cross_norm is not None and self.memory_norm is not None:
            if memory is None:
                raise ModelError("Wayformer cross-attention layer called without a memory")
            x = x + self._drop(
                attend(self.cross_attn, self.cross_norm(x), self.memory_norm(memory), memory_valid, True)
            )
        hidden = self._drop(F.relu(self.linear1(self.ff_norm(x))))
        return x + self._drop(self.linear2(hidden))


# ------------------------------------------------------------------------------------ the model


class Wayformer(nn.Module):
    """Wayformer behind the uniform interface: ``forward(batch) -> Prediction``, ``embed``, ``loss``."""

    trainable = True

    def __init__(self, config: WayformerConfig):
        super().__init__()
        self.config = config
        c = config
        d = c.d_model
        self.agent_embed = _mlp(c.agent_feature_count, d)
        # polylines: one MLP over the segment's concatenated points (x, y, cos yaw, sin yaw, valid);
        # points: one MLP per point (x, y, cos yaw, sin yaw)
        self.lane_embed = _mlp(c.lane_points * 5 if c.lane_tokens == "polylines" else 4, d)
        # learned encodings: the history frame of an agent token; modality 0 target, 1 neighbour, 2 lane
        self.time_encoding = nn.Parameter(torch.randn(c.history_frames, d) * 0.02)
        self.modality_encoding = nn.Parameter(torch.randn(3, d) * 0.02)
        self.latent_queries = nn.Parameter(torch.randn(c.latents, d) / math.sqrt(d))
        self.fuse = AttentionLayer(d, c.heads, c.ff, c.dropout, self_attention=False, cross_attention=True)
        self.encoder = nn.ModuleList(
            [AttentionLayer(d, c.heads, c.ff, c.dropout, True, False) for _ in range(c.encoder_layers)]
        )
        self.encoder_norm = nn.LayerNorm(d)
        self.mode_queries = nn.Parameter(torch.randn(c.modes, d) / math.sqrt(d))
        self.decoder = nn.ModuleList(
            [AttentionLayer(d, c.heads, c.ff, c.dropout, True, True) for _ in range(c.decoder_layers)]
        )
        self.decoder_norm = nn.LayerNorm(d)
        self.output_head = nn.Sequential(
            nn.Linear(d, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU(), nn.Linear(d, c.future_frames * 5)
        )
        self.mode_head = nn.Linear(d, 1)

    # ------------------------------------------------------------------ interface

    def forward(self, batch: Batch) -> Prediction:
        c = self.config
        latents = self._encode(*self._checked_inputs(batch))  # [B, Q, d]
        b = latents.shape[0]
        x = self.mode_queries[None].expand(b, -1, -1)
        for layer in self.decoder:
            x = layer(x, latents, None)
        x = self.decoder_norm(x)  # [B, K, d]
        out = self.output_head(x).view(b, c.modes, c.future_frames, 5)
        logits = self.mode_head(x).squeeze(-1)
        return Prediction(
            xy=out[..., :2] * c.xy_scale_m,
            scale=F.softplus(out[..., 2:4]) + 0.01,
            probs=torch.softmax(logits, dim=-1),
            rho=0.9 * torch.tanh(out[..., 4]),
        )

    def embed(self, batch: Batch) -> torch.Tensor:
        """The scene's context vector [B, d]: the mean of the encoded latents (they summarise the target's scene)."""
        return self._encode(*self._checked_inputs(batch)).mean(1)

    def loss(self, prediction: Prediction, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        c = self.config
        if c.loss == "closest":
            return closest_mode_loss(prediction, batch, nll=c.nll)
        return autobot_loss(
            prediction,
            batch,
            nll=c.nll,
            entropy_weight=c.entropy_weight,
            kl_weight=c.kl_weight,
            wta_weight=c.wta_weight,
        )

    def prunable_layer(self) -> tuple[nn.Linear, nn.Linear]:
        """The (input, output) linear layers around the ReLU units of the encoder's last layer (fine-pruning)."""
        last: AttentionLayer = self.encoder[-1] if len(self.encoder) else self.fuse  # type: ignore[assignment]
        return last.linear1, last.linear2

    # ------------------------------------------------------------------ internals

    def _tokens(
        self,
        hist_xy: torch.Tensor,
        hist_valid: torch.Tensor,
        agent_type: torch.Tensor,
        lane_xy: torch.Tensor,
        lane_valid: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The fused token set [B, N, d] and its validity [B, N] (agent tokens first, then lanes)."""
        c = self.config
        b, a, h, _ = hist_xy.shape
        features = hist_xy
        if c.agent_features == "kinematics":
            # the step from the previous frame where both are valid (0 at the first), metres per frame
            step_valid = hist_valid[:, :, 1:] & hist_valid[:, :, :-1]
            step = torch.where(step_valid[..., None], hist_xy[:, :, 1:] - hist_xy[:, :, :-1], 0.0)
            step_m = torch.cat([torch.zeros_like(step[:, :, :1]), step], dim=2)  # [B, A, H, 2]
            one_hot = (agent_type[..., None] == torch.arange(N_AGENT_TYPES, device=hist_xy.device)).float()
            features = torch.cat(
                [hist_xy, step_m, step_m.norm(dim=-1, keepdim=True), one_hot[:, :, None].expand(b, a, h, -1)], dim=-1
            )
            features = torch.where(hist_valid[..., None], features, 0.0)
        agent = self.agent_embed(features) + self.time_encoding  # [B, A, H, d]
        modality = torch.ones(a, dtype=torch.long, device=hist_xy.device)
        modality[0] = 0
        agent = (agent + self.modality_encoding[modality][None, :, None]).reshape(b, a * h, -1)

        points = lane_features(lane_xy, lane_valid)  # [B, L, P, 3]
        yaw = points[..., 2]
        point_features = torch.stack([points[..., 0], points[..., 1], torch.cos(yaw), torch.sin(yaw)], dim=-1)
        point_features = torch.where(lane_valid[..., None], point_features, 0.0)
        if c.lane_tokens == "polylines":
            flags = lane_valid[..., None].to(point_features.dtype)
            lane = self.lane_embed(torch.cat([point_features, flags], dim=-1).flatten(2))  # [B, L, d]
            lane_token_valid = lane_valid.any(-1)
        else:
            lane = self.lane_embed(point_features).flatten(1, 2)  # [B, L * P, d]
            lane_token_valid = lane_valid.flatten(1)
        lane = lane + self.modality_encoding[2]
        tokens = torch.cat([agent, lane], dim=1)
        valid = torch.cat([hist_valid.reshape(b, a * h), lane_token_valid], dim=1)
        return tokens, valid

    def _encode(
        self,
        hist_xy: torch.Tensor,
        hist_valid: torch.Tensor,
        agent_type: torch.Tensor,
        lane_xy: torch.Tensor,
        lane_valid: torch.Tensor,
    ) -> torch.Tensor:
        """The encoded latents [B, Q, d]."""
        tokens, valid = self._tokens(hist_xy, hist_valid, agent_type, lane_xy, lane_valid)
        x = self.latent_queries[None].expand(tokens.shape[0], -1, -1)
        x = self.fuse(x, tokens, valid)  # the target's present token is always valid: no row all masked
        for layer in self.encoder:
            x = layer(x)
        return self.encoder_norm(x)

    def _checked_inputs(
        self, batch: Batch
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Shape and value checks with a clear :class:`ModelError`; invalid entries zeroed."""
        c = self.config
        expected = {
            "hist_xy": (c.max_agents, c.history_frames, 2),
            "hist_valid": (c.max_agents, c.history_frames),
            "agent_type": (c.max_agents,),
            "lane_xy": (c.max_lanes, c.lane_points, 2),
            "lane_valid": (c.max_lanes, c.lane_points),
        }
        hist_valid, lane_valid = checked_masks(batch, expected, c, "Wayformer")
        hist_xy = torch.where(hist_valid[..., None], batch.hist_xy.float(), 0.0)
        lane_xy = torch.where(lane_valid[..., None], batch.lane_xy.float(), 0.0)
        for name, tensor in (("hist_xy", hist_xy), ("lane_xy", lane_xy)):
            finite = torch.isfinite(tensor).flatten(1).all(-1)
            if not bool(finite.all()):
                raise ModelError(
                    f"batch {name}: non-finite value at a valid entry of sample {int((~finite).nonzero()[0, 0])}"
                )
        agent_type = batch.agent_type.long()
        return hist_xy, hist_valid, agent_type, lane_xy, lane_valid


def closest_mode_loss(
    prediction: Prediction, batch: Batch, *, nll: str = "laplace"
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The Wayformer paper's loss: NLL of the mode closest to the truth (by ADE) + cross-entropy of picking it.

    Parts ``nll`` and ``classification`` sum to the total; samples without a valid future step count zero.
    """
    future_xy, future_valid = checked_target_future(prediction, batch)
    with torch.no_grad():
        ade, _ = displacement(prediction, future_xy, future_valid)
        closest = ade.argmin(-1)  # [B]
    has_future = future_valid.any(-1).float()
    nll_bk = nll_per_mode(prediction, future_xy, future_valid, nll)
    nll_term = (nll_bk.gather(1, closest[:, None]).squeeze(1) * has_future).mean()
    log_probs = torch.log(prediction.probs.float().clamp_min(1e-12))
    ce = -log_probs.gather(1, closest[:, None]).squeeze(1)
    classification = (ce * has_future).mean()
    return nll_term + classification, {"nll": nll_term, "classification": classification}


@register_model(
    "wayformer",
    description="Wayformer (Nayakanti et al., ICRA 2023): early fusion, latent-query encoder, mode-query decoder",
    presets=presets.WAYFORMER_PRESETS,
)
def build_wayformer(
    preset: str = "small",
    *,
    modes: int = 5,
    history_frames: int | None = None,
    future_frames: int | None = None,
    max_agents: int | None = None,
    max_lanes: int | None = None,
    lane_points: int | None = None,
    **overrides: Any,
) -> Wayformer:
    """A Wayformer of a preset (``paper`` or ``small``); data shapes left None come from the preset.

    Other keywords override :class:`WayformerConfig` fields (``d_model``, ``agent_features``, ``loss``, ...).
    """
    shapes = dict(
        zip(presets.SHAPE_NAMES, (history_frames, future_frames, max_agents, max_lanes, lane_points), strict=True)
    )
    values = presets.config_values(
        "Wayformer", asdict(WayformerConfig()), presets.wayformer_preset(preset), shapes, overrides
    )
    values.update(modes=modes)
    return Wayformer(WayformerConfig(**values))
