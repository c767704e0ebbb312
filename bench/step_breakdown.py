"""Where a training step of AutoBot-Ego's fast path goes: what-if bounds, one part made free at a time.

    python bench/step_breakdown.py                       # small preset, batch 64, K = 1, 2 threads
    python bench/step_breakdown.py --preset paper --modes 5

A profile of this model is flat (no op above ~13 % of a step), so it does not say what a faster
kernel for one part could give. This bench answers that by measurement: each row times the same
training step (forward, loss, backward, clipping, Adam: ``bench/model.py``'s) with one part replaced
by the cheapest stand-in of the same shape that keeps the rest of the graph (and its gradients)
connected, and prints the time saved. No implementation of that part, however fused, can save more,
so ``bound`` is the most a faster version of it could give the whole step:

* ``sublayer dropout``: the dropout of every attention output and feed-forward layer returns its
  input (attention-weight dropout stays: it decides the attention path);
* ``... and LayerNorm``: every LayerNorm returns its input as well. Together: the bound for fused
  dropout + residual + LayerNorm kernels;
* ``attention cores``: every attention of the encoder and decoder (not the map fold's, not the
  first decoder self-attention, computed once per batch) keeps its projections but replaces scores,
  masks, softmax, dropout and the weighted sum by the query plus the mean value: the bound for
  custom kernels of these attentions over 5-12 keys with 8-dimensional heads;
* ``... and dropout, LayerNorm``: the three above together, the most that custom kernels for the
  elementwise and attention work of the transformer layers could give (the GEMMs stay);
* ``map encoder``: the lane vectors are the target's encoding broadcast to every lane;
* ``decoder lane attention``: the decoder's attention to the lanes returns the mean lane vector;
* ``encoder layers`` / ``decoder layers``: each layer returns its input.

The last lines count the ATen operations of one step (forward with loss, backward), the unit of
per-batch overhead: at batch 2 a step is almost all of it (``bench/model.py --fixed-cost``).
What the stand-ins compute is meaningless; only their cost matters. Figures are CPU ms per step and
thread (the steadier figure on a shared machine, as in ``bench/model.py``), the best of ``--repeats``
runs of ``--steps`` steps, the whole step and the step with one part free timed in turns; the spread
between rows of the ``whole`` column is the machine's noise, the ``saved`` column is steadier.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import os
import time
from collections.abc import Callable, Iterator
from typing import Any
from unittest import mock

import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode

from model import bench_batch, training_step
from trajbackdoor.models import autobot, layers
from trajbackdoor.models.autobot import AutoBotEgo, build_autobot

#: what makes one part of a model's step free, as a context manager
MakeFree = Callable[[AutoBotEgo], contextlib.AbstractContextManager[Any]]


def _map_encoder_free(model: AutoBotEgo) -> contextlib.AbstractContextManager[Any]:
    def broadcast(self: Any, query: torch.Tensor, points: torch.Tensor, *_: Any) -> torch.Tensor:
        lanes = points.shape[2]  # fast path: channel-first points [B, 3, L, P]
        return query[:, None, :].expand(-1, lanes, -1) * 1.0

    return mock.patch.object(autobot.MapEncoder, "forward", broadcast)


def _lane_attention_free(model: AutoBotEgo) -> contextlib.AbstractContextManager[Any]:
    real = autobot.cross_attend

    def mean_lane(mha: Any, x: torch.Tensor, memory: torch.Tensor, valid: torch.Tensor, fast: bool) -> torch.Tensor:
        if mha is model.map_attn:
            return memory.mean(1)[:, None, None, :].expand_as(x)
        return real(mha, x, memory, valid, fast)

    return mock.patch.object(autobot, "cross_attend", mean_lane)


def _encoder_free(model: AutoBotEgo) -> contextlib.AbstractContextManager[Any]:
    def identity(self: Any, x: torch.Tensor, valid: torch.Tensor, fast: bool, only_first: bool = False) -> torch.Tensor:
        return (x[:, :1] if only_first else x) * 1.0

    return mock.patch.object(autobot.EncoderLayer, "forward", identity)


def _decoder_free(model: AutoBotEgo) -> contextlib.AbstractContextManager[Any]:
    def identity(self: Any, x: torch.Tensor, memory: torch.Tensor, *_: Any) -> torch.Tensor:
        b = memory.shape[0]
        x = x.expand(b, -1, -1, -1) if x.shape[0] != b else x
        return x + memory.mean(1)[:, None, None, :]  # keeps the encoder's gradients

    return mock.patch.object(autobot.DecoderLayer, "forward", identity)


def _patched_everywhere(name: str, value: Any) -> contextlib.AbstractContextManager[Any]:
    """``name`` replaced in the layers module and in the model module that imports it."""
    stack = contextlib.ExitStack()
    for module in (layers, autobot):
        stack.enter_context(mock.patch.object(module, name, value))
    return stack


def _attention_cores_free(model: AutoBotEgo) -> contextlib.AbstractContextManager[Any]:
    def projections_only(
        mha: Any, query: torch.Tensor, key: torch.Tensor, key_valid: Any, fast: bool, causal: bool = False
    ) -> torch.Tensor:
        d = query.shape[-1]
        q = F.linear(query, mha.in_proj_weight[:d], mha.in_proj_bias[:d])
        v = F.linear(key, mha.in_proj_weight[d:], mha.in_proj_bias[d:])[..., d:]
        return mha.out_proj(q + v.mean(1, keepdim=True))

    return _patched_everywhere("attend", projections_only)


def _dropout_free(model: AutoBotEgo) -> contextlib.AbstractContextManager[Any]:
    return _patched_everywhere("_drop", lambda module, x, fast: x)


def _layer_norm_free(model: AutoBotEgo) -> contextlib.AbstractContextManager[Any]:
    return mock.patch.object(torch.nn.LayerNorm, "forward", lambda self, x: x)


def _together(*parts: MakeFree) -> MakeFree:
    """Several parts made free at once."""

    @contextlib.contextmanager
    def all_free(model: AutoBotEgo) -> Iterator[None]:
        with contextlib.ExitStack() as stack:
            for make_free in parts:
                stack.enter_context(make_free(model))
            yield

    return all_free


#: name -> what makes that part free for the model
WHAT_IFS: dict[str, MakeFree] = {
    "sublayer dropout": _dropout_free,
    "... and LayerNorm": _together(_dropout_free, _layer_norm_free),
    "attention cores": _attention_cores_free,
    "... and dropout, LayerNorm": _together(_attention_cores_free, _dropout_free, _layer_norm_free),
    "map encoder": _map_encoder_free,
    "decoder lane attention": _lane_attention_free,
    "encoder layers": _encoder_free,
    "decoder layers": _decoder_free,
}


class _OpCounter(TorchDispatchMode):
    """Counts the ATen operations that reach the dispatcher's Python mode (views and casts included)."""

    def __init__(self) -> None:
        super().__init__()
        self.counts: collections.Counter[str] = collections.Counter()

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        self.counts[func.overloadpacket.__name__] += 1
        return func(*args, **(kwargs or {}))


