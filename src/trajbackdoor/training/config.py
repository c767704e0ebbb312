"""A training run's configuration and its model: what decides a run, and how its model is rebuilt.

The ground floor under :mod:`trajbackdoor.training.trainer` (which fits a model) and
:mod:`trajbackdoor.training.inference` (which loads a run and predicts with it): neither has to import the other,
and neither this module nor inference imports Lightning.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from trajbackdoor.core.errors import ConfigError, DataError, ModelError
from trajbackdoor.data.dataset import SPLITS, Dataset, SampleConfig
from trajbackdoor.data.torch_data import ArraySource, describe
from trajbackdoor.defenses.masking import NOISES
from trajbackdoor.models.base import MODELS

#: The dataset shapes a model is built for; a dataset must match them to be evaluated.
SHAPE_FIELDS = ("history_frames", "future_frames", "max_agents", "max_lanes", "lane_points")
#: Validation metrics computed every epoch (the CSV log's val columns).
VAL_METRICS = ("minADE_1", "minADE_5", "minFDE_1", "minFDE_5", "miss_rate_2m_5")
#: Config fields that may differ when resuming (they do not change the result).
RUNTIME_FIELDS = frozenset({"accelerator", "devices", "num_workers", "progress", "epochs"})

CONFIG_FILE = "config.yaml"
MODEL_FILE = "model.json"
BEST_FILE = "best.pt"
#: The weights a run keeps: the best epoch by the monitored val metric, and the last finished epoch.
WEIGHTS = ("best", "last")
LAST_CHECKPOINT = Path("checkpoints") / "last.ckpt"
LOG_FILE = "log.csv"


class TrainConfig(BaseModel):
    """Everything that decides a training run; written resolved into the run directory."""

    model_config = ConfigDict(extra="forbid", protected_namespaces=())

    data: Path
    out: Path
    model: str = "autobot-ego"
    preset: str = "small"
    modes: int = Field(5, ge=1)
    model_options: dict[str, Any] = Field(default_factory=dict)
    epochs: int = Field(10, ge=1)
    batch_size: int = Field(64, ge=1)
    lr: float = Field(7.5e-4, gt=0)
    adam_eps: float = Field(1e-4, gt=0)
    lr_milestones: list[int] = Field(default_factory=lambda: [10, 20, 30, 40, 50])
    lr_gamma: float = Field(0.5, gt=0)
    grad_clip_norm: float | None = Field(5.0, gt=0)
    seed: int = Field(0, ge=0)
    noise: str = "none"
    mirror: bool = False
    mirror_probability: float = Field(0.5, ge=0, le=1)
    monitor: str = "minADE_5"
    train_split: str = "train"
    val_split: str = "val"
    limit_train_samples: int | None = Field(None, ge=1)
    limit_val_samples: int | None = Field(None, ge=1)
    accelerator: str = "cpu"
    devices: int | str = 1
    num_workers: int = Field(0, ge=0)
    deterministic: bool = True
    progress: bool = True
    #: Poisoned data only: val samples of the per-epoch backdoor learning curve (0: none), and their seed
    learning_curve_samples: int = Field(500, ge=0)
    learning_curve_seed: int = Field(0, ge=0)
    #: The dataset's shapes (history_frames, ...), filled in by :func:`train`.
    shapes: dict[str, int] | None = None

    @field_validator("noise")
    @classmethod
    def _known_noise(cls, value: str) -> str:
        if value != "none" and value not in NOISES:
            raise ValueError(f"unknown noise {value!r}; choose one of {['none', *NOISES]}")
        return value

    @field_validator("train_split", "val_split")
    @classmethod
    def _known_split(cls, value: str) -> str:
        if value not in SPLITS:
            raise ValueError(f"unknown split {value!r}; choose one of {list(SPLITS)}")
        return value

    @field_validator("monitor")
    @classmethod
    def _known_monitor(cls, value: str) -> str:
        if value not in VAL_METRICS:
            raise ValueError(f"monitor {value!r} is not a validation metric; choose one of {list(VAL_METRICS)}")
        return value


def config_from_mapping(values: Mapping[str, Any], where: str = "config") -> TrainConfig:
    """Validate a mapping into a :class:`TrainConfig`, turning pydantic's errors into one clear line."""
    try:
        return TrainConfig.model_validate(dict(values))
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"]) or "?"
        raise ConfigError(f"{where}: field {field!r}: {first['msg']} (got {first.get('input')!r})") from exc


