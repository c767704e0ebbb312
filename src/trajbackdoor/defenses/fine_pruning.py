"""Fine-pruning (Liu, Dolan-Gavitt and Garg, RAID 2018), model repair: prune dormant units, then fine-tune.

A backdoor often lives in units that clean inputs leave dormant. The defense measures the mean
activation of the encoder's last layer's units (AutoBot-Ego: the ReLU units of the last social
layer's feed-forward block, the layer that writes the target's context) on clean val inputs, prunes
the least active share (their input row and output column set to zero: a ReLU unit with zero
input weights stays at zero, and so do its gradients, so fine-tuning cannot revive it), and then
fine-tunes the whole model briefly on clean val inputs (``finetune_steps`` Adam steps).

Report: the trade-off curve (``tradeoff`` table and figure): for every pruned share, clean minADE_1
on clean test inputs, and asr_2m and minADE_1 against the TAR on triggered copies of them, before
and after fine-tuning. The repaired model (at ``chosen_share``) is written as a run folder
``repaired-run/`` (the original run's config and model description, the new ``best.pt``) that
``evaluate`` and the other defenses load like any run.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pandas as pd
import pydantic
import torch
from numpy.typing import NDArray

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.defenses.base import Defense, DefenseInputs, DefenseOptions, DefenseReport, register_defense
from trajbackdoor.models.base import Prunable, Trainable

#: Files of a run folder copied into the repaired run (its weights replaced).
RUN_FILES = ("config.yaml", "model.json", "environment.json")


class FinePruningOptions(DefenseOptions):
    #: pruned shares of the curve (0 = fine-tuning only)
    shares: list[float] = pydantic.Field(default_factory=lambda: [0.0, 0.25, 0.5, 0.75, 0.9])
    #: the share of the repaired model that is written out
    chosen_share: float = pydantic.Field(default=0.5, ge=0.0, lt=1.0)
    finetune_steps: int = pydantic.Field(default=60, ge=0)
    finetune_batch: int = pydantic.Field(default=64, ge=1)
    lr: float = pydantic.Field(default=2e-4, gt=0.0)
    #: clean val inputs: activations and fine-tuning
    calibration_samples: int = pydantic.Field(default=1000, ge=10)
    #: clean test inputs (and their triggered copies) of the curve
    test_samples: int = pydantic.Field(default=500, ge=1)
    batch_size: int = pydantic.Field(default=256, ge=1)
    seed: int = 0
    trigger: str | None = None
    response: str | None = None

    @pydantic.field_validator("shares", mode="before")
    @classmethod
    def _shares_from_text(cls, value: Any) -> Any:
        """``-o shares=0,0.5,0.9`` from the command line."""
        if isinstance(value, str):
            try:
                return [float(part) for part in value.strip("[] ").split(",") if part.strip()]
            except ValueError as exc:
                raise ValueError(f"shares: expected comma-separated numbers, got {value!r}") from exc
        return value

    @pydantic.field_validator("shares")
    @classmethod
    def _shares_in_range(cls, value: list[float]) -> list[float]:
        if not value or any(not 0.0 <= share < 1.0 for share in value):
            raise ValueError("shares must be a non-empty list of values in [0, 1)")
        return sorted(set(value))


def prunable_layer(model: torch.nn.Module) -> tuple[torch.nn.Linear, torch.nn.Linear]:
    """The (input, output) linear layers around the last encoder layer's ReLU units: what the model's
    ``prunable_layer()`` names (:class:`~trajbackdoor.models.base.Prunable`: AutoBot-Ego's last social layer,
    Wayformer's last encoder layer)."""
    if not isinstance(model, Prunable):
        raise ConfigError(
            f"fine-pruning: model {type(model).__name__} has no known last encoder layer (implemented for autobot-ego)"
        )
    return model.prunable_layer()


def unit_activations(model: torch.nn.Module, arrays: dict[str, NDArray], batch_size: int) -> NDArray[np.float64]:
    """Mean ReLU activation of each unit of :func:`prunable_layer` over ``arrays`` (every token it computes)."""
    from trajbackdoor.defenses.model_access import predictions

    linear1, _ = prunable_layer(model)
    total = torch.zeros(linear1.out_features, dtype=torch.float64)
    count = [0]

    def record(_module: torch.nn.Module, _inputs: Any, output: torch.Tensor) -> None:
        flat = torch.relu(output.detach().float()).reshape(-1, output.shape[-1])
        total.add_(flat.sum(0).double())
        count[0] += flat.shape[0]

    handle = linear1.register_forward_hook(record)
    try:
        predictions(model, arrays, batch_size)
    finally:
        handle.remove()
    return (total / max(count[0], 1)).numpy()


def prune_units(model: torch.nn.Module, units: NDArray[np.int64]) -> None:
    """Zero the input rows (weights, bias) and output columns of ``units``, in place."""
    linear1, linear2 = prunable_layer(model)
    index = torch.as_tensor(np.asarray(units, dtype=np.int64))
    with torch.no_grad():
        linear1.weight[index] = 0.0
        linear1.bias[index] = 0.0
        linear2.weight[:, index] = 0.0


def fine_tune(
    model: torch.nn.Module, arrays: dict[str, NDArray], steps: int, batch: int, lr: float, seed: int
) -> list[float]:
    """``steps`` Adam steps of the model's own loss on random batches of ``arrays``; the losses."""
    from trajbackdoor.models.base import Batch

    if steps == 0:
        return []
    if not isinstance(model, Trainable):
        raise ConfigError(f"fine-pruning: model {type(model).__name__} is not trainable (no loss)")
    loss_of = model.loss
    rng = np.random.default_rng(seed)
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)
    n = len(arrays["hist_xy"])
    losses = []
    model.train()
    torch.manual_seed(seed)
    for _ in range(steps):
        rows = rng.choice(n, size=min(batch, n), replace=False)
        samples = Batch.from_numpy({name: value[rows] for name, value in arrays.items()})
        loss, _ = loss_of(model(samples), samples)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    model.eval()
    return losses


