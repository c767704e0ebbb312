"""The paper's masking defense as a registered defense: retrain the run with a masking noise, measure the backdoor.

The noise functions themselves live in :mod:`~trajbackdoor.defenses.masking` (``train --noise``);
this defense makes them comparable with the others: ``defend masking --data D --run R --out O``
trains R's config again on D (same model, schedule, seed and budget) with ``noise`` on the training
batches (default ``mask-agents``, the variant the paper gives numbers for) and reports the backdoor
before (R) and after (the noised run) on the inputs every model-needing defense is scored on. It
flags nothing (no detection figures). The noised run is written as ``retrained-run/`` in the
output folder.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

from trajbackdoor.defenses.base import Defense, DefenseInputs, DefenseOptions, DefenseReport, register_defense
from trajbackdoor.defenses.retrain import EffectOptions


class MaskingOptions(DefenseOptions, EffectOptions):
    """The noise to train with, and the effect's evaluation inputs (:class:`EffectOptions`, shared with the others)."""

    noise: Literal["drop-past", "mask-half-past", "mask-agents"] = "mask-agents"


@register_defense("masking")
class MaskingNoise(Defense[MaskingOptions]):
    """Training-side (needs a run): retrains the run's config with masking noise (the paper's masking)."""

    kind: ClassVar[str] = "training-side"
    needs_run: ClassVar[bool] = True

    def __init__(self, options: MaskingOptions | None = None, **values: Any):
        super().__init__(options, **values)
        self.trained: Path | None = None
        self.scratch: Path | None = None  # the temporary folder of a run without a training_dir

    def run(self, inputs: DefenseInputs) -> DefenseReport:
        from trajbackdoor.defenses.retrain import backdoor_effect, retrain_run, training_calls

        options = self.options
        run_dir = self.trained_run(inputs)
        from trajbackdoor.training.inference import load_run

        load_run(run_dir, inputs.dataset)  # shapes checked before hours of training
        effect = EffectOptions(**options.model_dump(exclude={"noise"}))
        started = time.perf_counter()
        overrides = {"noise": options.noise}
        if inputs.training_dir is not None:  # kept between attempts: a killed one's run continues
            trained = retrain_run(run_dir, inputs.dataset.path, inputs.training_dir, overrides, resume=True)
        else:
            self.scratch = Path(tempfile.mkdtemp(prefix="trajbackdoor-masking-"))
            try:
                trained = retrain_run(run_dir, inputs.dataset.path, self.scratch / "run", overrides)
            except BaseException:
                shutil.rmtree(self.scratch, ignore_errors=True)
                raise
        train_s = time.perf_counter() - started
        before = backdoor_effect(run_dir, inputs.dataset, effect)
        after = backdoor_effect(trained, inputs.dataset, effect)
        self.trained = trained
        calls = training_calls(trained)
        summary: dict[str, Any] = {
            "noise": options.noise,
            **{f"{key}_before": value for key, value in before.items() if key != "model_calls"},
            **{f"{key}_after": value for key, value in after.items() if key != "model_calls"},
            "train_seconds": round(train_s, 3),
            "training_model_calls": calls,
            "model_calls": calls + int(before["model_calls"]) + int(after["model_calls"]),
            "seconds": round(time.perf_counter() - started, 3),
        }
        if summary.get("clean_minADE_1_before"):
            summary["clean_minADE_1_rise"] = summary["clean_minADE_1_after"] / summary["clean_minADE_1_before"] - 1.0
        return DefenseReport(
            defense=self.name,
            split="test",
            rows=np.zeros(0, dtype=np.int64),
            sample_ids=np.zeros(0, dtype=str),
            scores=np.zeros(0),
            flagged=np.zeros(0, dtype=bool),
            summary={k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in summary.items()},
            options=options.model_dump(),
        )

    def write_figures(self, report: DefenseReport, directory: Path) -> list[Path]:
        """Moves the noised run into ``directory/retrained-run`` (its config.yaml keeps the ``out`` it
        was trained in, the scratch folder or the training_dir: a run is loaded by its folder, wherever it lies)."""
        if self.trained is None:
            return []
        from trajbackdoor.defenses.retrain import RETRAINED_RUN

        target = directory / RETRAINED_RUN
        shutil.move(str(self.trained), str(target))
        if self.scratch is not None:
            shutil.rmtree(self.scratch, ignore_errors=True)
        self.trained = self.scratch = None
        return [target]
