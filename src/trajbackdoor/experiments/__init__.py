"""Experiments: the paper's figures as named grids of runs, a resumable runner and its executors.

- :mod:`~trajbackdoor.experiments.tasks`: the work as a DAG of nodes (dataset -> poison -> train ->
  evaluate/defend), each keyed by the hash of its resolved config and cached on disk;
- :mod:`~trajbackdoor.experiments.recipes`: the paper's figures as grids (docs/method.md, "Experiments"), four scales;
- :mod:`~trajbackdoor.experiments.runner`: expands a recipe, runs what is not done, writes the table;
- :mod:`~trajbackdoor.experiments.executors`: in-process, local processes, Ray.
"""

from __future__ import annotations

from trajbackdoor.experiments.recipes import RECIPES, SCALES, Run, expand_recipe
from trajbackdoor.experiments.runner import GridSummary, load_results_table, run_grid, run_recipe

__all__ = [
    "RECIPES",
    "SCALES",
    "GridSummary",
    "Run",
    "expand_recipe",
    "load_results_table",
    "run_grid",
    "run_recipe",
]
