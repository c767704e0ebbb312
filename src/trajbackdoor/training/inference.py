"""Inference: a trained run's model with its best or last weights, and its predictions on data.

Evaluation, defenses and diagnostics run a model through here, not through the training module:
loading a run needs neither Lightning nor the training loop.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from numpy.typing import NDArray

from trajbackdoor.core.console import plain_track
from trajbackdoor.core.errors import ConfigError, DataError, ModelError
from trajbackdoor.data.torch_data import ArraySource, BatchedSamples, BatchSampler, describe, source_length
from trajbackdoor.models.base import Batch
from trajbackdoor.training.config import (
    BEST_FILE,
    MODEL_FILE,
    WEIGHTS,
    TrainConfig,
    build_model,
    check_compatible,
    read_config,
)

#: What a step of :func:`batched_outputs` keeps of a batch.
Output = TypeVar("Output")


def weights_file(run_dir: str | Path, weights: str = "best") -> Path:
    """The state_dict file of ``weights`` (``best`` or ``last``) of a run; a clear error when it is missing."""
    if weights not in WEIGHTS:
        raise ConfigError(f"--weights: unknown weights {weights!r}; use one of {list(WEIGHTS)}")
    if not Path(run_dir).is_dir():
        raise ModelError(f"{run_dir}: no such run directory")
    path = Path(run_dir) / f"{weights}.pt"
    if not path.exists():
        if weights == "last" and (Path(run_dir) / BEST_FILE).exists():
            raise ModelError(f"{path}: missing; this run keeps only its best weights (trained before last.pt was kept)")
        raise ModelError(f"{path}: missing; the run has not finished an epoch (resume it with --resume)")
    return path


def weights_info(run_dir: str | Path, weights: str = "best") -> dict[str, Any]:
    """What identifies ``weights`` of a run: which, the epoch (from ``<which>.json``) and the file's sha256.

    Evaluations record it, so that results of weights a resumed run has since replaced are recognised.
    """
    import hashlib

    path = weights_file(run_dir, weights)
    record_path = path.with_suffix(".json")
    epoch: int | None = None
    if record_path.exists():
        try:
            epoch = int(json.loads(record_path.read_text())["epoch"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise ModelError(f"{record_path}: unreadable weights record ({exc})") from exc
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return {"weights": weights, "epoch": epoch, "sha256": digest}


def load_run(
    run_dir: str | Path, dataset: ArraySource | None = None, weights: str = "best"
) -> tuple[torch.nn.Module, TrainConfig]:
    """The model of a run with its ``best`` (default) or ``last`` weights (eval mode), and the run's config.

    Reads ``best.pt`` / ``last.pt`` with ``torch.load(weights_only=True)``. Given ``dataset``, checks
    that its shapes are those the model was trained on. Every failure is a :class:`ModelError` naming
    the file (``last`` on a run that kept only its best weights included).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ModelError(f"{run_dir}: no such run directory")
    config = read_config(run_dir)
    info_path = run_dir / MODEL_FILE
    if not info_path.exists():
        raise ModelError(f"{info_path}: missing (not a training run directory)")
    try:
        info = json.loads(info_path.read_text())
        name, kwargs = info["name"], dict(info["kwargs"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ModelError(f"{info_path}: unreadable model description ({exc})") from exc
    if dataset is not None:
        check_compatible(config.shapes, dataset, str(run_dir))
    checkpoint = weights_file(run_dir, weights)
    from trajbackdoor.training.safe_load import load_weights_only

    state = load_weights_only(checkpoint, "weights")  # one line on failure, without torch's advice
    if not isinstance(state, dict):
        raise ModelError(f"{checkpoint}: expected a state_dict, found {type(state).__name__}")
    model = build_model(name, kwargs)
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise ModelError(f"{checkpoint}: weights do not fit model {name!r} ({str(exc).splitlines()[0]})") from exc
    return model.eval(), config


def predict(
    model: torch.nn.Module,
    data: ArraySource,
    indices: NDArray[np.integer] | Sequence[int] | None = None,
    batch_size: int = 256,
    config: TrainConfig | None = None,
    device: str | torch.device = "cpu",
    progress: bool = False,
) -> dict[str, NDArray]:
    """Predictions for ``indices`` of ``data`` (a Dataset or a mapping name -> array), in that order.

    Returns ``xy [N, K, T, 2]`` (float32, target frame, metres) and ``probs [N, K]``. Given the
    run's ``config``, the data's shapes are checked against the model's first. NaN inputs raise
    :class:`DataError` naming the array and sample.
    """
    if config is not None:
        check_compatible(config.shapes, data, f"model {config.model!r}")
    n_total = source_length(data)
    indices = np.arange(n_total, dtype=np.int64) if indices is None else np.asarray(indices, dtype=np.int64)
    if len(indices) and (indices.min() < 0 or indices.max() >= n_total):
        raise DataError(f"{describe(data)}: sample index out of range for {n_total} samples")

    def step(batch: Batch) -> tuple[NDArray, NDArray]:
        prediction = model(batch)
        return prediction.xy.float().cpu().numpy(), prediction.probs.float().cpu().numpy()

    parts = batched_outputs(model, data, indices, step, batch_size, device, progress)
    if not parts:
        raise DataError(f"{describe(data)}: no samples to predict")
    xy_parts, prob_parts = zip(*parts, strict=True)
    return {"xy": np.concatenate(xy_parts).astype(np.float32), "probs": np.concatenate(prob_parts).astype(np.float32)}


def batched_outputs(
    model: torch.nn.Module,
    data: ArraySource,
    indices: NDArray[np.integer],
    step: Callable[[Batch], Output],
    batch_size: int = 256,
    device: str | torch.device = "cpu",
    progress: bool = False,
) -> list[Output]:
    """``step(batch)`` over ``indices`` of ``data`` in order, batch by batch: the project's one inference loop.

    The model is in eval mode and inference mode for the loop and back in its own mode after it;
    ``step`` gets each batch on ``device`` and returns what to keep of it (predictions, embeddings,
    attention weights), so that predicting and every defense's model access share one loop.
    """
    samples = BatchedSamples(data)
    sampler = BatchSampler(indices, batch_size, shuffle=False)
    outputs: list[Output] = []
    was_training = model.training
    model.eval().to(device)
    try:
        with torch.inference_mode():
            for chunk in _progress(sampler, len(sampler), progress, "predict"):
                outputs.append(step(samples[chunk].to(device)))
    finally:
        model.train(was_training)
    return outputs


def _progress(items: Iterable[Any], total: int, enabled: bool, label: str) -> Iterable[Any]:
    if not enabled:
        return items

    return plain_track(items, label, total=total)
