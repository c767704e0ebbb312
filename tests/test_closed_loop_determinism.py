"""Same seed, same episode bytes, whatever the process ran before (the oracle's look-ahead included).

SUMO keeps state across ``start``/``close`` within one process that ``loadState`` (the oracle's
look-ahead) depends on: before episodes ran in children forked from a process that never starts SUMO,
an oracle episode run after another one differed from the same seed run first.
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
from trajbackdoor.closed_loop.predictors import OraclePredictor, constant_velocity
from trajbackdoor.closed_loop.runner import Cell, write_episode
from trajbackdoor.core import processes
from trajbackdoor.data.dataset import SampleConfig

#: short episodes: 30 s of background traffic, 10 s of scenario
SHORT = EpisodeConfig(warmup_s=30.0, duration_s=10.0, n_demands=1)


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Environment:
    return Environment.for_network("grid", tmp_path_factory.mktemp("closed-loop-determinism"))


#: an oracle seed whose episode, before the fix, changed when another episode had run in the process
SEED = 13

#: the same episode in a fresh interpreter: its first SUMO simulation
ALONE = """
import sys
from pathlib import Path
from trajbackdoor.closed_loop.episode import Environment, EpisodeConfig, run_episode
from trajbackdoor.closed_loop.predictors import OraclePredictor
from trajbackdoor.closed_loop.runner import Cell, write_episode
config = EpisodeConfig(warmup_s=30.0, duration_s=10.0, n_demands=1)
env = Environment.for_network("grid", Path(sys.argv[1]) / "env")
result = run_episode(env, OraclePredictor(), int(sys.argv[2]), False, config)
write_episode(Path(sys.argv[1]) / "alone", result, Cell("oracle", False))
"""


def test_an_oracle_episode_does_not_depend_on_the_episodes_before(env: Environment, tmp_path: Path) -> None:
    subprocess.run([sys.executable, "-c", ALONE, str(tmp_path), str(SEED)], check=True, capture_output=True)
    oracle = OraclePredictor()
    other = run_episode(env, oracle, SEED + 1, False, SHORT)  # another episode first, in this process
    assert other.status == "done", other.error
    write_episode(tmp_path / "after", run_episode(env, oracle, SEED, False, SHORT), Cell("oracle", False))
    for file in ("steps.csv", "plans.csv", "agents.csv"):
        assert (tmp_path / "alone" / file).read_bytes() == (tmp_path / "after" / file).read_bytes(), file
    plans = (tmp_path / "alone" / "plans.csv").read_text().splitlines()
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
    assert processes.descendants() == [] or all(not processes.alive(p) for p in processes.descendants())
    assert run_episode(env, constant_velocity(SampleConfig()), 9, False, SHORT).status == "done"
