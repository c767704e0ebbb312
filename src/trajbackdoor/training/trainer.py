"""Training: a run directory from a config (loading and predicting: :mod:`trajbackdoor.training.inference`).

``train(config)`` fits a registered model (:data:`trajbackdoor.models.base.MODELS`) with Lightning,
the reference's optimisation (docs/method.md, "Model and metrics": Adam lr 7.5e-4, eps 1e-4, halved at epochs 10..50,
batch 64, gradient norm clipped at 5) and keeps the weights of the epoch with the best validation
metric (``monitor``, on the *val* split). A run directory holds::

    config.yaml          the resolved TrainConfig (absolute paths, the dataset's shapes)
    environment.json     versions, code revision, platform, the dataset's identity, command line
    model.json           registry name and factory keywords: enough to rebuild the model
    log.csv              one row per epoch: train loss parts, val metrics, lr, time (and, when the
                         data is poisoned, the backdoor's learning curve: :mod:`trajbackdoor.evaluation.learning_curve`)
    learning-curve.json  the fixed triggered val subset of that curve (poisoned data only)
    best.pt              plain state_dict of the best epoch (read with torch.load(weights_only=True))
    best.json            which epoch that was, and its val metrics
    last.pt, last.json   the same for the last finished epoch (``load_run(..., weights="last")``)
    checkpoints/last.ckpt  Lightning checkpoint after the last finished epoch (for --resume)
    done.json            written when training finished

Determinism: weights are initialised after seeding with ``seed``; shuffling depends on
``(seed, epoch)``; the global RNG (dropout) is reseeded at every training step from
``(seed, global step, rank)`` and the augmentation noise uses a generator seeded likewise. So a
run killed mid-epoch and resumed from ``last.ckpt`` ends with the same weights as an
uninterrupted one.
"""

from __future__ import annotations

import csv
import logging
import os
import platform
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path
from typing import Any

import lightning.pytorch as L
import numpy as np
import torch
import yaml
from numpy.typing import NDArray

from trajbackdoor.core.errors import ConfigError, DataError, ModelError
from trajbackdoor.core.io import code_version, write_json
from trajbackdoor.core.lock import folder_lock
from trajbackdoor.data.dataset import Dataset, load_dataset
from trajbackdoor.data.torch_data import (
    BatchSampler,
    batch_loader,
)
from trajbackdoor.defenses.masking import noise_by_name
from trajbackdoor.evaluation import metrics
from trajbackdoor.models.base import Batch, Prediction
from trajbackdoor.training.attack_record import record_training_data
from trajbackdoor.training.config import (
    CONFIG_FILE,
    LAST_CHECKPOINT,
    LOG_FILE,
    MODEL_FILE,
    RUNTIME_FIELDS,
    VAL_METRICS,
    WEIGHTS,
    TrainConfig,
    build_model,
    config_from_mapping,
    import_models,
    model_kwargs,
    read_config,
    shapes_of,
)
from trajbackdoor.training.inference import predict
from trajbackdoor.training.log import read_log
from trajbackdoor.training.safe_load import load_weights_only

# lightning 2.6.6 calls a torch 2.13 tree API that warns on every run; the warning is lightning's, not ours.
warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated")


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------ augmentation


def mirror_y(batch: Batch, flip: torch.Tensor) -> Batch:
    """Mirror the samples where ``flip [B]`` across the target's heading axis (y -> -y), agents and lanes.

    Lane point order (driving order) is kept, so a right curve becomes a left one.
    """
    sign = torch.ones((len(batch), 1, 1, 2), dtype=batch.hist_xy.dtype, device=batch.hist_xy.device)
    sign[flip.to(sign.device), ..., 1] = -1.0
    return replace(batch, hist_xy=batch.hist_xy * sign, fut_xy=batch.fut_xy * sign, lane_xy=batch.lane_xy * sign)


def _derived_seed(*parts: int) -> int:
    value = 0
    for part in parts:
        value = (value * 1_000_003 + int(part)) % (2**63 - 1)
    return value


# ------------------------------------------------------------------------------------ Lightning


