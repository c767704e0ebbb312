"""The tiny experiment grid shared by test_experiments.py and test_report.py, computed once per session.

The grid is ``paper --scale tiny --only response=brake``: the tiny SUMO dataset, five tiny models
(clean K = 1 and K = 5, composite/brake at 30 % with K = 1 and K = 5, spatial-front/brake at 30 %),
the protocol, the qualitative scenes, the off-road and clustering defenses: every node kind, about
20 nodes. It runs through the Ray executor (a local Ray instance of 2 CPUs); the kill-and-resume test
reruns it through the local executor and compares the tables.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

RECIPE = "paper"
SCALE = "tiny"
ONLY = {"response": "brake"}
CLI_ARGS = ["experiment", "run", RECIPE, "--scale", SCALE, "--only", "response=brake", "--threads", "1"]

_RAY_RESULTS: dict[str, Path] = {}


def cli(args: list[str], **kwargs: object) -> subprocess.Popen[bytes]:
    """Start ``trajbackdoor ARGS`` in a new session (so the test can kill it and all its workers)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "trajbackdoor.cli.app", *args], start_new_session=True, env=env, **kwargs
    )  # type: ignore[call-overload]


def ray_results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny grid run uninterrupted through the Ray executor (once per test session)."""
    if "out" not in _RAY_RESULTS:
        from trajbackdoor.experiments.runner import run_recipe

        out = tmp_path_factory.mktemp("ray-results")
        summary = run_recipe(RECIPE, SCALE, out, executor="ray", jobs=2, threads=1, progress=False, only=ONLY)
        assert summary.ok, summary.failed
        _RAY_RESULTS["out"] = out
    return _RAY_RESULTS["out"]
