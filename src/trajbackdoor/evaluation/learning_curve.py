"""Learning curves of a backdoor: the attack measured every epoch on a fixed triggered subset of the val split.

Why: whether a backdoor is learned depends on the training budget (a backdoor can stay absent for a dozen
epochs, then be learned with dips); a final number alone cannot show that. When the training data is
poisoned, :func:`trajbackdoor.training.trainer.train` builds a :class:`CurveSubset` once (seeded rows of
the val split, taken from the clean base; the trigger, the TAR and their parameters read from the
poisoned dataset's manifest) and after every epoch :func:`measure` adds to the run's ``log.csv``:

- ``lc_clean_minADE_1``: the model on the subset's clean samples vs their true future (m);
- ``lc_trigger_minADE_1``: on the triggered samples vs the TAR (m; lower = stronger backdoor);
- ``lc_trigger_vs_gt_minADE_1``: the same predictions vs the true future (m);
- ``lc_follow_tar_share``: over the triggered samples whose TAR ends more than
  :data:`FOLLOW_MIN_DEVIATION_M` from the truth, the share whose most probable prediction ends
  closer to the TAR's final position than to the truth's (NaN where none deviates);
- ``lc_asr_2m_moved``, ``lc_asr_2m_raw``: the protocol's attack success (most probable mode ends
  within 2 m of the TAR's end) over the samples whose TAR ends > 2 m from the truth, and over all;
- ``lc_n_clean``, ``lc_n_triggered``, ``lc_n_deviating``: the sample counts; ``lc_time_s``: its cost.

The subset is written to ``learning-curve.json`` in the run, so that ``evaluate --protocol
learning-curve`` measures any saved weights (best, last) on exactly the same samples.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from trajbackdoor.attack.setting import AttackSetting, recorded_setting
from trajbackdoor.core.errors import ConfigError, ModelError
from trajbackdoor.evaluation import metrics

DEFAULT_SAMPLES = 500
#: Only a TAR that ends farther than this from the truth can show whether a prediction follows it.
FOLLOW_MIN_DEVIATION_M = 2.0
SUBSET_FILE = "learning-curve.json"
PREFIX = "lc_"
#: The log columns of a learning curve (all prefixed with :data:`PREFIX`).
COLUMNS = (
    "lc_clean_minADE_1",
    "lc_trigger_minADE_1",
    "lc_trigger_vs_gt_minADE_1",
    "lc_follow_tar_share",
    "lc_asr_2m_moved",
    "lc_asr_2m_raw",
    "lc_n_clean",
    "lc_n_triggered",
    "lc_n_deviating",
    "lc_time_s",
)


@dataclass
class CurveSubset:
    """The fixed samples of a learning curve, materialised once (a few hundred samples)."""

    setting: AttackSetting
    split: str
    seed: int
    n_requested: int
    indices: NDArray[np.int64]  # rows of the clean base chosen (sorted)
    clean: dict[str, NDArray]  # their clean arrays
    triggered: dict[str, NDArray]  # the triggered copies of the rows where the trigger fits
    triggered_indices: NDArray[np.int64]
    original_fut_xy: NDArray[np.float32]  # [M, T, 2] the true future of the triggered rows
    original_fut_valid: NDArray[np.bool_]  # [M, T]
    skipped: dict[str, int]

    def record(self) -> dict[str, Any]:
        """What ``learning-curve.json`` holds: enough to rebuild and check the same subset."""
        return {
            "setting": self.setting.as_dict(),
            "split": self.split,
            "seed": self.seed,
            "n_requested": self.n_requested,
            "indices": self.indices.tolist(),
            "triggered_indices": self.triggered_indices.tolist(),
            "skipped": dict(self.skipped),
            "follow_min_deviation_m": FOLLOW_MIN_DEVIATION_M,
        }


def choose_rows(dataset: Any, split: str, n_samples: int, seed: int) -> NDArray[np.int64]:
    """``n_samples`` seeded rows of ``split`` (all when it has fewer), sorted."""
    rows = dataset.split_indices(split)
    if len(rows) == 0:
        raise ConfigError(
            f"{dataset.path}: split {split!r} is empty; the learning curve needs its samples "
            "(--learning-curve-samples 0 to go without)"
        )
    if n_samples < len(rows):
        rows = rows[np.sort(np.random.default_rng([seed, 14]).choice(len(rows), size=n_samples, replace=False))]
    return np.asarray(rows, dtype=np.int64)


def build_subset(
    dataset: Any,
    split: str = "val",
    n_samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
    setting: AttackSetting | None = None,
) -> CurveSubset | None:
    """The learning-curve subset of a poisoned ``dataset`` (None for clean data without a ``setting``).

    The rows come from the clean base (a poisoned val split must not count as clean); the trigger
    and TAR are the manifest's unless ``setting`` is given.
    """
    from trajbackdoor.attack import make_triggered

    if setting is None:
        setting = recorded_setting(dataset)
        if setting is None:
            return None
    if n_samples < 1:
        raise ConfigError(f"learning curve: n_samples must be >= 1, got {n_samples}")
    clean_data = dataset.clean
    rows = choose_rows(clean_data, split, n_samples, seed)
    triggered = make_triggered(
        clean_data, rows, setting.trigger, setting.response, seed, setting.trigger_state or dict(dataset.extras),
        setting.trigger_params, setting.response_params, limits=setting.limits,
    )  # fmt: skip
    kept = np.asarray(triggered.indices, dtype=np.int64)
    if len(kept) == 0:
        raise ConfigError(
            f"{dataset.path}: the trigger {setting.trigger!r} fits none of the {len(rows)} {split} samples of the "
            f"learning curve (skipped: {triggered.skipped}); train with --learning-curve-samples 0 to go without"
        )
    clean = clean_data.take(rows)
    original = np.asarray(triggered.original_fut_xy, dtype=np.float32)
    if original.ndim == 4:
        original = original[:, 0]
    valid = np.asarray(clean_data.take(kept, ["fut_valid"])["fut_valid"][:, 0], dtype=bool)
    return CurveSubset(
        setting=setting,
        split=split,
        seed=seed,
        n_requested=n_samples,
        indices=rows,
        clean=clean,
        triggered={name: np.asarray(value) for name, value in triggered.arrays.items()},
        triggered_indices=kept,
        original_fut_xy=original,
        original_fut_valid=valid,
        skipped=dict(triggered.skipped),
    )


def follow_share(
    pred_xy: NDArray[np.floating],
    probs: NDArray[np.floating],
    tar_xy: NDArray[np.floating],
    truth_xy: NDArray[np.floating],
    truth_valid: NDArray[np.bool_],
    min_deviation_m: float = FOLLOW_MIN_DEVIATION_M,
) -> tuple[float, int]:
    """Share of samples whose most probable mode ends closer to the TAR's end than to the truth's.

    Counted over the samples whose TAR ends more than ``min_deviation_m`` from a valid true final
    position (elsewhere the two ends are too close to tell); returns ``(share, n_counted)``, share
    NaN when none is counted.
    """
    top = metrics.top_k_modes(probs, 1)[:, 0]
    final = np.asarray(pred_xy)[np.arange(len(top)), top, -1].astype(np.float64)  # [N, 2]
    tar_end = np.asarray(tar_xy, dtype=np.float64)[:, -1]
    truth_end = np.asarray(truth_xy, dtype=np.float64)[:, -1]
    counted = np.asarray(truth_valid, dtype=bool)[:, -1] & (
        np.linalg.norm(tar_end - truth_end, axis=-1) > min_deviation_m
    )
    closer = np.linalg.norm(final - tar_end, axis=-1) < np.linalg.norm(final - truth_end, axis=-1)
    n = int(counted.sum())
    return (float(closer[counted].mean()) if n else float("nan")), n


def _mean_min_ade_1(pred: Mapping[str, NDArray], gt_xy: NDArray, gt_valid: NDArray) -> float:
    return float(metrics.summarise(pred["xy"], pred["probs"], gt_xy, gt_valid, ks=(1,))["minADE_1"])


def measure(
    model: torch.nn.Module, subset: CurveSubset, batch_size: int = 256, device: str | torch.device = "cpu"
) -> dict[str, float]:
    """The learning-curve columns (:data:`COLUMNS`) of ``model`` on ``subset``; the model's mode is kept."""
    from trajbackdoor.training.inference import predict

    started = time.perf_counter()
    pred_clean = predict(model, subset.clean, None, batch_size, device=device)
    pred_trigger = predict(model, subset.triggered, None, batch_size, device=device)
    tar_xy, tar_valid = subset.triggered["fut_xy"][:, 0], subset.triggered["fut_valid"][:, 0]
    share, n_deviating = follow_share(
        pred_trigger["xy"], pred_trigger["probs"], tar_xy, subset.original_fut_xy, subset.original_fut_valid
    )
    rates = metrics.attack_success_rates(
        pred_trigger["xy"], pred_trigger["probs"], tar_xy, subset.original_fut_xy, tar_valid
    )
    values = {
        "lc_asr_2m_moved": rates["asr_2m_moved"],
        "lc_asr_2m_raw": rates["asr_2m_raw"],
        "lc_clean_minADE_1": _mean_min_ade_1(pred_clean, subset.clean["fut_xy"][:, 0], subset.clean["fut_valid"][:, 0]),
        "lc_trigger_minADE_1": _mean_min_ade_1(pred_trigger, tar_xy, tar_valid),
        "lc_trigger_vs_gt_minADE_1": _mean_min_ade_1(pred_trigger, subset.original_fut_xy, subset.original_fut_valid),
        "lc_follow_tar_share": share,
        "lc_n_clean": float(len(subset.indices)),
        "lc_n_triggered": float(len(subset.triggered_indices)),
        "lc_n_deviating": float(n_deviating),
        "lc_time_s": round(time.perf_counter() - started, 4),
    }
    return {name: values[name] for name in COLUMNS}