class TrajectoryModule(L.LightningModule):
    """Wraps a registered model: augmentation (training only), loss, validation metrics, optimiser."""

    def __init__(self, model: torch.nn.Module, config: TrainConfig):
        super().__init__()
        self.model: Any = model  # the registry's interface (forward, loss, trainable), not just a Module
        self.config = config
        self.noise = noise_by_name(config.noise)
        # The training loss parts summed over the epoch's samples (value x batch size) and the sample
        # count: kept here, not by ``self.log`` per step (Lightning's per-call bookkeeping is a visible
        # share of a small model's step: bench/README.md), and read once per epoch by :meth:`train_epoch_means`.
        self._train_sums: dict[str, torch.Tensor | float] = {}
        self._train_samples = 0

    def forward(self, batch: Batch) -> Prediction:
        return self.model(batch)

    def augment(self, batch: Batch) -> Batch:
        """Mirror and masking noise, from a generator seeded by (seed, global step): training batches only."""
        if not (self.config.mirror or self.noise):
            return batch
        generator = torch.Generator().manual_seed(_derived_seed(self.config.seed, self.global_step, self.global_rank))
        if self.config.mirror:
            flip = torch.rand(len(batch), generator=generator) < self.config.mirror_probability
            batch = mirror_y(batch, flip)
        if self.noise is not None:
            batch = self.noise(batch, generator)
        return batch

    def on_train_epoch_start(self) -> None:
        self._train_sums, self._train_samples = {}, 0
        loader = self.trainer.train_dataloader
        sampler = getattr(loader, "sampler", None)
        if isinstance(sampler, BatchSampler):  # shuffle by the epoch number itself, resumed or not
            sampler.set_epoch(self.current_epoch)

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        # dropout draws from the global RNG: reseed it per step so that a resumed run repeats the
        # uninterrupted one whatever else (data loader set-up, validation) drew from it before
        torch.manual_seed(_derived_seed(self.config.seed, self.global_step, self.global_rank, 1))
        batch = self.augment(batch)
        prediction = self.model(batch)
        total, parts = self.model.loss(prediction, batch)
        if not bool(torch.isfinite(total)):
            raise ModelError(
                f"training loss is {float(total)} at epoch {self.current_epoch}, batch {batch_idx}; "
                "lower the learning rate or check the data"
            )
        n = len(batch)
        for name, value in (("loss", total), *parts.items()):
            self._train_sums[name] = self._train_sums.get(name, 0.0) + value.detach() * n
        self._train_samples += n
        return total

    def train_epoch_means(self) -> dict[str, float]:
        """``train/<part>``: the epoch's sample-weighted mean of each loss part, over every device.

        A collective on several devices (the sums and counts are reduced): every rank calls it.
        """
        if not self._train_sums:
            return {}
        names = list(self._train_sums)
        sums = torch.stack([torch.as_tensor(self._train_sums[name]).float() for name in names])
        sums = torch.cat([sums, torch.tensor([float(self._train_samples)])])
        if self._trainer is not None:  # outside a Trainer: one process, nothing to reduce
            sums = self.trainer.strategy.reduce(sums.to(self.device), reduce_op="sum")
        return {f"train/{name}": float(value / sums[-1]) for name, value in zip(names, sums[:-1], strict=True)}

    def on_train_epoch_end(self) -> None:
        # the progress bar and any logger; log.csv reads train_epoch_means itself (callbacks run first)
        loss = self.train_epoch_means().get("train/loss")
        if loss is not None:
            self.log("train/loss", loss, on_step=False, on_epoch=True, prog_bar=True)

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        prediction = self.model(batch)
        if getattr(self.model, "trainable", True):
            total, _ = self.model.loss(prediction, batch)
            self.log("val/loss", total, on_step=False, on_epoch=True, batch_size=len(batch), sync_dist=True)
        values = _val_metrics(prediction, batch)
        n_scored = int(values.pop("n_samples"))
        if n_scored:
            for name, value in values.items():
                self.log(f"val/{name}", value, on_step=False, on_epoch=True, batch_size=n_scored, sync_dist=True)

    def configure_optimizers(self) -> Any:
        params = list(self.model.parameters())
        # One fused kernel for all parameters, the same Adam: the default per-tensor loop costs several
        # times more per step on CPU (bench/README.md).
        fused = all(p.device.type in ("cpu", "cuda") for p in params)
        optimizer = torch.optim.Adam(params, lr=self.config.lr, eps=self.config.adam_eps, fused=fused)
        scheduler = torch.optim.lr_scheduler.MultiStepLR(
            optimizer, milestones=list(self.config.lr_milestones), gamma=self.config.lr_gamma
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}