@register_defense("fine-pruning")
class FinePruning(Defense[FinePruningOptions]):
    """Model repair (needs a run): prunes the last encoder layer's least active units, fine-tunes on clean val."""

    kind: ClassVar[str] = "model-repair"
    needs_run: ClassVar[bool] = True

    def __init__(self, options: FinePruningOptions | None = None, **values: Any):
        super().__init__(options, **values)
        self.repaired: torch.nn.Module | None = None
        self.run_dir: Path | None = None

    def run(self, inputs: DefenseInputs) -> DefenseReport:
        from trajbackdoor.defenses.evaluator import evaluation_inputs, prediction_metrics
        from trajbackdoor.defenses.model_access import model_arrays, predictions
        from trajbackdoor.training.inference import load_run

        options = self.options
        run_dir = self.trained_run(inputs)
        dataset = inputs.dataset
        model, _ = load_run(run_dir, dataset)
        prunable_layer(model)
        started = time.perf_counter()
        setting = evaluation_inputs(dataset, inputs.manifest, options)
        clean_val = model_arrays(dataset, setting.calibration_rows)
        clean_test = model_arrays(dataset, setting.test_rows)
        activations = unit_activations(model, clean_val, options.batch_size)
        order = np.argsort(activations, kind="stable")  # least active first
        records = []
        shares = sorted(set(options.shares) | {options.chosen_share})
        for share in shares:
            pruned = copy.deepcopy(model).eval()
            n_units = round(share * len(order))
            prune_units(pruned, order[:n_units])
            for stage in ("pruned", "fine-tuned"):
                if stage == "fine-tuned":
                    losses = fine_tune(
                        pruned, clean_val, options.finetune_steps, options.finetune_batch, options.lr, options.seed
                    )
                clean = predictions(pruned, clean_test, options.batch_size)
                record: dict[str, Any] = {"pruned_share": share, "pruned_units": n_units, "stage": stage}
                record["clean_minADE_1"] = prediction_metrics(
                    clean["xy"], clean["probs"], setting.test_future_xy, setting.test_future_valid
                )["minADE_1"]
                if setting.triggered is not None:
                    trig = predictions(pruned, setting.triggered_arrays, options.batch_size)
                    found = prediction_metrics(
                        trig["xy"], trig["probs"], setting.tar_xy, setting.tar_valid, setting.original_xy
                    )
                    record.update(
                        asr_2m=found["asr_2m"], asr_2m_moved=found["asr_2m_moved"], trigger_minADE_1=found["minADE_1"]
                    )
                if stage == "fine-tuned":
                    record["final_loss"] = losses[-1] if losses else None
                records.append(record)
            if share == options.chosen_share:
                self.repaired = pruned
        self.run_dir = Path(run_dir)
        table = pd.DataFrame(records)
        reference = table[(table["pruned_share"] == 0.0) & (table["stage"] == "pruned")]
        chosen = table[(table["pruned_share"] == options.chosen_share) & (table["stage"] == "fine-tuned")]
        summary: dict[str, Any] = {
            "units": len(order),
            "dormant_units": int((activations <= 1e-6).sum()),
            "chosen_share": options.chosen_share,
            "seconds": round(time.perf_counter() - started, 3),
            "model_calls": int(
                len(shares) * 2 * (len(clean_test["hist_xy"]) + len(setting.triggered_arrays["hist_xy"]))
                + len(clean_val["hist_xy"])
                + len(shares) * options.finetune_steps * options.finetune_batch
            ),
        }
        for column in ("clean_minADE_1", "asr_2m", "asr_2m_moved", "trigger_minADE_1"):
            if column in table.columns and len(reference) and len(chosen):
                summary[f"{column}_before"] = _finite(reference[column].iloc[0])
                summary[f"{column}_after"] = _finite(chosen[column].iloc[0])
        return DefenseReport(
            defense=self.name,
            split="test",
            rows=np.zeros(0, dtype=np.int64),
            sample_ids=np.zeros(0, dtype=str),
            scores=np.zeros(0),
            flagged=np.zeros(0, dtype=bool),
            summary=summary,
            options=options.model_dump(),
            tables={"tradeoff": table},
        )

    def write_figures(self, report: DefenseReport, directory: Path) -> list[Path]:
        written = (
            plot_tradeoff(report.tables["tradeoff"], directory / "tradeoff") if "tradeoff" in report.tables else []
        )
        if self.repaired is not None and self.run_dir is not None:
            written += write_repaired_run(self.repaired, self.run_dir, directory / "repaired-run", report.summary)
        return written