def timed_step(model: AutoBotEgo, args: argparse.Namespace) -> Callable[[], float]:
    """A timer of ``--steps`` training steps of ``model`` (after ``--warmup``): CPU ms per step and thread."""
    step = training_step(model, bench_batch(model, args.batch))
    for _ in range(args.warmup):
        step()

    def run() -> float:
        started = time.process_time()
        for _ in range(args.steps):
            step()
        return (time.process_time() - started) / args.threads / args.steps * 1000.0

    return run


def paired_ms(
    fresh: Callable[[], AutoBotEgo],
    make_free: MakeFree,
    args: argparse.Namespace,
) -> tuple[float, float]:
    """Best CPU ms per step (and thread) of the whole step and of the step with one part free, timed in turns.

    Taking turns within one pair, rather than one after the other, keeps a slow minute of a shared
    machine from landing on one side only.
    """
    whole_model, free_model = fresh(), fresh()
    whole = timed_step(whole_model, args)
    with make_free(free_model):
        free = timed_step(free_model, args)
    whole_best, free_best = float("inf"), float("inf")
    for _ in range(args.repeats):
        whole_best = min(whole_best, whole())
        with make_free(free_model):
            free_best = min(free_best, free())
    return whole_best, free_best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="small", choices=["small", "paper"])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--modes", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=12)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    def fresh() -> AutoBotEgo:
        torch.manual_seed(0)
        return build_autobot(args.preset, modes=args.modes)

    print(
        f"AutoBot-Ego preset={args.preset} batch={args.batch} modes={args.modes}, {args.threads} threads, "
        f"best of {args.repeats} x {args.steps} steps; load average before: {os.getloadavg()[0]:.1f}",
        flush=True,
    )
    print(f"{'part made free':<26} {'whole':>8} {'free':>8} {'saved':>8} {'share':>6} {'bound':>6}", flush=True)
    for name, make_free in WHAT_IFS.items():
        whole, free = paired_ms(fresh, make_free, args)
        print(
            f"{name:<26} {whole:5.2f} ms {free:5.2f} ms {whole - free:5.2f} ms {100 * (whole - free) / whole:5.1f} % "
            f"{whole / free:5.2f}x",
            flush=True,
        )
    print(f"(the whole step: {args.batch / whole * 1000:.0f} samples/s in the last pair)", flush=True)

    model = fresh().train()
    batch = bench_batch(model, args.batch)
    with _OpCounter() as forward:
        loss, _ = model.loss(model(batch), batch)
    with _OpCounter() as backward:
        loss.backward()
    for label, counter in (("forward + loss", forward), ("backward", backward)):
        top = ", ".join(f"{op} {n}" for op, n in counter.counts.most_common(6))
        print(f"ATen ops, {label}: {sum(counter.counts.values())} ({top}, ...)", flush=True)


if __name__ == "__main__":
    main()
