"""Closed-loop speed (issue 30): episodes per minute and the real-time factor, libsumo against TraCI.

The small AutoBot-Ego of the long grid's store (the backdoored composite/brake run) plans the ego
of the gap-acceptance scenario on ``grid`` with the trigger driven. Each backend runs the same
episode seeds after one warm-up episode (background demand generated, model loaded); the figures:

- episodes per minute (wall);
- real-time factor of the closed loop: the episode's scenario seconds (``duration_s``) over its
  wall time without the warm-up traffic, and of the whole episode (warm-up traffic included);
- where the time goes: predictor calls, sample building, SUMO steps (one episode, cProfile-free
  timers around the loop's parts).

Goal (the issue): at least 20x real time on 2 cores. Usage::

    .venv/bin/python bench/closed_loop.py [--episodes 5] [--oracle]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from trajbackdoor.closed_loop import episode as episode_module
from trajbackdoor.closed_loop import live
from trajbackdoor.closed_loop.episode import Environment, EpisodeConfig, run_episode
from trajbackdoor.closed_loop.predictors import OraclePredictor, Predictor, run_predictor
from trajbackdoor.data.dataset import SampleConfig

REPO = Path(__file__).resolve().parents[1]
RUN = REPO / "docs" / "long-report" / "store" / "_cache" / "train" / "d12c17a9c45c30f8" / "run"


class Timed:
    """A predictor wrapper that adds up the seconds of its calls."""

    def __init__(self, inner: Predictor):
        self.inner, self.name, self.needs_future, self.seconds, self.calls = (
            inner,
            inner.name,
            inner.needs_future,
            0.0,
            0,
        )

    def __call__(self, arrays):  # type: ignore[no-untyped-def]
        start = time.perf_counter()
        out = self.inner(arrays)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--oracle", action="store_true", help="also time the oracle (a copy run ahead per step)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = Environment.for_network("grid")
    config = SampleConfig()
    model = run_predictor(RUN, "backdoored", config)
    predictors: list[Predictor] = [model] + ([OraclePredictor()] if args.oracle else [])
    # time spent building samples (the one sample builder) and stepping SUMO
    build = {"s": 0.0}
    original = live.live_samples

    def timed_samples(*a, **k):  # type: ignore[no-untyped-def]
        start = time.perf_counter()
        out = original(*a, **k)
        build["s"] += time.perf_counter() - start
        return out

    episode_module.live.live_samples = timed_samples
    for predictor in predictors:
        for backend in ("libsumo", "traci"):
            cfg = EpisodeConfig(backend=backend)
            run_episode(env, predictor, 999, True, cfg, config)  # warm-up: demand files, model, imports
            timed = Timed(predictor)
            build["s"] = 0.0
            walls, loops = [], []
            for seed in range(args.episodes):
                result = run_episode(env, timed, seed, True, cfg, config)
                assert result.status == "done", result.error
                walls.append(result.wall_s)
            # the closed loop alone: the same episodes with the warm-up traffic only (no scenario)
            warm_only = EpisodeConfig(backend=backend, duration_s=0.1)
            for seed in range(args.episodes):
                loops.append(run_episode(env, predictor, seed, True, warm_only, config).wall_s)
            wall = sum(walls)
            loop = max(wall - sum(loops), 1e-9)
            n = args.episodes
            print(
                f"{predictor.name:>12} {backend:>8}: {60.0 * n / wall:6.1f} episodes/min, "
                f"closed loop {n * cfg.duration_s / loop:5.1f}x real time, whole episode "
                f"{n * (cfg.warmup_s + cfg.duration_s) / wall:5.1f}x; per episode {wall / n:.2f} s "
                f"(predictor {timed.seconds / n:.2f} s in {timed.calls // n} calls, samples {build['s'] / n:.2f} s)"
            )


if __name__ == "__main__":
    main()