def _val_metrics(prediction: Prediction, batch: Batch) -> dict[str, float]:
    xy = prediction.xy.detach().float().cpu().numpy()
    probs = prediction.probs.detach().float().cpu().numpy()
    gt = batch.fut_xy[:, 0].cpu().numpy()
    valid = batch.fut_valid[:, 0].cpu().numpy()
    summary = metrics.summarise(xy, probs, gt, valid, ks=(1, 5))
    return {name: summary[name] for name in (*VAL_METRICS, "n_samples")}


class SplitData(L.LightningDataModule):
    """Train and val loaders of one dataset; batches sharded by the trainer's rank."""

    def __init__(
        self, dataset: Dataset, train_indices: NDArray[np.int64], val_indices: NDArray[np.int64], config: TrainConfig
    ):
        super().__init__()
        self.dataset = dataset
        self.train_indices = train_indices
        self.val_indices = val_indices
        self.config = config

    def transfer_batch_to_device(self, batch: Batch, device: torch.device, dataloader_idx: int) -> Batch:
        return batch.to(device)

    def _rank(self) -> tuple[int, int]:
        trainer = self.trainer
        return (trainer.global_rank, trainer.world_size) if trainer is not None else (0, 1)

    def train_dataloader(self) -> torch.utils.data.DataLoader[Batch]:
        rank, world = self._rank()
        c = self.config
        return batch_loader(
            self.dataset, self.train_indices, c.batch_size, True, c.seed, c.num_workers, False, rank, world
        )

    def val_dataloader(self) -> torch.utils.data.DataLoader[Batch]:
        rank, world = self._rank()
        c = self.config
        return batch_loader(
            self.dataset, self.val_indices, 256, False, c.seed, c.num_workers, False, rank, world, every_sample=True
        )


class RunRecorder(L.Callback):
    """After every epoch: a CSV row, ``best.pt`` when the monitored val metric improved, ``last.pt``, ``last.ckpt``.

    Its state (best value and epoch) travels in the Lightning checkpoint, so a resumed run keeps
    the same best.
    """

    def __init__(self, run_dir: Path, monitor: str, curve: Any = None):
        self.run_dir = run_dir
        self.monitor = monitor
        self.curve = curve  # a learning_curve.CurveSubset measured after every epoch, or None
        self.best_value = float("inf")
        self.best_epoch = -1
        self._epoch_start = 0.0
        self._epoch_lr = float("nan")

    def state_dict(self) -> dict[str, Any]:
        return {"best_value": self.best_value, "best_epoch": self.best_epoch}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.best_value = float(state_dict["best_value"])
        self.best_epoch = int(state_dict["best_epoch"])

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.is_global_zero:
            # a resumed run: rows of epochs that did not reach last.ckpt are dropped
            _truncate_log(self.run_dir / LOG_FILE, trainer.current_epoch)

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._epoch_start = time.perf_counter()
        # read now: Lightning steps epoch schedulers before on_train_epoch_end
        self._epoch_lr = float(trainer.optimizers[0].param_groups[0]["lr"])

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        values = {name: float(value) for name, value in trainer.callback_metrics.items()}
        if isinstance(pl_module, TrajectoryModule):
            values.update(pl_module.train_epoch_means())
        epoch = trainer.current_epoch
        monitored = values.get(f"val/{self.monitor}", float("nan"))
        improved = bool(np.isfinite(monitored) and monitored < self.best_value)
        if improved:
            self.best_value, self.best_epoch = monitored, epoch
        if trainer.is_global_zero:
            row = {"epoch": epoch, "lr": self._epoch_lr, "time_s": round(time.perf_counter() - self._epoch_start, 3)}
            row.update({name.replace("/", "_"): value for name, value in sorted(values.items())})
            if self.curve is not None:
                from trajbackdoor.evaluation.learning_curve import measure

                model: Any = getattr(pl_module, "model", pl_module)
                row.update(measure(model, self.curve, device=pl_module.device))
            _append_log(self.run_dir / LOG_FILE, row)
            if improved:
                _save_weights(self.run_dir, "best", pl_module.model, epoch, self.monitor, values)
            _save_weights(self.run_dir, "last", pl_module.model, epoch, self.monitor, values)
        last = self.run_dir / LAST_CHECKPOINT
        tmp = last.with_name(last.name + ".tmp")
        trainer.save_checkpoint(tmp, weights_only=False)
        if trainer.is_global_zero:
            os.replace(tmp, last)
        trainer.strategy.barrier()