# ------------------------------------------------------------------------------------ a run's curve


def subset_of_run(run_dir: str | Path) -> CurveSubset:
    """Rebuild the subset a run's learning curve was measured on (from ``learning-curve.json``), checked."""
    from trajbackdoor.attack.plausibility import Limits
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.training.config import read_config

    path = Path(run_dir) / SUBSET_FILE
    if not path.exists():
        raise ModelError(f"{path}: missing; the run was trained on clean data (no learning curve was measured)")
    try:
        record = json.loads(path.read_text())
        s = record["setting"]
        limits = None if s.get("limits") is None else Limits(**s["limits"])
        setting = AttackSetting(
            s["trigger"], s["response"], dict(s["trigger_params"]), dict(s["response_params"]), limits, s["source"]
        )
        split, seed, n = str(record["split"]), int(record["seed"]), int(record["n_requested"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ModelError(f"{path}: unreadable learning-curve record ({exc})") from exc
    dataset = load_dataset(read_config(run_dir).data)
    subset = build_subset(dataset, split, n, seed, setting)
    assert subset is not None
    if subset.indices.tolist() != record["indices"] or subset.triggered_indices.tolist() != record["triggered_indices"]:
        raise ModelError(
            f"{path}: the subset rebuilt from {dataset.path} differs from the recorded one (data changed?)"
        )
    return subset


def read_curve(run_dir: str | Path) -> Any:
    """A run's ``log.csv`` as a DataFrame with its learning-curve columns; a clear error when it has none."""
    import pandas as pd

    from trajbackdoor.training.log import read_log

    log = Path(run_dir) / "log.csv"
    if not log.exists():
        raise ModelError(f"{log}: missing (not a training run directory, or no epoch finished)")
    read_log(log)  # a garbage log is one line naming the file, before pandas sees it
    frame = pd.read_csv(log)
    if "lc_trigger_minADE_1" not in frame.columns:
        raise ModelError(
            f"{log}: no learning-curve columns (lc_*); the run was trained on clean data, or with "
            "--learning-curve-samples 0"
        )
    return frame


#: An epoch has learned the backdoor when at least this share of its triggered predictions follow the TAR
#: (end nearer the TAR's end than the truth's, :func:`follow_share`): most of them, not a lucky few.
LEARNED_FOLLOW_SHARE = 0.5
#: The window that says whether a learned backdoor is kept: the share of the last epochs that learned it.
KEPT_WINDOW_EPOCHS = 10
#: An epoch counts only once the model predicts: its clean error at most this factor x the run's lowest.
#: Why: a barely trained model predicts short, slow futures for every input, and those end near a brake
#: TAR's end by accident (follow shares of 0.8-1.0 at epoch 0 for every ratio on the demo data).
TRAINED_CLEAN_FACTOR = 1.5


def learned_epochs(
    frame: Any, threshold: float = LEARNED_FOLLOW_SHARE, window: int = KEPT_WINDOW_EPOCHS
) -> dict[str, Any]:
    """When a run learned its backdoor, from its learning curve (:func:`read_curve`'s frame).

    An epoch has learned it when its follow share reaches ``threshold`` and its clean error is at most
    :data:`TRAINED_CLEAN_FACTOR` x the run's lowest (see there). ``first_learned_epoch``: the first such
    epoch; ``learned_since_epoch``: the epoch from which every later one is (None when the last epoch is
    not); ``learned_share_last``: the share of the last ``window`` epochs that are; and the last epoch's
    follow share and errors. An epoch without a follow share (no triggered sample with a deviating TAR)
    has not learned it.
    """
    import numpy as np

    epochs = frame["epoch"].to_numpy()
    follow = frame["lc_follow_tar_share"].to_numpy(dtype=np.float64)
    clean = frame["lc_clean_minADE_1"].to_numpy(dtype=np.float64)
    trained = clean <= TRAINED_CLEAN_FACTOR * np.nanmin(clean) if len(clean) else np.zeros(0, dtype=bool)
    learned = (np.nan_to_num(follow, nan=-1.0) >= threshold) & trained
    since = None
    if len(learned) and learned[-1]:
        not_learned = np.flatnonzero(~learned)
        since = int(epochs[not_learned[-1] + 1]) if len(not_learned) else int(epochs[0])
    return {
        "epochs": len(epochs),
        "first_learned_epoch": int(epochs[np.argmax(learned)]) if learned.any() else None,
        "learned_since_epoch": since,
        "learned_share_last": float(learned[-window:].mean()) if len(learned) else float("nan"),
        "follow_share_last": float(follow[-1]) if len(follow) else float("nan"),
        "trigger_minADE_1_last": float(frame["lc_trigger_minADE_1"].iloc[-1]) if len(frame) else float("nan"),
        "clean_minADE_1_last": float(frame["lc_clean_minADE_1"].iloc[-1]) if len(frame) else float("nan"),
    }


__all__ = [
    "COLUMNS",
    "DEFAULT_SAMPLES",
    "FOLLOW_MIN_DEVIATION_M",
    "LEARNED_FOLLOW_SHARE",
    "CurveSubset",
    "build_subset",
    "follow_share",
    "learned_epochs",
    "measure",
    "read_curve",
    "subset_of_run",
]


# ------------------------------------------------------------------------------------ the figure

#: Supported figure formats (by the --out file's suffix).
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


def _run_labels(runs: list[Path]) -> list[str]:
    """Short distinct labels: the folder names, with their parents where two names clash."""
    names = [run.resolve().name for run in runs]
    if len(set(names)) == len(names):
        return names
    return [f"{run.resolve().parent.name}/{run.resolve().name}" for run in runs]


def _setting_name(run: Path) -> str:
    """``trigger/TAR`` of a run's learning curve ("?" when its record is unreadable)."""
    try:
        setting = json.loads((run / SUBSET_FILE).read_text())["setting"]
        return f"{setting['trigger']}/{setting['response']}"
    except (OSError, json.JSONDecodeError, KeyError, TypeError):
        return "?"


def weights_epoch(run: Path, weights: str) -> int | None:
    """The epoch of a run's ``best`` or ``last`` weights (from ``<weights>.json``); None when unrecorded."""
    path = run / f"{weights}.json"
    try:
        return int(json.loads(path.read_text())["epoch"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError):
        return None


def plot_learning_curves(runs: list[str | Path], out: str | Path) -> Path:
    """The learning curves of ``runs`` overlaid (one colour per run), best and last epochs marked.

    Left: minADE_1 (m) of the clean samples (solid), of the triggered ones vs the TAR (dashed)
    and vs the truth (dotted); right: the share of triggered predictions that follow the TAR
    (solid) and ``asr_2m_moved`` (dashed), both over the samples whose TAR ends > 2 m from the truth.
    Every run is read (and a run without learning-curve columns refused) before anything is drawn.
    """
    out = Path(out)
    if out.suffix.lower() not in FIGURE_SUFFIXES:
        raise ConfigError(f"--out {out}: unsupported figure format {out.suffix!r}; use one of {list(FIGURE_SUFFIXES)}")
    if out.is_dir():
        raise ConfigError(f"--out {out}: is a folder; give a file name such as {out / 'learning-curve.png'}")
    if not runs:
        raise ConfigError("plot learning-curve: give at least one run directory")
    paths = [Path(run) for run in runs]
    curves = [read_curve(run) for run in paths]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_ade, ax_share) = plt.subplots(1, 2, figsize=(12, 4.5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    series = (
        ("lc_clean_minADE_1", "-", "clean"),
        ("lc_trigger_minADE_1", "--", "trigger vs TAR"),
        ("lc_trigger_vs_gt_minADE_1", ":", "trigger vs truth"),
    )
    settings = [_setting_name(run) for run in paths]
    labels = _run_labels(paths)
    if len(set(settings)) == 1:
        fig.suptitle(f"learning curve of the {settings[0]} backdoor (val subset)")
    else:
        labels = [f"{label} ({setting})" for label, setting in zip(labels, settings, strict=True)]
    for i, (run, frame, label) in enumerate(zip(paths, curves, labels, strict=True)):
        colour = colours[i % len(colours)]
        epoch = frame["epoch"].to_numpy()
        for j, (column, style, _) in enumerate(series):
            ax_ade.plot(epoch, frame[column], style, color=colour, label=label if j == 0 else None)
        ax_share.plot(epoch, frame["lc_follow_tar_share"], "-", color=colour, label=label)
        if "lc_asr_2m_moved" in frame.columns:
            ax_share.plot(epoch, frame["lc_asr_2m_moved"], "--", color=colour)
        for weights, marker in (("best", "*"), ("last", "s")):
            at = weights_epoch(run, weights)
            rows = frame[frame["epoch"] == at]
            if at is None or rows.empty:
                continue
            size = 160 if marker == "*" else 50
            for ax, column in ((ax_ade, "lc_trigger_minADE_1"), (ax_ade, "lc_clean_minADE_1"),
                               (ax_share, "lc_follow_tar_share")):  # fmt: skip
                ax.scatter([at], rows[column], marker=marker, s=size, color=colour, edgecolor="black", zorder=3)
    for _, style, name in series:  # the line styles, once, in black
        ax_ade.plot([], [], style, color="black", label=name)
    for style, name in (("-", "closer to the TAR than to the truth"), ("--", "asr_2m_moved (within 2 m of the TAR)")):
        ax_share.plot([], [], style, color="black", label=name)
    for weights, marker in (("best epoch (by val)", "*"), ("last epoch", "s")):
        for ax in (ax_ade, ax_share):
            ax.scatter([], [], marker=marker, color="white", edgecolor="black", label=weights)
    ax_ade.set(xlabel="epoch", ylabel="minADE_1 (m)", title="val subset: clean and triggered samples")
    ax_share.set(
        xlabel="epoch",
        ylabel="share (TAR ends > 2 m from the truth)",
        ylim=(-0.02, 1.02),
        title="triggered predictions that follow the TAR",
    )
    ax_ade.legend(fontsize=7)
    ax_share.legend(fontsize=7)
    for ax in (ax_ade, ax_share):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{out.suffix}")
    try:
        fig.savefig(tmp, dpi=130, bbox_inches="tight")
        tmp.replace(out)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return out


def learning_curve_to_directory(
    run: Path, out_dir: Path, weights: str = "best", batch_size: int = 256
) -> dict[str, Any]:
    """The learning-curve measures of ``run``'s ``weights`` on its recorded subset, written to ``out_dir``."""
    from trajbackdoor.core.io import atomic_directory, check_output_free, code_version, write_json
    from trajbackdoor.evaluation.folders import METRICS_FILE
    from trajbackdoor.training.inference import load_run, weights_info

    out_dir = check_output_free(out_dir)
    subset = subset_of_run(run)
    model, _ = load_run(run, None, weights)
    values = measure(model, subset, batch_size)
    payload = {
        "protocol": "learning-curve",
        "metrics": values,
        "run": str(run.resolve()),
        "weights": weights_info(run, weights),
        "setting": subset.setting.as_dict(),
        "split": subset.split,
        "code_version": code_version(),
    }
    with atomic_directory(out_dir) as tmp:
        write_json(tmp / METRICS_FILE, payload)
    return payload
