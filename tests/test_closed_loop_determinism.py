"""Same seed, same episode bytes, whatever the process ran before (the oracle's look-ahead included).

SUMO keeps state across ``start``/``close`` within one process that ``loadState`` (the oracle's
look-ahead) depends on: before episodes ran in children forked from a process that never starts SUMO,
an oracle episode run after another one differed from the same seed run first. (A process that started
SUMO itself, as ``test_live_samples_equal_the_dataset_builders`` does in this one, forks children with
that state: the comparison runs in fresh interpreters.)
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

pytest.importorskip("libsumo")

from trajbackdoor.closed_loop.episode import Environment, EpisodeConfig, run_episode
from trajbackdoor.closed_loop.predictors import constant_velocity
from trajbackdoor.data.dataset import SampleConfig

#: short episodes: 30 s of background traffic, 10 s of scenario
SHORT = EpisodeConfig(warmup_s=30.0, duration_s=10.0, n_demands=1)


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Environment:
    return Environment.for_network("grid", tmp_path_factory.mktemp("closed-loop-determinism"))


#: an oracle seed whose episode, before the fix, changed when another episode had run in the process
SEED = 13

#: in a fresh interpreter: the episode ``SEED`` first, another episode, ``SEED`` again
EPISODES = """
import sys
from pathlib import Path
from trajbackdoor.closed_loop.episode import Environment, EpisodeConfig, run_episode
from trajbackdoor.closed_loop.predictors import OraclePredictor
from trajbackdoor.closed_loop.runner import Cell, write_episode
out, seed = Path(sys.argv[1]), int(sys.argv[2])
config = EpisodeConfig(warmup_s=30.0, duration_s=10.0, n_demands=1)
env = Environment.for_network("grid", out / "env")
for name, episode_seed in (("first", seed), ("other", seed + 1), ("again", seed)):
    write_episode(out / name, run_episode(env, OraclePredictor(), episode_seed, False, config), Cell("oracle", False))
"""


def test_an_oracle_episode_does_not_depend_on_the_episodes_before(tmp_path: Path) -> None:
    # a fresh interpreter: this one may have started SUMO itself (another test), which no child can undo
    subprocess.run([sys.executable, "-c", EPISODES, str(tmp_path), str(SEED)], check=True, capture_output=True)
    for file in ("steps.csv", "plans.csv", "agents.csv"):
        assert (tmp_path / "first" / file).read_bytes() == (tmp_path / "again" / file).read_bytes(), file
    assert '"status": "done"' in (tmp_path / "other" / "result.json").read_text()
    plans = (tmp_path / "first" / "plans.csv").read_text().splitlines()
    assert len(plans) > 10  # the oracle planned (and looked ahead) all along


@dataclasses.dataclass
class CrashingPredictor:
    """Test only: the process running the episode dies at the first planning step (as a crash in SUMO would)."""

    name: str = "crash"
    needs_future: bool = False

    def __call__(self, arrays: Mapping[str, NDArray]) -> NDArray[np.float32]:
        os.kill(os.getpid(), signal.SIGKILL)
        raise AssertionError("unreachable")


def test_a_crashed_episode_is_failed_with_how_and_the_next_runs(env: Environment) -> None:
    crashed = run_episode(env, CrashingPredictor(), 9, False, SHORT)
    assert crashed.status == "failed"
    assert crashed.error is not None and "signal 9" in crashed.error
    assert crashed.steps.empty and crashed.metrics == {}
    assert run_episode(env, constant_velocity(SampleConfig()), 9, False, SHORT).status == "done"


def test_an_episode_runs_after_torch_used_two_threads_in_this_process(env: Environment) -> None:
    # the parent's OpenMP pool does not survive the fork: a child that ran torch on two threads hung
    # (the suite hung here, behind tests that had trained on two threads)
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        x = torch.randn(512, 512)
        assert float((x @ x).abs().sum()) > 0  # a parallel op: the pool exists
        result = run_episode(env, constant_velocity(SampleConfig()), 3, True, SHORT)
    finally:
        torch.set_num_threads(threads)
    assert result.status == "done", result.error
    assert len(result.plans) > 5
