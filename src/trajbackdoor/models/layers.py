"""Transformer layers and map features tuned for CPU training, shared by the models (AutoBot-Ego, Wayformer).

What is here and why (the figures behind each choice are in bench/README.md):

* dropout from 16 random bits per element (:func:`keep_mask`) instead of ``bernoulli_``, the same
  distribution at a fraction of the cost; a short-row softmax for attentions over a few keys;
* :func:`attend`: multi-head attention with the projections of ``nn.MultiheadAttention``'s own
  parameters, fused ``scaled_dot_product_attention``, keys and values projected once when many
  queries share them, and broadcast products for a single query per row;
* :class:`EncoderLayer`, :class:`DecoderLayer`: post-norm transformer layers whose state dicts are
  those of ``nn.TransformerEncoderLayer`` / ``nn.TransformerDecoderLayer``, with a plain path (the
  torch modules themselves) and this fast one;
* :func:`lane_features` / :func:`lane_channels`: the (x, y, yaw) of every lane point, yaw from the
  direction of travel along the centreline.

Masks are float 0/1 tensors: ops reading a bool tensor (``masked_fill``, ``where``) run many times slower
on CPU than a float product.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

# ------------------------------------------------------------------------------------ attention


def _random_int16(x: torch.Tensor) -> torch.Tensor:
    """Uniform int16 values of ``x``'s shape: 16 random bits per element, drawn 64 at a time."""
    n = x.numel()
    words = torch.empty((n + 3) // 4, dtype=torch.int64, device=x.device).random_(-(2**63), None)
    return words.view(torch.int16)[:n].view(x.shape)


def _drop_threshold(p: float) -> int:
    """Bits below this int16 value drop: probability ``p`` rounded to 1/65536."""
    return round(p * 65536) - 32768


def dropout_mask(x: torch.Tensor, p: float) -> torch.Tensor:
    """Where to drop (True, probability ``p`` rounded to 1/65536): 16 random bits per element, 64 at a time.

    On this CPU ``bernoulli_`` (what ``F.dropout`` uses) costs several times more and was a third of
    a training step.
    """
    return _random_int16(x) < _drop_threshold(p)


def keep_mask(x: torch.Tensor, p: float, scale: float = 1.0, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``scale`` where kept and 0 where dropped (the complement of :func:`dropout_mask`), in ``dtype``.

    A float mask: on this CPU, ops reading a bool tensor (``masked_fill``, ``where``, a product with
    one) run ~20x slower than a float product, and were a tenth of a training step. The int16 bits,
    clamped to [threshold - 1, threshold] and shifted by threshold - 1, are exactly 0 (dropped) or 1
    (kept) before the one conversion to ``dtype``: half the memory traffic of the same in fp32 (a bf16
    mask of a [768, 192] activation: 173 against 287 us). ``p`` in (0, 1).
    """
    threshold = _drop_threshold(p)
    if threshold <= -32768:  # p < 1/131072: every bit pattern is kept
        return torch.full_like(x, scale, dtype=dtype)
    if threshold > 32767:  # p > 1 - 1/131072: every one is dropped
        return torch.zeros_like(x, dtype=dtype)
    keep = _random_int16(x).clamp_(threshold - 1, threshold).sub_(threshold - 1).to(dtype)
    return keep.mul_(scale) if scale != 1.0 else keep


def fast_dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Inverted dropout, the same distribution as ``F.dropout`` (see :func:`dropout_mask`)."""
    if not training or p <= 0.0:
        return x
    scale = 1.0 / (1.0 - p)
    if x.dtype == torch.float32:
        return x * keep_mask(x, p, scale)  # one product forward, one backward
    # bf16: keep 0/1 (exact), then the fp32 scale as ``x * scale`` rounds it
    return (x * keep_mask(x, p, dtype=x.dtype)) * scale


class _ShortSoftmax(torch.autograd.Function):
    """Softmax over a short last axis (a few keys): ATen's kernel is ~5x slower there than exp/sum."""

    @staticmethod
    def forward(ctx: Any, scores: torch.Tensor) -> torch.Tensor:
        e = torch.exp(scores - scores.amax(-1, keepdim=True))
        y = e.div_(e.sum(-1, keepdim=True))
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return y * (grad - (grad * y).sum(-1, keepdim=True))


def softmax_last(scores: torch.Tensor) -> torch.Tensor:
    """Softmax over the last axis, by the faster kernel for its length on this CPU."""
    if scores.shape[-1] <= 16:  # measured: faster over 5-12 keys, slower over 20 or more
        return _ShortSoftmax.apply(scores)
    return torch.softmax(scores, dim=-1)


def _drop(module: nn.Dropout, x: torch.Tensor, fast: bool) -> torch.Tensor:
    return fast_dropout(x, module.p, module.training) if fast else module(x)


def attend(
    mha: nn.MultiheadAttention,
    query: torch.Tensor,
    key: torch.Tensor,
    key_valid: torch.Tensor | None,
    fast: bool,
    causal: bool = False,
) -> torch.Tensor:
    """Multi-head attention of ``query`` [N, Sq, d] over ``key`` = value [N, Sk, d], batch-first.

    ``key_valid`` [N, Sk] (True = attend) must leave every row at least one valid key. ``query is
    key`` selects the packed self-attention projection. Both paths read the parameters of ``mha``.
    """
    if not fast:
        q_sf = query.transpose(0, 1)
        k_sf = q_sf if key is query else key.transpose(0, 1)
        mask = None
        if causal:
            size = query.shape[1]
            mask = torch.ones(size, size, dtype=torch.bool, device=query.device).triu(1)
        padding = None if key_valid is None else ~key_valid
        out = mha(q_sf, k_sf, k_sf, key_padding_mask=padding, attn_mask=mask, need_weights=True)[0]
        return out.transpose(0, 1)
    n, sq, d = query.shape
    sk = key.shape[1]
    h = mha.num_heads
    hd = d // h
    weight, bias = mha.in_proj_weight, mha.in_proj_bias
    if sq == 1 and not causal:
        return _attend_one_query(mha, query, key, key_valid)
    if key is query:
        qkv = F.linear(query, weight, bias).view(n, sq, 3, h, hd).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
    else:
        q = F.linear(query, weight[:d], bias[:d]).view(n, sq, h, hd).transpose(1, 2)
        kv = F.linear(key, weight[d:], bias[d:]).view(n, sk, 2, h, hd).permute(2, 0, 3, 1, 4)
        k, v = kv[0], kv[1]
    dropout = mha.dropout if mha.training else 0.0
    if dropout > 0.0 or sk <= 32:
        # With dropout, SDPA on CPU materialises the weights anyway (math path, bernoulli mask); over
        # a few keys, this explicit form with a short-row softmax is faster than the fused kernel.
        # Masks enter as an additive bias of the score GEMM; the dropout rescale goes on the output.
        q = (q * (1.0 / math.sqrt(hd))).reshape(n * h, sq, hd)
        k_t = k.reshape(n * h, sk, hd).transpose(1, 2)
        if causal:
            causal_bias = torch.zeros(1, sq, sk, dtype=q.dtype, device=q.device).masked_fill_(
                torch.ones(sq, sk, dtype=torch.bool, device=q.device).triu(1), float("-inf")
            )
            scores = torch.baddbmm(causal_bias, q, k_t)
        elif key_valid is not None:
            key_bias = torch.zeros(n, 1, 1, sk, dtype=q.dtype, device=q.device).masked_fill_(
                ~key_valid[:, None, None, :], float("-inf")
            )
            scores = torch.baddbmm(key_bias.expand(n, h, 1, sk).reshape(n * h, 1, sk), q, k_t)
        else:
            scores = torch.bmm(q, k_t)
        weights = softmax_last(scores)
        if dropout > 0.0:
            weights = weights * keep_mask(weights, dropout, dtype=weights.dtype)
        out = torch.bmm(weights, v.reshape(n * h, sk, hd)).view(n, h, sq, hd)
        if dropout > 0.0:
            out = out * (1.0 / (1.0 - dropout))
    else:
        mask = None if key_valid is None else key_valid[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=causal)
    return mha.out_proj(out.transpose(1, 2).reshape(n, sq, d))


def _attend_one_query(
    mha: nn.MultiheadAttention, query: torch.Tensor, key: torch.Tensor, key_valid: torch.Tensor | None
) -> torch.Tensor:
    """:func:`attend` (fast) for a single query per row [N, 1, d], by broadcast products and sums.

    The score and output GEMMs would be N x heads products of a 1-row matrix (the target's row of
    the last social layer: 2,560 of them per batch of 64), far slower than their arithmetic. Keys
    stay in their projection's layout [N, Sk, heads, hd], so nothing is transposed.
    """
    n, _, d = query.shape
    sk = key.shape[1]
    h = mha.num_heads
    hd = d // h
    weight, bias = mha.in_proj_weight, mha.in_proj_bias
    q = F.linear(query, weight[:d], bias[:d]).view(n, 1, h, hd) * (1.0 / math.sqrt(hd))
    kv = F.linear(key, weight[d:], bias[d:]).view(n, sk, 2, h, hd)
    scores = (q * kv[:, :, 0]).sum(-1).transpose(1, 2)  # [N, heads, Sk]
    if key_valid is not None:
        key_bias = torch.zeros(n, 1, sk, dtype=scores.dtype, device=scores.device)
        scores = scores + key_bias.masked_fill_(~key_valid[:, None, :], float("-inf"))
    weights = softmax_last(scores)
    dropout = mha.dropout if mha.training else 0.0
    if dropout > 0.0:
        weights = weights * keep_mask(weights, dropout, dtype=weights.dtype)
    out = (weights.transpose(1, 2)[..., None] * kv[:, :, 1]).sum(1)  # [N, heads, hd]
    if dropout > 0.0:
        out = out * (1.0 / (1.0 - dropout))
    return mha.out_proj(out.reshape(n, 1, d))


class EncoderLayer(nn.Module):
    """Post-norm transformer encoder layer (ReLU), parameter names as ``nn.TransformerEncoderLayer``."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout)
        self.linear1 = nn.Linear(d, ff)
        self.linear2 = nn.Linear(ff, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, valid: torch.Tensor, fast: bool, only_first: bool = False) -> torch.Tensor:
        """x [N, S, d] -> [N, S, d], or [N, 1, d] (the first row only) with ``only_first``."""
        query = x[:, :1].contiguous() if only_first else x  # contiguous: a strided 3-D input makes F.linear
        # expand its weight per batch row
        y = self.norm1(query + _drop(self.dropout1, attend(self.self_attn, query, x, valid, fast), fast))
        hidden = _drop(self.dropout, F.relu(self.linear1(y)), fast)
        return self.norm2(y + _drop(self.dropout2, self.linear2(hidden), fast))


class DecoderLayer(nn.Module):
    """Post-norm transformer decoder layer (ReLU), parameter names as ``nn.TransformerDecoderLayer``."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout)
        self.multihead_attn = nn.MultiheadAttention(d, heads, dropout=dropout)
        self.linear1 = nn.Linear(d, ff)
        self.linear2 = nn.Linear(ff, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.norm3 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, memory_valid: torch.Tensor, fast: bool) -> torch.Tensor:
        """x [B, C, T, d] (C modes), memory [B, S, d] -> [B, C, T, d].

        On the fast path x may be [1, C, T, d], the same for every sample (the learned queries): the
        self-attention is then computed once and only its dropout differs per sample.
        """
        b, c, t, d = x.shape
        if b == 1 and memory.shape[0] > 1:
            x = self._shared_self_attention(x[0], memory.shape[0])
        else:
            flat = x.reshape(b * c, t, d)
            attended = attend(self.self_attn, flat, flat, None, fast, causal=True).view(b, c, t, d)
            x = self.norm1(x + _drop(self.dropout1, attended, fast))
        if x.shape[0] != memory.shape[0]:
            x = x.expand(memory.shape[0], -1, -1, -1).contiguous()
        x = self.norm2(x + _drop(self.dropout2, cross_attend(self.multihead_attn, x, memory, memory_valid, fast), fast))
        hidden = _drop(self.dropout, F.relu(self.linear1(x)), fast)
        return self.norm3(x + _drop(self.dropout3, self.linear2(hidden), fast))

    def _shared_self_attention(self, x: torch.Tensor, batch_size: int) -> torch.Tensor:
        """norm1(x + dropout(self-attention(x))) for x [C, T, d] shared by ``batch_size`` samples."""
        mha = self.self_attn
        c, t, d = x.shape
        h = mha.num_heads
        hd = d // h
        qkv = F.linear(x, mha.in_proj_weight, mha.in_proj_bias).view(c, t, 3, h, hd).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0] * (1.0 / math.sqrt(hd)), qkv[1], qkv[2]  # [C, h, T, hd]
        causal = torch.ones(t, t, dtype=torch.bool, device=x.device).triu(1)
        weights = softmax_last((q @ k.transpose(-1, -2)).masked_fill(causal, float("-inf")))  # [C, h, T, T]
        p = mha.dropout if mha.training else 0.0
        if p > 0.0:
            shape = (batch_size, *weights.shape)
            per_sample = weights[None] * keep_mask(torch.empty(shape, device=x.device), p, dtype=weights.dtype)
            out = (per_sample @ v[None]) * (1.0 / (1.0 - p))  # [B, C, h, T, hd]
        else:
            out = (weights @ v)[None]
        attended = mha.out_proj(out.transpose(-3, -2).reshape(out.shape[0], c, t, d))
        return self.norm1(x[None] + fast_dropout(attended, self.dropout1.p, self.training))


def cross_attend(
    mha: nn.MultiheadAttention, x: torch.Tensor, memory: torch.Tensor, memory_valid: torch.Tensor, fast: bool
) -> torch.Tensor:
    """Per-mode queries x [B, C, T, d] over per-sample memory [B, S, d] -> [B, C, T, d].

    Fast: the modes join the query length, so the memory is projected once per sample. Plain: the
    memory is repeated per mode, as the reference does.
    """
    b, c, t, d = x.shape
    if fast:
        return attend(mha, x.reshape(b, c * t, d), memory, memory_valid, True).view(b, c, t, d)
    memory_rep = memory.repeat_interleave(c, dim=0)
    valid_rep = memory_valid.repeat_interleave(c, dim=0)
    return attend(mha, x.reshape(b * c, t, d), memory_rep, valid_rep, False).view(b, c, t, d)


def sinusoidal_encoding(length: int, d: int) -> torch.Tensor:
    """The transformer's sinusoidal position encoding [length, d]."""
    position = torch.arange(length, dtype=torch.float32)[:, None]
    frequency = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    table = torch.zeros(length, d)
    table[:, 0::2] = torch.sin(position * frequency)
    table[:, 1::2] = torch.cos(position * frequency[: d // 2])
    return table


def lane_features(lane_xy: torch.Tensor, lane_valid: torch.Tensor) -> torch.Tensor:
    """(x, y, yaw) [B, L, P, 3] of the lane points; zero where invalid.

    The yaw of a point is the direction to the next valid point, or from the previous one at the
    end of a segment (points are stored in driving order); 0 for an isolated point.
    """
    xy = torch.where(lane_valid[..., None], lane_xy, 0.0)
    step = xy[:, :, 1:] - xy[:, :, :-1]  # [B, L, P-1, 2]
    step_valid = (lane_valid[:, :, 1:] & lane_valid[:, :, :-1])[..., None]
    step = torch.where(step_valid, step, 0.0)
    zero = torch.zeros_like(step[:, :, :1])
    forward, backward = torch.cat([step, zero], dim=2), torch.cat([zero, step], dim=2)
    forward_valid = torch.cat([step_valid, torch.zeros_like(step_valid[:, :, :1])], dim=2)
    direction = torch.where(forward_valid, forward, backward)
    yaw = torch.atan2(direction[..., 1], direction[..., 0])
    return torch.cat([xy, torch.where(lane_valid, yaw, 0.0)[..., None]], dim=-1)


def lane_channels(lane_xy: torch.Tensor, lane_valid_f: torch.Tensor) -> torch.Tensor:
    """:func:`lane_features` channel-first [B, 3, L, P], from zeroed ``lane_xy`` and a float 0/1 mask.

    The same numbers (up to the sign of zeros) by float arithmetic instead of bool selects (slow on
    this CPU, see :func:`keep_mask`), with ``atan2`` once per step between points rather than per
    point: a point takes the yaw of the step after it, else of the step before it, else 0.
    """
    x, y = lane_xy[..., 0], lane_xy[..., 1]
    step_valid = lane_valid_f[..., 1:] * lane_valid_f[..., :-1]  # [B, L, P-1]
    step_yaw = torch.atan2(y[..., 1:] - y[..., :-1], x[..., 1:] - x[..., :-1]) * step_valid
    forward_valid = F.pad(step_valid, (0, 1))
    yaw = F.pad(step_yaw, (0, 1)) + (1.0 - forward_valid) * F.pad(step_yaw, (1, 0))
    return torch.stack([x, y, yaw * lane_valid_f], dim=1)
