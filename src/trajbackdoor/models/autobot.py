"""AutoBot-Ego (Girgis et al., ICLR 2022), as docs/method.md, "Model and metrics", describes it.

Encoder: the (x, y) of the target and its neighbours, embedded by one linear layer, go through
``encoder_blocks`` blocks of a temporal transformer layer (over the history frames of each agent,
sinusoidal position encoding added before it) and a social one (over the agents of each frame).
Map encoder: every lane segment becomes one vector by an attention whose query is the target's
present encoding and whose keys are the segment's points (x, y, yaw), then LayerNorm, a residual MLP
and LayerNorm. Decoder: per mode a learned sequence of ``future_frames`` queries goes through
``decoder_layers`` transformer decoder layers (causal self-attention, cross-attention to the target's
encoded history), with a residual attention to the lane vectors before the second layer, and an MLP
head gives mean, scale and correlation per step. Mode probabilities: learned per-mode seeds attend
to the target's history, then (residually) to the lanes, then a linear layer and a softmax.

Two execution paths share one set of parameters (identical ``state_dict`` keys), chosen by
``fast``:

* plain: what the reference does: sequence-first ``nn.MultiheadAttention`` with attention weights
  materialised, contexts repeated per mode, every lane point embedded to d dimensions, fp32, eager.
* fast: batch-first fused ``scaled_dot_product_attention``; modes folded into the query length so
  keys and values are projected once per sample; the last social layer only computes the target's
  row (the only one used afterwards); and the point-embedding, key and value projections of the map
  attention are folded algebraically. The map attention has a single query per segment and both the
  point embedding and the key/value projections are linear, so the scores are a dot product of the
  3 raw point features with a per-sample, per-head 3-vector, and the output is the value projection
  of the attention-weighted mean of the raw features: the same function of the same parameters, at
  a few hundredths of the cost (this attention over 100 x 40 points dominates the plain path).
  In training, dropout masks come from 16 random bits per element instead of ``bernoulli_``, a
  short-row softmax replaces ATen's over the few keys of the temporal/social/decoder attentions,
  and the first decoder self-attention (over learned queries, identical for every sample) is
  computed once per batch (only its dropout is per sample). bf16 over the transformer layers
  (inputs, the map fold and the output heads stay fp32: positions are tens of metres).
  Per-batch overhead on CPU shaped the rest: masks are float 0/1 tensors
  (ops reading a bool tensor, ``masked_fill`` and ``where``, run many times slower than a float product),
  the temporal layers run on the agent slots present at some frame only (padding is half the slots
  of SUMO data), a single query per row (the target's in the last social layer, the mode seeds)
  attends by broadcast products instead of thousands of one-row GEMMs, and the map scores are one
  GEMM per sample. With one mode the mode branch (seeds, their two attentions, the mode head) is
  skipped: its softmax is 1 whatever the logit and its gradient exactly 0.
  ``torch.compile`` is off: on this CPU it compiled for minutes and ran slower (bench/README.md).

Invalid inputs (``*_valid`` False) are zeroed and masked, so padding never changes the output.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from trajbackdoor.core.errors import ConfigError, ModelError
from trajbackdoor.models import presets
from trajbackdoor.models.base import Batch, Prediction, checked_masks, register_model
from trajbackdoor.models.layers import (
    DecoderLayer,
    EncoderLayer,
    _drop,
    attend,
    cross_attend,
    keep_mask,
    lane_channels,
    lane_features,
    sinusoidal_encoding,
)
from trajbackdoor.models.losses import NLL_FAMILIES, autobot_loss


@dataclass(frozen=True)
class AutoBotConfig:
    """Data shapes, sizes, loss weights and the execution path of an AutoBot-Ego model."""

    history_frames: int = 5
    future_frames: int = 12
    max_agents: int = 8
    max_lanes: int = 64
    lane_points: int = 20
    modes: int = 5
    d_model: int = 128
    heads: int = 16
    map_heads: int = 8
    encoder_blocks: int = 2
    decoder_layers: int = 2
    ff: int = 384
    dropout: float = 0.1
    nll: str = "laplace"
    entropy_weight: float = 40.0
    kl_weight: float = 20.0
    wta_weight: float = 100.0
    fast: bool = True
    bf16: bool = True  # only used on the fast path
    compile: bool = False  # torch.compile of the fast path's core: measured slower on this CPU, off by default

    def __post_init__(self) -> None:
        positive = ("history_frames", "future_frames", "max_agents", "max_lanes", "lane_points", "modes")
        for name in (*positive, "d_model", "heads", "map_heads", "encoder_blocks", "ff"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"AutoBot config {name} = {getattr(self, name)}: must be >= 1")
        if self.decoder_layers < 2:
            raise ConfigError(f"AutoBot config decoder_layers = {self.decoder_layers}: the map attention needs >= 2")
        for name in ("heads", "map_heads"):
            if self.d_model % int(getattr(self, name)):
                raise ConfigError(f"AutoBot config d_model = {self.d_model} is not divisible by {name}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"AutoBot config dropout = {self.dropout}: must be in [0, 1)")
        if self.nll not in NLL_FAMILIES:
            raise ConfigError(f"AutoBot config nll = {self.nll!r}: choose one of {NLL_FAMILIES}")


# ------------------------------------------------------------------------------------ the model


class MapEncoder(nn.Module):
    """One vector per lane segment: attention of the target's encoding over the segment's points."""

    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        self.point_embed = nn.Linear(3, d)
        self.attn = nn.MultiheadAttention(d, heads, dropout=dropout)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Dropout(dropout), nn.Linear(d, d))

    def forward(self, query: torch.Tensor, points: torch.Tensor, point_valid: torch.Tensor, fast: bool) -> torch.Tensor:
        """query [B, d] -> [B, L, d].

        Plain: points [B, L, P, 3], point_valid [B, L, P] bool. Fast: points channel-first [B, 3, L, P]
        (:func:`lane_channels`), point_valid [B, L, P] float 0/1. No segment without a valid point.
        """
        if fast:
            seg = self._folded_attention(query, points, point_valid)
        else:
            b, lanes, n_points, _ = points.shape
            d = query.shape[-1]
            keys = self.point_embed(points).view(b * lanes, n_points, d)
            queries = query[:, None, None, :].expand(b, lanes, 1, d).reshape(b * lanes, 1, d)
            seg = attend(self.attn, queries, keys, point_valid.view(b * lanes, n_points), False).view(b, lanes, d)
        seg = self.norm1(seg)
        if not fast:
            return self.norm2(seg + self.mlp(seg))
        linear1, _, dropout, linear2 = self.mlp
        hidden = _drop(dropout, F.relu(linear1(seg)), True)  # type: ignore[arg-type]
        return self.norm2(seg + linear2(hidden))

    def _folded_attention(self, query: torch.Tensor, channels: torch.Tensor, point_valid: torch.Tensor) -> torch.Tensor:
        """The same attention, with point embedding, key and value projections folded (see module doc).

        channels [B, 3, L, P], point_valid [B, L, P] float. The scores are one GEMM per sample
        ([h, 3] @ [3, L*P]) rather than one per segment.
        """
        d = query.shape[-1]
        h = self.attn.num_heads
        hd = d // h
        b, _, lanes, n_points = channels.shape
        weight, in_bias = self.attn.in_proj_weight, self.attn.in_proj_bias
        bias_v = in_bias[2 * d :]
        w_embed, b_embed = self.point_embed.weight, self.point_embed.bias  # [d, 3], [d]
        q = F.linear(query, weight[:d], in_bias[:d]).view(-1, h, hd)  # [B, h, hd]
        key_map = (weight[d : 2 * d] @ w_embed).view(h, hd, 3)
        # The key bias and the embedding bias only add a per-(sample, head) constant to the scores.
        direction = torch.einsum("bhi,hic->bhc", q, key_map) / math.sqrt(hd)  # [B, h, 3]
        # 0 where valid, -3e38 where not: exp underflows to exactly 0, as with -inf (no row is all masked)
        mask_bias = point_valid.mul(3.0e38).sub_(3.0e38).view(b, 1, lanes * n_points)
        scores = torch.baddbmm(mask_bias, direction, channels.view(b, 3, lanes * n_points))  # [B, h, L*P]
        weights = torch.softmax(scores.view(b, h, lanes, n_points), dim=-1)  # ATen's kernel: faster over 20 keys
        if self.training and self.attn.dropout > 0.0:
            p = self.attn.dropout
            weights = weights * keep_mask(weights, p, 1.0 / (1.0 - p))
        # Per head the attention-weighted mean of each raw channel, and the weight total (1 without
        # dropout): head i's output = value_map[i] @ mean[i] + value_bias[i] * total[i]. One product
        # per segment, [h, P] @ [P, 4] (a ones channel gives the total): measured faster than
        # broadcast products and sums over [B, h, L, P].
        ones = torch.ones_like(channels[:, :1])
        points = torch.cat([channels, ones], dim=1).permute(0, 2, 3, 1).reshape(b * lanes, n_points, 4)
        per_segment = weights.transpose(1, 2).reshape(b * lanes, h, n_points)
        features = torch.bmm(per_segment, points).view(b, lanes, 4 * h)
        value_map = (weight[2 * d :] @ w_embed).view(h, hd, 3)
        value_bias = F.linear(b_embed, weight[2 * d :], bias=bias_v).view(h, hd, 1)
        per_head = torch.block_diag(*torch.cat([value_map, value_bias], dim=-1).unbind(0))  # [d, 4h]
        combined = self.attn.out_proj.weight @ per_head  # [d, 4h]: with the output projection, one linear map
        return F.linear(features, combined, self.attn.out_proj.bias)


class AutoBotEgo(nn.Module):
    """AutoBot-Ego behind the uniform interface: ``forward(batch) -> Prediction``, ``embed``, ``loss``."""

    trainable = True
    position_encoding: torch.Tensor

    def __init__(self, config: AutoBotConfig):
        super().__init__()
        self.config = config
        c = config
        d = c.d_model
        self.agent_embed = nn.Linear(2, d)
        self.register_buffer("position_encoding", sinusoidal_encoding(c.history_frames, d), persistent=False)
        self.temporal = nn.ModuleList([EncoderLayer(d, c.heads, c.ff, c.dropout) for _ in range(c.encoder_blocks)])
        self.social = nn.ModuleList([EncoderLayer(d, c.heads, c.ff, c.dropout) for _ in range(c.encoder_blocks)])
        self.map_encoder = MapEncoder(d, c.map_heads, c.dropout)
        self.queries = nn.Parameter(torch.randn(c.modes, c.future_frames, d) / math.sqrt(d))
        self.decoder = nn.ModuleList([DecoderLayer(d, c.heads, c.ff, c.dropout) for _ in range(c.decoder_layers)])
        self.map_attn = nn.MultiheadAttention(d, c.heads, dropout=c.dropout)
        self.output_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 5))
        self.mode_seeds = nn.Parameter(torch.randn(c.modes, d) / math.sqrt(d))
        self.mode_attn = nn.MultiheadAttention(d, c.heads, dropout=c.dropout)
        self.mode_map_attn = nn.MultiheadAttention(d, c.heads, dropout=c.dropout)
        self.mode_head = nn.Linear(d, 1)
        self._core: Callable[..., tuple[torch.Tensor, ...]] = self._forward_tensors
        if c.fast and c.compile:
            self._core = torch.compile(self._forward_tensors, dynamic=False)

    # ------------------------------------------------------------------ interface

    def forward(self, batch: Batch) -> Prediction:
        hist_xy, hist_valid, lane_xy, lane_valid = self._checked_inputs(batch)
        xy, scale, rho, probs = self._core(hist_xy, hist_valid, lane_xy, lane_valid)
        return Prediction(xy=xy, scale=scale, probs=probs, rho=rho)

    def embed(self, batch: Batch) -> torch.Tensor:
        """The target's context vector [B, d]: its encoding at the present frame."""
        hist_xy, hist_valid, _, _ = self._checked_inputs(batch)
        return self._encode_agents(hist_xy, hist_valid)[:, -1].float()

    def loss(self, prediction: Prediction, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        c = self.config
        return autobot_loss(
            prediction,
            batch,
            nll=c.nll,
            entropy_weight=c.entropy_weight,
            kl_weight=c.kl_weight,
            wta_weight=c.wta_weight,
        )

    # ------------------------------------------------------------------ internals

    def _autocast(self, device: torch.device) -> torch.autocast:
        return torch.autocast(device.type, dtype=torch.bfloat16, enabled=self._low_precision)

    @property
    def _low_precision(self) -> bool:
        return self.config.fast and self.config.bf16

    @property
    def _body_dtype(self) -> torch.dtype:
        """Activations of the transformer layers: bf16 on the fast path (halves memory traffic)."""
        return torch.bfloat16 if self._low_precision else torch.float32

    def _forward_tensors(
        self, hist_xy: torch.Tensor, hist_valid: torch.Tensor, lane_xy: torch.Tensor, lane_valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        c = self.config
        fast = c.fast
        b = hist_xy.shape[0]
        history = self._encode_agents(hist_xy, hist_valid)  # [B, H, d], body dtype
        history_valid = hist_valid[:, 0]

        segment_valid = lane_valid.any(-1)  # [B, L]
        # An empty segment attends to its (zeroed) points so that nothing is NaN; it is masked below.
        if fast:
            lane_valid_f = lane_valid.view(torch.uint8).to(torch.float32)  # a bool's own conversion is slower
            points = lane_channels(lane_xy, lane_valid_f)
            point_valid = lane_valid_f + (1.0 - lane_valid_f.amax(-1, keepdim=True))
        else:
            points = lane_features(lane_xy, lane_valid)
            point_valid = lane_valid | ~segment_valid[..., None]
        has_map = segment_valid.any(-1)  # [B]
        segment_valid = segment_valid.clone()
        segment_valid[:, 0] |= ~has_map
        map_gate = has_map.to(self._body_dtype)[:, None, None]
        # The map fold works on raw coordinates: fp32.
        segments = self.map_encoder(history[:, -1].float(), points, point_valid, fast).to(self._body_dtype)

        with self._autocast(hist_xy.device):
            # [B, C, T, d] on the plain path; [1, C, T, d] (shared by the batch) on the fast one
            x = self.queries[None].to(self._body_dtype)
            if not fast:
                x = x.expand(b, -1, -1, -1)
            for index, layer in enumerate(self.decoder):
                if index == 1:
                    x = x + map_gate[..., None] * cross_attend(self.map_attn, x, segments, segment_valid, fast)
                x = layer(x, history, history_valid, fast)
        out = self.output_head(x.float())  # fp32: positions are tens of metres
        xy = out[..., :2]
        scale = F.softplus(out[..., 2:4]) + 0.01
        rho = 0.9 * torch.tanh(out[..., 4])
        if fast and c.modes == 1:
            # A softmax over one mode is 1 whatever its logit, and its gradient exactly 0: the mode
            # branch changes neither the output nor any parameter (Adam leaves a zero-gradient
            # parameter where it is), so the fast path skips it (measured: 7-21 % of a training step).
            return xy, scale, rho, xy.new_ones(b, 1)
        return xy, scale, rho, self._mode_probabilities(history, history_valid, segments, segment_valid, map_gate)

    def _mode_probabilities(
        self,
        history: torch.Tensor,
        history_valid: torch.Tensor,
        segments: torch.Tensor,
        segment_valid: torch.Tensor,
        map_gate: torch.Tensor,
    ) -> torch.Tensor:
        """Mode probabilities [B, C]: the learned mode seeds attend to the history, then to the lanes."""
        fast = self.config.fast
        with self._autocast(history.device):
            seeds = self.mode_seeds[None].to(self._body_dtype).expand(history.shape[0], -1, -1).contiguous()
            modes = attend(self.mode_attn, seeds, history, history_valid, fast)  # [B, C, d]
            modes = modes + map_gate * attend(self.mode_map_attn, modes, segments, segment_valid, fast)
        return torch.softmax(self.mode_head(modes.float()).squeeze(-1), dim=-1)

    def _encode_agents(self, hist_xy: torch.Tensor, hist_valid: torch.Tensor) -> torch.Tensor:
        """The target's encoded history [B, H, d] (in the body dtype)."""
        if self.config.fast:
            return self._encode_present_agents(hist_xy, hist_valid)
        x = self.agent_embed(hist_xy).to(self._body_dtype)  # fp32 on raw coordinates, then the body dtype
        with self._autocast(x.device):
            return self._encoder_layers(x, hist_valid)

    def _encode_present_agents(self, hist_xy: torch.Tensor, hist_valid: torch.Tensor) -> torch.Tensor:
        """The fast encoder: the temporal layers run on the agent slots present at some frame only.

        An absent slot (padding: about half of them in SUMO data) is a masked key of every social
        attention and never a query whose output is used, so its temporal encoding is never read:
        it is left at zero instead of computed. The same function at about half the temporal cost.
        """
        c = self.config
        b, a, h = hist_valid.shape
        d = c.d_model
        present = hist_valid.any(-1).reshape(b * a)
        # The present slots first, then absent ones up to a multiple of 32 rows: a new row count per
        # batch would make oneDNN build new bf16 GEMM kernels every batch (~10 ms each time).
        order = torch.argsort((~present).view(torch.uint8), stable=True)
        rows = order[: min(b * a, -(-int(present.sum()) // _ROW_BUCKET) * _ROW_BUCKET)]
        social_valid = hist_valid.transpose(1, 2).clone()  # [B, H, A]
        social_valid[:, :, 0] |= ~social_valid.any(-1)  # a frame where nobody is valid: the target slot
        social_valid = social_valid.reshape(b * h, a)
        # an absent slot taken to fill the bucket attends to its own (zeroed) frames, never read
        temporal_valid = (hist_valid | ~hist_valid.any(-1, keepdim=True)).reshape(b * a, h).index_select(0, rows)
        x = self.agent_embed(hist_xy.reshape(b * a, h, 2).index_select(0, rows)).to(self._body_dtype)
        with self._autocast(x.device):
            for index in range(c.encoder_blocks):
                x = self.temporal[index](x + self.position_encoding.to(x.dtype), temporal_valid, True)
                every = x.new_zeros(b * a, h, d).index_copy(0, rows, x)
                s = every.view(b, a, h, d).transpose(1, 2).reshape(b * h, a, d)
                if index == c.encoder_blocks - 1:
                    return self.social[index](s, social_valid, True, only_first=True).view(b, h, d)
                s = self.social[index](s, social_valid, True).view(b, h, a, d).transpose(1, 2)
                x = s.reshape(b * a, h, d).index_select(0, rows)
        raise AssertionError("unreachable: encoder_blocks >= 1")

    def _encoder_layers(self, x: torch.Tensor, hist_valid: torch.Tensor) -> torch.Tensor:
        c = self.config
        b, a, h, d = x.shape
        # Never a row without a valid key: an absent agent attends to its own (zeroed) frames, and a
        # frame where nobody is valid attends to the target slot; neither reaches the target's output.
        temporal_valid = (hist_valid | ~hist_valid.any(-1, keepdim=True)).reshape(b * a, h)
        social_valid = hist_valid.transpose(1, 2).clone()  # [B, H, A]
        social_valid[:, :, 0] |= ~social_valid.any(-1)
        social_valid = social_valid.reshape(b * h, a)
        for index in range(c.encoder_blocks):
            t = (x + self.position_encoding.to(x.dtype)).reshape(b * a, h, d)
            x = self.temporal[index](t, temporal_valid, c.fast).view(b, a, h, d)
            s = x.transpose(1, 2).reshape(b * h, a, d)
            last = index == c.encoder_blocks - 1
            if last and c.fast:
                return self.social[index](s, social_valid, True, only_first=True).view(b, h, d)
            x = self.social[index](s, social_valid, c.fast).view(b, h, a, d).transpose(1, 2)
        return x[:, 0]

    def _checked_inputs(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Shape and value checks with a clear :class:`ModelError`; invalid entries zeroed."""
        c = self.config
        expected = {
            "hist_xy": (c.max_agents, c.history_frames, 2),
            "hist_valid": (c.max_agents, c.history_frames),
            "lane_xy": (c.max_lanes, c.lane_points, 2),
            "lane_valid": (c.max_lanes, c.lane_points),
        }
        hist_valid, lane_valid = checked_masks(batch, expected, c)
        hist_xy = _zero_invalid(batch.hist_xy.float(), hist_valid, "hist_xy")
        lane_xy = _zero_invalid(batch.lane_xy.float(), lane_valid, "lane_xy")
        return hist_xy, hist_valid, lane_xy, lane_valid

    def prunable_layer(self) -> tuple[nn.Linear, nn.Linear]:
        """The (input, output) linear layers around the ReLU units of the last social layer (fine-pruning):
        the layer that writes the target's context."""
        last: EncoderLayer = self.social[-1]  # type: ignore[assignment]
        return last.linear1, last.linear2

    def social_attention(self, batch: Batch) -> torch.Tensor:
        """The target's attention weights over the agents [B, A] in the last social layer (for defenses).

        Recomputed from the encoder's modules (the forward never materialises them on the fast path):
        the softmax weights of the target's query (slot 0) over every agent's key, averaged over the
        heads and the history frames. Invalid agents get 0; each row sums to 1. The social-attention
        filter reads this to find agents the target listens to more than their distance explains.
        """
        c = self.config
        hist_xy, hist_valid, _, _ = self._checked_inputs(batch)
        b, a, h = hist_valid.shape
        d, heads = c.d_model, c.heads
        temporal_valid = (hist_valid | ~hist_valid.any(-1, keepdim=True)).reshape(b * a, h)
        social_valid = hist_valid.transpose(1, 2).clone()  # [B, H, A]
        social_valid[:, :, 0] |= ~social_valid.any(-1)
        x = self.agent_embed(hist_xy).to(self._body_dtype)
        with self._autocast(x.device):
            for index in range(c.encoder_blocks):
                t = (x + self.position_encoding.to(x.dtype)).reshape(b * a, h, d)
                x = self.temporal[index](t, temporal_valid, c.fast).view(b, a, h, d)
                if index < c.encoder_blocks - 1:
                    s = x.transpose(1, 2).reshape(b * h, a, d)
                    x = self.social[index](s, social_valid.reshape(b * h, a), c.fast).view(b, h, a, d).transpose(1, 2)
        last = self.social[-1]
        assert isinstance(last, EncoderLayer)
        mha = last.self_attn
        frames = x.transpose(1, 2).float()  # [B, H, A, d]
        weight, bias = mha.in_proj_weight.float(), mha.in_proj_bias.float()
        q = F.linear(frames[:, :, :1], weight[:d], bias[:d]).view(b, h, 1, heads, d // heads)
        k = F.linear(frames, weight[d : 2 * d], bias[d : 2 * d]).view(b, h, a, heads, d // heads)
        scores = torch.einsum("bhqnc,bhanc->bhna", q, k) / math.sqrt(d // heads)  # [B, H, heads, A]
        scores = scores.masked_fill(~social_valid[:, :, None, :], float("-inf"))
        return torch.softmax(scores, dim=-1).mean(dim=(1, 2))


#: Row counts of the fast encoder's present-agent batches are rounded up to a multiple of this.
_ROW_BUCKET = 32


def _zero_invalid(values: torch.Tensor, valid: torch.Tensor, name: str) -> torch.Tensor:
    """``values`` [..., 2] with invalid entries zeroed; a :class:`ModelError` for a non-finite valid one.

    Usually one product by the float mask and one sum: finite padding (the datasets pad with zeros)
    times 0 is 0 and a finite sum proves every entry finite. Only when the sum is not finite (NaN or
    infinite padding, or a bad value) the exact bool select and check run: they are ~20x slower here.
    """
    zeroed = values * valid.view(torch.uint8).to(values.dtype)[..., None]
    if bool(torch.isfinite(zeroed.sum())):
        return zeroed + 0.0  # -0.0 (a negative padding value times 0) becomes 0.0, as the select gives
    zeroed = torch.where(valid[..., None], values, 0.0)
    if not bool(torch.isfinite(zeroed).all()):
        bad = int((~torch.isfinite(zeroed)).flatten(1).any(-1).nonzero()[0, 0])
        raise ModelError(f"batch {name}: non-finite value at a valid entry of sample {bad}")
    return zeroed


@register_model(
    "autobot-ego",
    description="AutoBot-Ego (Girgis et al., ICLR 2022), the paper's victim: attention over time and agents, "
    "lane attention in the decoder, K modes",
    presets=presets.PRESETS,
)
def build_autobot(
    preset: str = "small",
    *,
    modes: int = 5,
    history_frames: int | None = None,
    future_frames: int | None = None,
    max_agents: int | None = None,
    max_lanes: int | None = None,
    lane_points: int | None = None,
    fast: bool = True,
    **overrides: Any,
) -> AutoBotEgo:
    """An AutoBot-Ego of a preset (``paper`` or ``small``); data shapes left None come from the preset.

    Other keywords override :class:`AutoBotConfig` fields (``d_model``, ``nll``, ``bf16``, ``compile``, ...).
    """
    shapes = dict(
        zip(presets.SHAPE_NAMES, (history_frames, future_frames, max_agents, max_lanes, lane_points), strict=True)
    )
    values = presets.config_values("AutoBot", asdict(AutoBotConfig()), presets.preset(preset), shapes, overrides)
    values.update(modes=modes, fast=fast)
    return AutoBotEgo(AutoBotConfig(**values))


def with_path(model: AutoBotEgo, fast: bool, **changes: Any) -> AutoBotEgo:
    """A copy of ``model`` (same weights) running the other execution path, e.g. to compare them."""
    twin = AutoBotEgo(replace(model.config, fast=fast, **changes))
    twin.load_state_dict(model.state_dict())
    return twin.train(model.training)