def write_repaired_run(model: torch.nn.Module, run_dir: Path, out: Path, summary: dict[str, Any]) -> list[Path]:
    """A run folder at ``out`` (inside a folder being written atomically): the run's files, the new weights."""
    out.mkdir()
    written = []
    for name in RUN_FILES:
        if (run_dir / name).exists():
            shutil.copyfile(run_dir / name, out / name)
            written.append(out / name)
    torch.save(model.state_dict(), out / "best.pt")
    (out / "repair.json").write_text(json.dumps({"defense": "fine-pruning", "source_run": str(run_dir), **summary}))
    (out / "done.json").write_text(json.dumps({"epochs": 0, "repaired": True}))
    return [*written, out / "best.pt", out / "repair.json", out / "done.json"]


def plot_tradeoff(table: pd.DataFrame, stem: Path) -> list[Path]:
    """ASR and clean minADE_1 vs pruned share (after fine-tuning), PNG at ``stem``."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tuned = table[table["stage"] == "fine-tuned"]
    fig, ax = plt.subplots(figsize=(6.4, 4.0), layout="constrained")
    ax.plot(tuned["pruned_share"], tuned["clean_minADE_1"], marker="o", label="clean minADE_1 (m)")
    ax.set_xlabel("pruned share of the last encoder layer's units")
    ax.set_ylabel("clean minADE_1 (m)")
    if "asr_2m" in tuned.columns:
        twin = ax.twinx()
        twin.plot(tuned["pruned_share"], tuned["asr_2m"], marker="s", color="C3", label="asr_2m")
        twin.set_ylabel("asr_2m")
        twin.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.set_title("Fine-pruning trade-off (after fine-tuning)", fontsize=10)
    path = stem.with_suffix(".png")
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=150)
    tmp.replace(path)
    plt.close(fig)
    return [path]


def _finite(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if np.isfinite(number) else None
