"""The backdoored model with a test-time defense in the loop: counterfactual agent removal, online.

The defense (:class:`~trajbackdoor.defenses.counterfactual.CounterfactualRemoval`) is calibrated
once, before any episode, on clean inputs the defender trusts (a seeded subset of the val split of
a clean dataset, without any row an attack manifest touched); then every planning step's batch
goes through ``examine``: a flagged input is predicted again without its most suspicious agent,
an unflagged one keeps the model's own prediction (the same forward). The wrapper remembers which
inputs of its last call were flagged, so the episode trace can say when the defense fired.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trajbackdoor.closed_loop.predictors import ModelPredictor, run_predictor
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.data.dataset import SampleConfig
from trajbackdoor.training.config import check_compatible

#: The defenses the closed loop can put in front of the ego's model.
DEFENSES = ("counterfactual",)


@dataclass
class DefendedPredictor:
    """A model predictor behind a calibrated test-time defense (most probable mode of the mitigated prediction)."""

    name: str
    inner: ModelPredictor
    defense: Any  # a calibrated TestTimeDefense
    needs_future: bool = False
    #: ``[N]`` which inputs of the last call the defense flagged (None before the first call)
    last_flagged: NDArray[np.bool_] | None = field(default=None, repr=False)

    def __call__(self, arrays: Mapping[str, NDArray]) -> NDArray[np.float32]:
        if self.inner.config is not None:
            check_compatible(self.inner.config.shapes, dict(arrays), f"model {self.inner.config.model!r}")
        exam = self.defense.examine(self.inner.model, dict(arrays))
        self.last_flagged = np.asarray(exam.flagged, dtype=bool)
        best = np.argmax(exam.probs, axis=1)
        return np.asarray(exam.xy[np.arange(len(best)), best], dtype=np.float32)


def calibration_arrays(data: str | Path, samples: int = 500, seed: int = 0) -> dict[str, NDArray]:
    """The model's arrays of ``samples`` seeded clean val rows of ``data`` (rows a manifest touched excluded)."""
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.defenses.base import poisoned_rows
    from trajbackdoor.defenses.model_access import model_arrays

    dataset = load_dataset(data)
    rows = dataset.split_indices("val")
    rows = rows[~np.isin(rows, poisoned_rows(dataset.manifest))]
    if len(rows) == 0:
        raise ConfigError(f"{data}: the val split has no clean sample to calibrate the defense on")
    if samples < len(rows):
        rows = np.sort(np.random.default_rng(seed).choice(rows, size=samples, replace=False))
    return model_arrays(dataset, rows)


def defended_predictor(
    run_dir: str | Path,
    defense_name: str,
    calibration_data: str | Path,
    config: SampleConfig,
    name: str = "defended",
    options: Mapping[str, Any] | None = None,
) -> DefendedPredictor:
    """A trained run behind ``defense_name``, calibrated on the clean val split of ``calibration_data``."""
    if defense_name not in DEFENSES:
        raise ConfigError(f"unknown closed-loop defense {defense_name!r}; choose one of {', '.join(DEFENSES)}")
    from trajbackdoor.defenses.counterfactual import CounterfactualRemoval

    inner = run_predictor(run_dir, name, config)
    defense = CounterfactualRemoval(**dict(options or {}))
    arrays = calibration_arrays(calibration_data, defense.options.calibration_samples, defense.options.seed)
    if inner.config is not None:
        check_compatible(inner.config.shapes, arrays, f"model {inner.config.model!r}")
    defense.calibrate(inner.model, arrays)
    return DefendedPredictor(name, inner, defense)