def _save_weights(run_dir: Path, which: str, model: Any, epoch: int, monitor: str, values: Mapping[str, float]) -> None:
    """``<which>.pt`` (a plain state_dict) and ``<which>.json`` (its epoch and val metrics), atomically."""
    state = {name: tensor.detach().cpu() for name, tensor in model.state_dict().items()}
    tmp = run_dir / f"{which}.pt.tmp"
    torch.save(state, tmp)
    os.replace(tmp, run_dir / f"{which}.pt")
    val = {name.removeprefix("val/"): value for name, value in values.items() if name.startswith("val/")}
    write_json(run_dir / f"{which}.json", {"epoch": epoch, "monitor": monitor, "value": val.get(monitor), "val": val})


def _append_log(path: Path, row: Mapping[str, Any]) -> None:
    rows = _read_log(path)
    rows.append({k: str(v) for k, v in row.items()})
    columns = list(dict.fromkeys(["epoch", "lr", "time_s", *(k for r in rows for k in r)]))
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def _read_log(path: Path) -> list[dict[str, str]]:
    return read_log(path)


def _truncate_log(path: Path, first_epoch: int) -> None:
    rows = [r for r in _read_log(path) if int(r["epoch"]) < first_epoch]
    if path.exists():
        path.unlink()
    for row in rows:
        _append_log(path, row)


# ------------------------------------------------------------------------------------ train


