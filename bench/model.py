"""Throughput of AutoBot-Ego on this CPU: training and inference samples/s, FLOPs/sample, GFLOP/s.

    python bench/model.py --batch 64                          # both presets (small, paper) and the loader
    python bench/model.py --preset small --batch 64 --modes 1 # one preset
    python bench/model.py --preset paper --batch 64 --plain   # plain path too (stand-in for the reference)
    python bench/model.py --data DATASET                      # the loader on a dataset's train split
    python bench/model.py --preset small --modes 1 --fixed-cost # per-step overhead against per-sample work

Training = forward + loss + backward + gradient clipping + Adam step; inference = forward under
no_grad in eval mode. Timings on a shared 2-core machine are noisy: each figure is the best of
``--repeats`` timed runs of ``--steps`` steps after ``--warmup`` steps. FLOPs are counted by
torch.utils.flop_counter.FlopCounterMode on one step (matmuls and attention; elementwise ops are not
counted), so the fast path, which does less work for the same function, counts fewer.

The loader line times ``batch_loader`` alone (shuffled index batches -> ``Dataset.take`` -> finiteness
check -> ``Batch``) over a dataset's train split (``--data``) or, without one, in-memory arrays of
the small preset's shapes; it must stay well above the training figure so it never bounds an epoch.

``--fixed-cost`` splits a training step into what every step pays whatever its size (Python,
dispatch, autograd bookkeeping: the per-batch overhead) and what each sample adds: the CPU time of a
step at batch sizes 2, 16 and ``--batch``, fitted by least squares as fixed + per_sample x batch. Of
the two, only the fixed part shrinks by removing per-batch overhead; the rest needs less or fused work.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np
import torch
import yaml
from torch.utils.flop_counter import FlopCounterMode

from trajbackdoor.data.dataset import load_dataset
from trajbackdoor.data.torch_data import ArraySource, batch_loader, source_length
from trajbackdoor.models.autobot import AutoBotEgo, build_autobot
from trajbackdoor.models.base import BATCH_ARRAYS, Batch
from trajbackdoor.models.presets import PRESETS
from trajbackdoor.models.synthetic import plausible_batch
from trajbackdoor.models.wayformer import Wayformer, build_wayformer


def count_flops(step: Callable[[], None]) -> int:
    with FlopCounterMode(display=False) as counter:
        step()
    return int(counter.get_total_flops())


def best_rates(
    step: Callable[[], None], batch_size: int, warmup: int, steps: int, repeats: int, threads: int
) -> tuple[float, float]:
    """Best wall-clock samples/s, and best samples per (process CPU second / threads).

    The second figure is what the threads would deliver if they had their cores to themselves; on a
    machine shared with other jobs it is the steadier of the two.
    """
    for _ in range(warmup):
        step()
    best_wall, best_cpu = 0.0, 0.0
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        for _ in range(steps):
            step()
        best_wall = max(best_wall, batch_size * steps / (time.perf_counter() - wall))
        best_cpu = max(best_cpu, batch_size * steps * threads / (time.process_time() - cpu))
    return best_wall, best_cpu


def bench_batch(model: AutoBotEgo | Wayformer, batch_size: int) -> Batch:
    """The bench's fixed plausible batch in the model's shapes."""
    c = model.config
    return plausible_batch(
        batch_size,
        history_frames=c.history_frames,
        future_frames=c.future_frames,
        max_agents=c.max_agents,
        max_lanes=c.max_lanes,
        lane_points=c.lane_points,
        seed=1,
    )


def training_step(model: AutoBotEgo | Wayformer, batch: Batch) -> Callable[[], None]:
    """One training step (forward, loss, backward, clipping, Adam) on ``batch``."""
    optimiser = torch.optim.Adam(model.parameters(), lr=7.5e-4, eps=1e-4, fused=True)

    def step() -> None:
        model.train()
        loss, _ = model.loss(model(batch), batch)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        optimiser.step()

    return step


def bench_fixed_cost(model: AutoBotEgo | Wayformer, args: argparse.Namespace) -> None:
    """Per-step fixed cost and per-sample cost of training (CPU time per thread), by a linear fit."""
    sizes = sorted({2, 16, args.batch})
    step_ms = []
    for size in sizes:
        step = training_step(model, bench_batch(model, size))
        rate = best_rates(step, size, args.warmup, args.steps, args.repeats, args.threads)[1]
        step_ms.append(size / rate * 1000.0)
        print(f"train step batch={size:<4}: {step_ms[-1]:7.2f} ms (cpu-time per thread)", flush=True)
    per_sample_ms, fixed_ms = np.polyfit(np.array(sizes, dtype=float), np.array(step_ms), 1)
    at_batch = fixed_ms + per_sample_ms * args.batch
    print(
        f"fit: {fixed_ms:.2f} ms fixed per step + {per_sample_ms:.3f} ms per sample; at batch {args.batch} the "
        f"fixed part is {100 * fixed_ms / at_batch:.0f} % of a step (removing all of it: "
        f"{at_batch / (at_batch - fixed_ms):.2f}x)",
        flush=True,
    )


def bench(model: AutoBotEgo | Wayformer, label: str, args: argparse.Namespace) -> dict[str, float]:
    c = model.config
    batch = bench_batch(model, args.batch)
    train_step = training_step(model, batch)

    def infer_step() -> None:
        model.eval()
        with torch.no_grad():
            model(batch)

    def infer_counted() -> None:
        # The same forward with autograd recording: FlopCounterMode's module tracker fails under no_grad.
        model.eval()
        model(batch)

    rates: dict[str, float] = {}
    for name, step, counted in (("train", train_step, train_step), ("infer", infer_step, infer_counted)):
        rate, cpu_rate = best_rates(step, args.batch, args.warmup, args.steps, args.repeats, args.threads)
        flops = count_flops(counted) / args.batch
        rates[name] = cpu_rate
        print(
            f"{label:<5} {name:<5} preset={args.preset} batch={args.batch} modes={c.modes}: "
            f"{rate:7.1f} samples/s  {flops / 1e6:7.1f} MFLOP/sample  {rate * flops / 1e9:6.1f} GFLOP/s  "
            f"[cpu-time: {cpu_rate:7.1f} samples/s, {cpu_rate * flops / 1e9:6.1f} GFLOP/s] "
            f"(best of {args.repeats} x {args.steps} steps)",
            flush=True,
        )
    return rates


def bench_loader(args: argparse.Namespace) -> None:
    """Samples/s of the loader alone: one shuffled pass (at most 20k samples), best of ``--repeats``."""
    source: ArraySource
    if args.data:
        dataset = load_dataset(args.data)
        source, indices, where = dataset, dataset.split_indices("train"), str(args.data)
    else:
        c = PRESETS["small"]
        shapes = {name: c[name] for name in ("max_agents", "max_lanes", "lane_points")}
        samples = plausible_batch(4096, **shapes)
        source = {name: getattr(samples, name).numpy() for name in BATCH_ARRAYS}
        indices, where = np.arange(source_length(source)), "in-memory arrays (small preset shapes)"
    indices = indices[:20_000]
    loader = batch_loader(source, indices, args.batch, shuffle=True, seed=0)
    best_wall, best_cpu = 0.0, 0.0
    for _ in range(args.repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        n = sum(len(batch) for batch in loader)
        best_wall = max(best_wall, n / (time.perf_counter() - wall))
        best_cpu = max(best_cpu, n / (time.process_time() - cpu))
    print(
        f"loader batch={args.batch}: {best_wall:9.1f} samples/s  [cpu-time: {best_cpu:9.1f} samples/s] "
        f"({len(indices)} samples of {where}, best of {args.repeats} passes)",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="autobot-ego", choices=["autobot-ego", "wayformer"])
    parser.add_argument(
        "--preset", default="all", choices=["all", *sorted(PRESETS)], help="all: every preset, then the loader"
    )
    parser.add_argument("--data", help="time the loader on this dataset's train split (default: in-memory arrays)")
    parser.add_argument(
        "--wayformer-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a Wayformer config field, e.g. lane_tokens=points (repeatable)",
    )
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--modes", type=int, default=5)
    parser.add_argument("--plain", action="store_true", help="also time the plain (reference-like) path")
    parser.add_argument("--no-bf16", action="store_true", help="fast path in fp32")
    parser.add_argument("--compile", action="store_true", help="torch.compile the fast path's core")
    parser.add_argument(
        "--fixed-cost", action="store_true", help="fit a training step's time as fixed + per-sample x batch"
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.model == "wayformer":
        options = {key: yaml.safe_load(value) for key, value in (o.split("=", 1) for o in args.wayformer_option)}
        preset = "small" if args.preset == "all" else args.preset
        args = argparse.Namespace(**{**vars(args), "preset": preset})
        wayformer = build_wayformer(preset, modes=args.modes, **options)
        n_params = sum(p.numel() for p in wayformer.parameters())
        print(
            f"Wayformer preset={args.preset} modes={args.modes} {options}: "
            f"{n_params:,} parameters, {args.threads} threads"
        )
        print(
            f"load average before: {os.getloadavg()[0]:.1f} (other jobs on these cores make wall-clock figures noisy)"
        )
        bench(wayformer, "wf", args)
        return
    presets = sorted(PRESETS, key=lambda name: name != "small") if args.preset == "all" else [args.preset]
    for name in presets:
        bench_autobot(argparse.Namespace(**{**vars(args), "preset": name}))
    if args.preset == "all" or args.data:
        bench_loader(args)


def bench_autobot(args: argparse.Namespace) -> None:
    torch.manual_seed(0)
    fast = build_autobot(args.preset, modes=args.modes, fast=True, bf16=not args.no_bf16, compile=args.compile)
    n_params = sum(p.numel() for p in fast.parameters())
    print(f"AutoBot-Ego preset={args.preset} modes={args.modes}: {n_params:,} parameters, {args.threads} threads")
    print(f"load average before: {os.getloadavg()[0]:.1f} (other jobs on these cores make wall-clock figures noisy)")
    if args.fixed_cost:
        bench_fixed_cost(fast, args)
        return
    fast_rates = bench(fast, "fast", args)
    if args.plain:
        plain = build_autobot(args.preset, modes=args.modes, fast=False)
        plain.load_state_dict(fast.state_dict())
        plain_rates = bench(plain, "plain", args)
        ratios = ", ".join(f"{k} {fast_rates[k] / plain_rates[k]:.1f}x" for k in fast_rates)
        print(f"speed-up fast / plain (cpu-time figures): {ratios}")


if __name__ == "__main__":
    main()
