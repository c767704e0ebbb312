"""Closed-loop speed (issue 30): episodes per minute and the real-time factor, libsumo against TraCI.

The small AutoBot-Ego of the long grid's store (the backdoored composite/brake run) plans the ego
of the gap-acceptance scenario on ``grid`` with the trigger driven. Each backend runs the same
episode seeds after one warm-up episode (background demand generated, model loaded); printed:

- episodes per minute (wall, whole episodes: SUMO start, 60 s of warm-up traffic, 14 s of loop);
- real-time factor of the closed loop (the 14 s from the insertion on: 28 planning steps, each a
  batched predictor call, 140 SUMO steps) and of the whole episode;
- the predictor's and the sample builder's share of an episode.

Each episode runs in a child forked from this process (``run_episode``): episodes per minute are this
process's wall time around the call (fork and result transfer included); the counters of the predictor
and the sample builder live in shared memory, so the child's calls are counted here.

Goal (the issue): at least 20x real time on 2 cores. Usage::

    .venv/bin/python bench/closed_loop.py [--episodes 5] [--oracle]
"""

from __future__ import annotations

import argparse
import multiprocessing
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from trajbackdoor.closed_loop import episode as episode_module
from trajbackdoor.closed_loop.episode import Environment, EpisodeConfig, run_episode
from trajbackdoor.closed_loop.predictors import OraclePredictor, Predictor, run_predictor
from trajbackdoor.data.dataset import SampleConfig

REPO = Path(__file__).resolve().parents[1]
RUN = REPO / "docs" / "long-report" / "store" / "_cache" / "train" / "d12c17a9c45c30f8" / "run"


class Timed:
    """A predictor wrapper that adds up the seconds of its calls (in shared memory: the episode's child counts)."""

    def __init__(self, inner: Predictor):
        self.inner, self.name, self.needs_future = inner, inner.name, inner.needs_future
        self._seconds = multiprocessing.Value("d", 0.0, lock=False)
        self._calls = multiprocessing.Value("l", 0, lock=False)

    @property
    def seconds(self) -> float:
        return float(self._seconds.value)

    @property
    def calls(self) -> int:
        return int(self._calls.value)

    def __call__(self, arrays: Mapping[str, NDArray]) -> NDArray[np.float32]:
        start = time.perf_counter()
        out = self.inner(arrays)
        self._seconds.value += time.perf_counter() - start
        self._calls.value += 1
        return out


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--oracle", action="store_true", help="also time the oracle (a copy run ahead per step)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = Environment.for_network("grid")
    config = SampleConfig()
    predictors: list[Predictor] = [run_predictor(RUN, "backdoored", config)]
    if args.oracle:
        predictors.append(OraclePredictor())
    build = multiprocessing.Value("d", 0.0, lock=False)  # the sample builder's seconds, in the children
    original = episode_module.live.live_samples

    def timed_samples(*a: Any, **k: Any) -> Any:
        start = time.perf_counter()
        out = original(*a, **k)
        build.value += time.perf_counter() - start
        return out

    episode_module.live.live_samples = timed_samples
    for predictor in predictors:
        for backend in ("libsumo", "traci"):
            cfg = EpisodeConfig(backend=backend)
            run_episode(env, predictor, 999, True, cfg, config)  # warm-up: demand files, model, imports
            timed = Timed(predictor)
            build.value = 0.0
            walls, loops = [], []
            for seed in range(args.episodes):
                start = time.perf_counter()
                result = run_episode(env, timed, seed, True, cfg, config)
                assert result.status == "done", result.error
                walls.append(time.perf_counter() - start)
                loops.append(result.loop_wall_s)
            n, wall, loop = args.episodes, sum(walls), sum(loops)
            whole = n * (cfg.warmup_s + cfg.duration_s) / wall
            print(
                f"{predictor.name:>10} {backend:>7}: {60.0 * n / wall:5.1f} episodes/min; closed loop "
                f"{n * cfg.duration_s / loop:5.1f}x real time, whole episode {whole:5.1f}x; "
                f"per episode {wall / n:.2f} s, loop {loop / n:.2f} s (predictor {timed.seconds / n:.2f} s in "
                f"{timed.calls // n} calls, samples {build.value / n:.2f} s)"
            )


if __name__ == "__main__":
    main()