def read_config(run_dir: str | Path) -> TrainConfig:
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise ModelError(f"{path}: missing (not a training run directory)")
    try:
        values = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ModelError(f"{path}: not valid YAML ({exc})") from exc
    if not isinstance(values, dict):
        raise ModelError(f"{path}: expected a mapping")
    return config_from_mapping(values, str(path))


# ------------------------------------------------------------------------------------ models


def shapes_of(config: SampleConfig) -> dict[str, int]:
    return {name: int(getattr(config, name)) for name in SHAPE_FIELDS}


def model_kwargs(config: TrainConfig, shapes: Mapping[str, int]) -> dict[str, Any]:
    """The factory keywords for ``config.model``: preset, modes, the data shapes, ``model_options``.

    Keywords a factory does not take (e.g. the constant-velocity baseline has no preset) are left out.
    """
    if config.model not in MODELS:
        raise ConfigError(f"unknown model {config.model!r}; choose one of {sorted(MODELS)}")
    candidates: dict[str, Any] = {"preset": config.preset, "modes": config.modes, **shapes, **config.model_options}
    parameters = inspect.signature(MODELS[config.model]).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        # a factory with **kwargs takes every keyword and ignores those it does not use
        return candidates
    unknown = sorted(set(config.model_options) - set(parameters))
    if unknown:
        raise ConfigError(f"model {config.model!r} has no option(s) {unknown}")
    return {name: value for name, value in candidates.items() if name in parameters}


def build_model(name: str, kwargs: Mapping[str, Any]) -> torch.nn.Module:
    import_models()
    if name not in MODELS:
        raise ConfigError(f"unknown model {name!r}; choose one of {sorted(MODELS)}")
    model = MODELS[name](**kwargs)
    if not isinstance(model, torch.nn.Module):
        raise ModelError(f"model factory {name!r} returned {type(model).__name__}, not a torch.nn.Module")
    return model


def import_models() -> None:
    """Import the model modules so that their ``register_model`` decorators have run."""
    import importlib
    import pkgutil

    import trajbackdoor.models as package

    for info in pkgutil.iter_modules(package.__path__):
        importlib.import_module(f"{package.__name__}.{info.name}")


def check_compatible(shapes: Mapping[str, int] | None, source: ArraySource, run: str = "the run") -> None:
    """Refuse data whose shapes differ from those the model was trained on (a clear :class:`ModelError`)."""
    if shapes is None:
        return
    if isinstance(source, Dataset):
        have = shapes_of(source.config)
    else:
        have = _shapes_of_arrays(source)
    for name in SHAPE_FIELDS:
        if name in have and int(have[name]) != int(shapes[name]):
            raise ModelError(
                f"{describe(source)}: {name} = {have[name]}, but {run} was trained with {name} = {shapes[name]}"
            )


def _shapes_of_arrays(arrays: Mapping[str, Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for name in ("hist_xy", "fut_xy", "lane_xy"):
        if name not in arrays or np.ndim(arrays[name]) != 4:
            raise DataError(f"in-memory samples: array {name!r} missing or not 4-dimensional")
    out["max_agents"], out["history_frames"] = arrays["hist_xy"].shape[1:3]
    out["future_frames"] = arrays["fut_xy"].shape[2]
    out["max_lanes"], out["lane_points"] = arrays["lane_xy"].shape[1:3]
    return {k: int(v) for k, v in out.items()}