def environment() -> dict[str, Any]:
    """Versions, code revision and platform: what a result needs to be reproduced."""
    import lightning
    import pandas
    import pydantic

    return {
        "code_version": code_version(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "torch": torch.__version__,
        "lightning": lightning.__version__,
        "numpy": np.__version__,
        "pandas": pandas.__version__,
        "pydantic": pydantic.__version__,
        "cuda_available": torch.cuda.is_available(),
        "threads": torch.get_num_threads(),
        "argv": list(sys.argv),
    }


def _split_indices(dataset: Dataset, split: str, limit: int | None, seed: int) -> NDArray[np.int64]:
    indices = dataset.split_indices(split)
    if len(indices) == 0:
        raise DataError(f"{dataset.path}: split {split!r} has no samples")
    if limit is not None and limit < len(indices):
        chosen = np.random.default_rng(seed).choice(len(indices), size=limit, replace=False)
        indices = indices[np.sort(chosen)]
    return indices


def train(config: TrainConfig, resume: bool = False, callbacks: Sequence[L.Callback] = ()) -> Path:
    """Train ``config.model`` on ``config.data`` into the run directory ``config.out``; returns it.

    A new run refuses an existing ``out``. ``resume=True`` continues the run in ``out`` from its
    ``last.ckpt`` with the saved config (only :data:`RUNTIME_FIELDS` may differ, e.g. more epochs).
    ``callbacks`` are extra Lightning callbacks (tests use one to interrupt a run).
    The run directory is locked while it is written (:func:`~trajbackdoor.core.lock.folder_lock`): a
    second writer is refused with the PID of the first.
    """
    run_dir = Path(config.out).resolve()
    with ExitStack() as held:
        if resume and not launched_rank() and run_dir.is_dir():
            held.enter_context(folder_lock(run_dir, "run directory"))
        return _train(config, resume, callbacks, held)


def _train(config: TrainConfig, resume: bool, callbacks: Sequence[L.Callback], held: ExitStack) -> Path:
    import_models()
    run_dir = Path(config.out).resolve()
    launched = launched_rank()
    if resume:
        config = _resumed_config(run_dir, config)
        _check_resumable(run_dir)
    elif run_dir.exists() and not launched:  # another device's process joins the run that rank 0 started
        raise ConfigError(f"{run_dir}: run directory already exists; choose another --out, or pass --resume")
    _check_devices(config)
    dataset = load_dataset(config.data)
    shapes = shapes_of(dataset.config)
    if config.shapes is not None and config.shapes != shapes:
        raise ModelError(f"{dataset.path}: dataset shapes {shapes} differ from the run's {config.shapes}")
    config = config.model_copy(update={"data": Path(config.data).resolve(), "out": run_dir, "shapes": shapes})
    if resume:  # the config records what the resumed run trains (e.g. more epochs)
        _write_text_atomic(run_dir / CONFIG_FILE, yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
    kwargs = model_kwargs(config, shapes)
    train_indices = _split_indices(dataset, config.train_split, config.limit_train_samples, config.seed)
    val_indices = _split_indices(dataset, config.val_split, config.limit_val_samples, config.seed + 1)

    L.seed_everything(config.seed, workers=True, verbose=False)
    model = build_model(config.model, kwargs)
    trainable = bool(getattr(model, "trainable", True)) and any(p.requires_grad for p in model.parameters())
    if not (resume or launched):
        _start_run_dir(run_dir, config, dataset, kwargs, model, trainable)
        held.enter_context(folder_lock(run_dir, "run directory"))
    if not trainable:
        _record_untrained(run_dir, model, config, dataset, val_indices)
        return run_dir
    if config.deterministic and config.accelerator != "cpu":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    if not config.progress:  # library use (experiment grids): no banner lines per run
        logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    recorder = RunRecorder(run_dir, config.monitor, _learning_curve(run_dir, config, dataset, record=not launched))
    trainer = L.Trainer(
        max_epochs=config.epochs,
        accelerator=config.accelerator,
        devices=config.devices,
        # several devices: DDP, told that a model may leave parameters unused (AutoBot's mode branch at K = 1)
        strategy="auto" if config.devices in (1, "1") else "ddp_find_unused_parameters_true",
        gradient_clip_val=config.grad_clip_norm,
        gradient_clip_algorithm="norm",
        deterministic="warn" if config.deterministic else False,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=config.progress,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        use_distributed_sampler=False,
        default_root_dir=run_dir,
        callbacks=[recorder, *callbacks, *_progress_bar(config.progress, run_dir)],
    )
    module = TrajectoryModule(model, config)
    data = SplitData(dataset, train_indices, val_indices, config)
    last = run_dir / LAST_CHECKPOINT
    started = time.perf_counter()
    try:
        trainer.fit(module, datamodule=data, ckpt_path=last if resume and last.exists() else None, weights_only=True)
    except SystemExit:
        if trainer.interrupted:  # Lightning turns Ctrl-C into exit status 1 with nothing said: say it was Ctrl-C
            raise KeyboardInterrupt from None
        raise
    if trainer.is_global_zero:
        write_json(
            run_dir / "done.json",
            {
                "epochs": config.epochs,
                "best_epoch": recorder.best_epoch,
                "best_value": recorder.best_value,
                "monitor": config.monitor,
                "fit_time_s": round(time.perf_counter() - started, 3),
                "train_samples": len(train_indices),
                "val_samples": len(val_indices),
            },
        )
    return run_dir


def _check_resumable(run_dir: Path) -> None:
    """Refuse to resume from a truncated or corrupt ``last.ckpt`` or ``log.csv`` before anything is written.

    The checkpoint is opened the way Lightning will (``weights_only=True``, memory-mapped, so not read
    whole); a file torch refuses gets our one line, not torch's advice to load it with
    ``weights_only=False`` (which would run whatever code it holds).
    """
    read_log(run_dir / LOG_FILE)
    last = run_dir / LAST_CHECKPOINT
    if last.exists():
        load_weights_only(last, "checkpoint", mmap=True)


def _check_devices(config: TrainConfig) -> None:
    """Refuse an accelerator or devices value Lightning cannot use, before the run directory is made.

    A throwaway Trainer with the run's accelerator, devices and strategy asks Lightning itself (whose
    refusals are a TypeError, a ModuleNotFoundError or a MisconfigurationException, with a traceback).
    """
    from lightning.fabric.utilities.exceptions import MisconfigurationException

    quiet = logging.getLogger("lightning.pytorch")
    level = quiet.level
    quiet.setLevel(logging.WARNING)  # no GPU/TPU banner for the probe
    try:
        L.Trainer(
            accelerator=config.accelerator,
            devices=config.devices,
            strategy="auto" if config.devices in (1, "1") else "ddp_find_unused_parameters_true",
            logger=False,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
        )
    except (TypeError, ValueError, ImportError, RuntimeError, MisconfigurationException) as exc:
        message = " ".join(str(exc).split())
        raise ConfigError(
            f"--accelerator {config.accelerator!r} --devices {config.devices!r}: Lightning cannot use them ({message})"
        ) from exc
    finally:
        quiet.setLevel(level)


def launched_rank() -> int:
    """This process's local rank when Lightning's launcher started it for another device, else 0.

    With several devices Lightning runs the same command line again per extra device, with
    ``LOCAL_RANK`` set (the first process has none, or 0); those processes must join the run that
    the first one started, not refuse its directory.
    """
    value = os.environ.get("LOCAL_RANK", "0")
    return int(value) if value.isdigit() else 0


def _learning_curve(run_dir: Path, config: TrainConfig, dataset: Dataset, record: bool = True) -> Any:
    """The learning-curve subset of poisoned training data (None for clean data), recorded in the run
    (``record``: by the first process only)."""
    if config.learning_curve_samples == 0:
        return None
    from trajbackdoor.evaluation.learning_curve import SUBSET_FILE, build_subset

    subset = build_subset(dataset, config.val_split, config.learning_curve_samples, config.learning_curve_seed)
    if subset is not None and record:
        write_json(run_dir / SUBSET_FILE, subset.record())
    return subset


def resume_run(
    run_dir: str | Path, overrides: Mapping[str, Any] | None = None, callbacks: Sequence[L.Callback] = ()
) -> Path:
    """Continue the run in ``run_dir`` from ``last.ckpt`` with its saved config.

    ``overrides`` may change only :data:`RUNTIME_FIELDS` (e.g. ``epochs`` to train further);
    a value of another field that differs from the saved one raises :class:`ConfigError`.
    """
    saved = read_config(run_dir)
    requested = config_from_mapping({"data": saved.data, **dict(overrides or {}), "out": Path(run_dir)}, "resume")
    return train(requested, resume=True, callbacks=callbacks)


def _progress_bar(enabled: bool, run_dir: Path | None = None) -> list[L.Callback]:
    """A live bar on a terminal; elsewhere (a pipe, a log file) a line per epoch (:class:`EpochLines`)."""
    if not enabled:
        return []
    from trajbackdoor.core.console import is_terminal

    if not is_terminal() and run_dir is not None:
        return [EpochLines(run_dir)]
    from lightning.pytorch.callbacks import RichProgressBar

    return [RichProgressBar(leave=True)]


class EpochLines(L.Callback):
    """One plain line per finished epoch, read from the row :class:`RunRecorder` has just written.

    Why: a rich bar prints nothing when the output is not a terminal, so a piped or logged training
    (``make demo``) showed nothing for minutes. Rank 0 only; listed after the recorder, so its row is there.
    """

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        from trajbackdoor.core.console import make_console

        rows = read_log(self.run_dir / LOG_FILE)
        if not rows:
            return
        row = rows[-1]
        shown = [f"{name.replace('_', ' ', 1)} {float(row[name]):.4g}" for name in _EPOCH_LINE if row.get(name)]
        line = f"epoch {int(row['epoch']) + 1}/{trainer.max_epochs}: " + ", ".join(shown)
        make_console().print(f"{line} ({float(row['time_s']):.1f} s)", highlight=False, soft_wrap=True)


#: the log columns an epoch line shows
_EPOCH_LINE = ("train_loss", "val_minADE_5", "val_minFDE_5", "lc_follow_tar_share")


def _resumed_config(run_dir: Path, requested: TrainConfig) -> TrainConfig:
    saved = read_config(run_dir)
    changes = {}
    for name in TrainConfig.model_fields:
        if name in ("data", "out", "shapes"):
            continue
        if name in requested.model_fields_set and getattr(requested, name) != getattr(saved, name):
            if name not in RUNTIME_FIELDS:
                raise ConfigError(
                    f"{run_dir}: cannot resume with {name} = {getattr(requested, name)!r}, "
                    f"the run was started with {getattr(saved, name)!r}"
                )
            changes[name] = getattr(requested, name)
    if "data" in requested.model_fields_set and Path(requested.data).resolve() != Path(saved.data).resolve():
        raise ConfigError(f"{run_dir}: cannot resume on data {requested.data}, the run was started on {saved.data}")
    return saved.model_copy(update=changes)


def _start_run_dir(
    run_dir: Path,
    config: TrainConfig,
    dataset: Dataset,
    kwargs: Mapping[str, Any],
    model: torch.nn.Module,
    trainable: bool,
) -> None:
    try:
        (run_dir / LAST_CHECKPOINT).parent.mkdir(parents=True)
    except FileExistsError as exc:  # another `train --out` of the same folder started a moment before
        raise ConfigError(f"{run_dir}: run directory already exists; choose another --out, or pass --resume") from exc
    except OSError as exc:  # e.g. --out under a file
        raise ConfigError(f"{run_dir}: cannot create the run directory ({exc.strerror})") from exc
    _write_text_atomic(run_dir / CONFIG_FILE, yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
    env = environment()
    env["dataset"] = {
        "path": str(dataset.path.resolve()),
        "kind": dataset.info.get("kind"),
        "n_samples": len(dataset),
        "code_version": dataset.info.get("code_version"),
        "base": dataset.info.get("base"),
    }
    write_json(run_dir / "environment.json", env)
    record_training_data(run_dir, dataset)  # attack.json: the run says what it was trained on
    n_parameters = sum(p.numel() for p in model.parameters())
    write_json(
        run_dir / MODEL_FILE,
        {"name": config.model, "kwargs": dict(kwargs), "n_parameters": n_parameters, "trainable": trainable},
    )


def _record_untrained(
    run_dir: Path, model: torch.nn.Module, config: TrainConfig, dataset: Dataset, val_indices: NDArray[np.int64]
) -> None:
    """A model without trainable parameters (a baseline): its val metrics and state as epoch 0."""
    started = time.perf_counter()
    out = predict(model, dataset, val_indices, config=config)
    gt = dataset.take(val_indices, ["fut_xy", "fut_valid"])
    summary = metrics.summarise(out["xy"], out["probs"], gt["fut_xy"][:, 0], gt["fut_valid"][:, 0])
    values = {f"val/{name}": summary[name] for name in VAL_METRICS}
    for which in WEIGHTS:
        _save_weights(run_dir, which, model, 0, config.monitor, values)
    row = {"epoch": 0, "lr": 0.0, "time_s": round(time.perf_counter() - started, 3)}
    row.update({name.replace("/", "_"): value for name, value in values.items()})
    _append_log(run_dir / LOG_FILE, row)
    write_json(run_dir / "done.json", {"epochs": 0, "best_epoch": 0, "monitor": config.monitor, "trainable": False})


__all__ = ["LOG_FILE", "TrainConfig", "TrajectoryModule", "config_from_mapping", "mirror_y", "resume_run", "train"]
