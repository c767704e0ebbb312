"""The short way through the pipeline: simulate, load, poison, train, evaluate, defend.

Each function is a thin call of the library function it names, with the defaults a first run
wants; the README's Python example uses these. Reach for the library functions themselves
(named in each docstring) for every option. Imports are inside the functions so that
``import trajbackdoor`` stays cheap (torch and Lightning load on the first ``train``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from trajbackdoor.core.errors import ConfigError

if TYPE_CHECKING:
    from trajbackdoor.data.dataset import Dataset
    from trajbackdoor.defenses.runner import DefenseOutcome


def _path(data: Dataset | str | Path) -> Path:
    """The directory of a dataset given as an opened :class:`Dataset` or a path."""
    return Path(data.path) if hasattr(data, "path") else Path(data)


def simulate(out: str | Path, preset: str = "tiny", network: str = "grid", seed: int = 0) -> Path:
    """Simulate SUMO traffic on ``network`` and write a train/val/test dataset to ``out``.

    ``preset``: ``tiny`` (~1.2k training samples, seconds), ``demo`` or ``paper``. Calls
    :func:`trajbackdoor.data.sources.sumo.simulate_dataset` with
    :func:`~trajbackdoor.data.sources.sumo.split_minutes`.
    """
    from trajbackdoor.data.sources.sumo import simulate_dataset, split_minutes

    return simulate_dataset(out, network=network, minutes=split_minutes(network, preset=preset), seed=seed)


def poison(
    data: Dataset | str | Path,
    trigger: str,
    response: str,
    ratio: float,
    out: str | Path,
    seed: int = 0,
    **options: Any,
) -> Path:
    """Poison ``ratio`` of the train and val splits with ``trigger`` + ``response``; the overlay goes to ``out``.

    Calls :func:`trajbackdoor.attack.poison.poison_dataset` (``options``: its keywords, e.g.
    ``split="train"``, ``trigger_params={...}``, ``allow_fewer=True``). The clean data is not written to.
    """
    from trajbackdoor.attack.poison import poison_dataset

    return poison_dataset(data, trigger, response, ratio, seed, out, **options)


def train(
    data: Dataset | str | Path,
    out: str | Path,
    scale: str = "demo",
    modes: int = 1,
    seed: int = 0,
    **config: Any,
) -> Path:
    """Train the model of ``scale`` on ``data`` into the run directory ``out``; returns it.

    ``scale`` (``tiny``, ``demo``, ``long``, ``paper``: :data:`trajbackdoor.experiments.recipes.SCALES`)
    gives the model, its options and the schedule the experiment grids use; ``config`` overrides any
    :class:`~trajbackdoor.training.config.TrainConfig` field (``epochs=5``, ``model="wayformer"``, ...).
    Calls :func:`trajbackdoor.training.trainer.train`.
    """
    from trajbackdoor.experiments.recipes import get_scale
    from trajbackdoor.training.config import TrainConfig
    from trajbackdoor.training.trainer import train as train_run

    chosen = get_scale(scale)
    values: dict[str, Any] = {
        "model": chosen.model["model"],
        "preset": chosen.model.get("preset", "small"),
        "model_options": dict(chosen.model.get("model_options", {})),
        **dict(chosen.train),
        "modes": modes,
        "seed": seed,
        "progress": False,
        **config,
    }
    try:
        train_config = TrainConfig(data=_path(data), out=Path(out), **values)
    except Exception as exc:  # pydantic.ValidationError: say which field
        raise ConfigError(f"train: invalid training config ({exc})") from exc
    return train_run(train_config)


def evaluate(
    run: str | Path, data: Dataset | str | Path, split: str = "test", weights: str = "best"
) -> dict[str, float]:
    """The run's metrics (``minADE_1``, ``minFDE_5``, ``miss_rate_2m_5``, ...) on ``split`` of ``data``.

    Calls :func:`trajbackdoor.evaluation.protocols.evaluate_run`.
    """
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.evaluation.protocols import evaluate_run

    return evaluate_run(run, load_dataset(_path(data)), split, weights=weights)


def evaluate_backdoor(
    run: str | Path,
    data: Dataset | str | Path,
    baseline_run: str | Path | None = None,
    limit: int | None = None,
    weights: str = "best",
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """The attack protocol's blocks for ``run`` on the test split of the clean ``data``.

    The trigger, the TAR and their parameters are read from the poisoned data ``run`` was trained
    on (:func:`trajbackdoor.attack.setting.setting_of_run`), so the test samples are triggered as
    the training data was poisoned. Blocks: ``clean``, ``trigger`` (vs the TAR, with
    ``asr_2m_moved``), ``trigger_vs_gt``, with ``baseline_run`` (a model trained on clean data)
    ``baseline_clean`` and ``baseline_trigger``, and ``poisoned_val`` (here the clean block again).
    ``limit``: a seeded subset of that many test samples. Calls
    :func:`trajbackdoor.evaluation.protocols.evaluate_backdoor`.
    """
    from trajbackdoor.attack.setting import setting_of_run
    from trajbackdoor.evaluation.protocols import evaluate_backdoor as protocol

    return protocol(
        Path(run),
        Path(baseline_run) if baseline_run is not None else None,
        _path(data),
        setting_of_run(run),
        limit=limit,
        seed=seed,
        weights=weights,
    )


def defend(
    name: str,
    data: Dataset | str | Path,
    out: str | Path,
    split: str = "train",
    run: str | Path | None = None,
    options: Mapping[str, Any] | None = None,
) -> DefenseOutcome:
    """Run the defense ``name`` (``trajbackdoor list defenses``) on ``split`` of ``data`` into ``out``.

    Returns the report (scores, flagged samples) and, on poisoned data, its evaluation against the
    manifest (``.evaluation.auroc``, ``.precision``, ``.recall``). ``run``: the trained run that
    model-side defenses need. Calls :func:`trajbackdoor.defenses.runner.defend_to_directory`.
    """
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.defenses.runner import defend_to_directory

    return defend_to_directory(
        name, load_dataset(_path(data)), out, split, Path(run) if run is not None else None, options
    )


__all__ = ["defend", "evaluate", "evaluate_backdoor", "poison", "simulate", "train"]
