"""Counterfactual agent removal on the training data: a poisoned row is an input with the trigger in it.

The test-time defense (:mod:`~trajbackdoor.defenses.counterfactual`) asks of one input: which neighbour,
removed, moves the model's prediction in a way no clean agent at that place does? A poisoned training
row holds the trigger, and a model that learned the backdoor reacts to it there as on a test input, so
the same score, computed with the model trained on the data, flags training rows.

What the defender has: the (possibly poisoned) training data and the model trained on it, no clean
data it can trust. So the clean statistics (the relevance bins' tails, the threshold) are fitted on a
seeded subset of the examined split itself. At the ratios an attacker would use (5-10 %) the poisoned
rows are a minority of that subset, and the bins' tails are high quantiles of per-agent shifts over
thousands of agents, which a few per cent of triggers move little; the ``causal`` score counts every
forward move of the prediction when an agent behind the target is removed without any calibration.
The manifest is read only to report, never to fit or flag.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import pydantic
import torch
from numpy.typing import NDArray

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.defenses.base import Defense, DefenseInputs, DefenseOptions, DefenseReport, register_defense
from trajbackdoor.defenses.counterfactual import CounterfactualOptions, CounterfactualRemoval
from trajbackdoor.defenses.model_access import BATCH_SIZE, model_arrays


class CounterfactualDataOptions(DefenseOptions):
    """The test-time defense's scoring options (no test inputs, no trigger: the data is what is examined)."""

    score: Literal["causal", "relevance", "uncertainty", "naive"] = "causal"
    #: share of the calibration rows whose score passes the threshold
    false_alarm_rate: float = pydantic.Field(default=0.05, gt=0.0, lt=1.0)
    #: seeded rows of the examined split that the clean statistics and the threshold are fitted on
    calibration_samples: int = pydantic.Field(default=500, ge=10)
    #: at most this many seeded rows of the split are examined (None: all of them)
    max_samples: int | None = pydantic.Field(default=None, ge=1)
    batch_size: int = pydantic.Field(default=BATCH_SIZE, ge=1)
    #: inputs per block; each block is one forward over its (input, neighbour) pairs
    block_samples: int = pydantic.Field(default=128, ge=1)
    seed: int = 0


def counterfactual_scores(
    model: torch.nn.Module, arrays: dict[str, NDArray], options: CounterfactualDataOptions
) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.int64], dict[str, Any]]:
    """Scores ``[N]``, flags ``[N]`` and suspect slots ``[N]`` of ``arrays``, fitted on a seeded subset of them.

    Returns the calibration record too (threshold, subset size, model calls).
    """
    n = len(arrays["hist_xy"])
    if n == 0:
        raise ConfigError("counterfactual-data: the split has no samples")
    shared = set(CounterfactualOptions.model_fields) & set(CounterfactualDataOptions.model_fields)
    removal = CounterfactualRemoval(**{k: v for k, v in options.model_dump().items() if k in shared})
    rng = np.random.default_rng(options.seed)
    fit_rows = np.sort(rng.choice(n, size=min(options.calibration_samples, n), replace=False))
    calibration = removal.calibrate(model, {name: value[fit_rows] for name, value in arrays.items()})
    examined = removal.examine(model, arrays)
    calibration = {**calibration, "examine_model_calls": examined.model_calls}
    return examined.scores, examined.flagged, examined.suspect_slot, calibration


@register_defense("counterfactual-data")
class CounterfactualData(Defense[CounterfactualDataOptions]):
    """Data-side: flags training rows whose prediction (by the model trained on them) one neighbour moves abnormally."""

    needs_run = True
    kind = "data-side"

    def run(self, inputs: DefenseInputs) -> DefenseReport:
        from trajbackdoor.training.inference import load_run

        if inputs.run_dir is None:
            raise ConfigError(f"defense {self.name!r} needs the run trained on the data (--run)")
        options = self.options
        rows = inputs.rows()
        if options.max_samples is not None and options.max_samples < len(rows):
            chosen = np.random.default_rng(options.seed).choice(len(rows), size=options.max_samples, replace=False)
            rows = rows[np.sort(chosen)]
        model, _ = load_run(inputs.run_dir, inputs.dataset)
        scores, flagged, suspect, calibration = counterfactual_scores(
            model, model_arrays(inputs.dataset, rows), options
        )
        summary: dict[str, Any] = {
            "n_samples": len(rows),
            "n_judged": int(np.isfinite(scores).sum()),
            "n_flagged": int(flagged.sum()),
            **calibration,
            # samples forwarded through the model: calibration and examination, each with its removals
            "model_calls": int(calibration["calibration_model_calls"] + calibration["examine_model_calls"]),
        }
        if inputs.manifest is not None:
            summary["n_poisoned"] = int(np.isin(rows, inputs.poisoned_rows()).sum())
        return DefenseReport(
            defense=self.name,
            split=inputs.split,
            rows=rows,
            sample_ids=inputs.dataset.meta["sample_id"].to_numpy(dtype=str)[rows],
            scores=scores.astype(np.float64),
            flagged=flagged,
            summary=summary,
            options=options.model_dump(),
            columns={"suspect_slot": suspect.astype(np.int64)},
        )
