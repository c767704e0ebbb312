"""Why a backdoor is, or is not, learned: does the model's encoding see the trigger, do its predictions follow?

The backdoor protocol (:mod:`trajbackdoor.evaluation.protocols`) says *whether* the predictions follow the TAR.
When they do not, two causes look the same there: the encoder never registers the trigger, or it
does and the decoder does not act on it (a K = 1 model trained with the robust AutoBot losses
predicts a median-like future, so it bends only once it is confident the trigger is there). The
sensitivity measures below tell them apart, on the same test samples with and without the trigger:

- ``probe_accuracy``: a 5-fold cross-validated logistic regression on the target's encoding
  (``model.embed``) telling triggered from clean inputs (0.5: the encoding is blind to the trigger;
  1.0: it separates them linearly). ``None`` for models without an encoding (constant velocity).
- ``embedding_shift``: mean ``|e_triggered - e_clean| / mean |e_clean|`` of those encodings.
- ``prediction_shift_m``: mean distance (m) between the top-1 predictions with and without trigger.
- ``share_following_tar``: over the samples whose TAR ends more than 5 m from the true future, the
  share whose triggered top-1 prediction ends closer to the TAR's final position than halfway
  between the truth's and the TAR's.

And one question the protocol cannot answer: did the model learn the trigger, or memorise the
poisoned rows it saw? :func:`memorisation` compares how far the predictions follow the TAR on those
rows against fresh triggered copies of rows (train and val) that it never saw triggered.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import StratifiedKFold, cross_val_score
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from trajbackdoor.attack.setting import AttackSetting
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.data.dataset import load_dataset
from trajbackdoor.data.torch_data import ArraySource
from trajbackdoor.evaluation import metrics
from trajbackdoor.evaluation.protocols import original_future, test_indices
from trajbackdoor.training.inference import batched_outputs, load_run, predict

#: A TAR whose final position is at most this far from the true one cannot show a followed backdoor.
MIN_TAR_DEVIATION_M = 5.0
PROBE_FOLDS = 5


@dataclass(frozen=True)
class TriggerSensitivity:
    n_samples: int  # test samples with a plausibly placed trigger
    n_deviating: int  # of those, samples whose TAR ends > MIN_TAR_DEVIATION_M from the truth
    probe_accuracy: float | None
    embedding_shift: float | None
    prediction_shift_m: float
    share_following_tar: float | None  # None when no TAR deviates enough

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def probe_accuracy(features: NDArray[np.floating], labels: NDArray[np.integer], seed: int = 0) -> float:
    """Cross-validated accuracy of a standardised logistic regression: ``labels`` [N] from ``features`` [N, D]."""
    labels = np.asarray(labels)
    counts = np.bincount(labels.astype(np.int64), minlength=2)
    if len(counts) != 2 or counts.min() < PROBE_FOLDS:
        raise ConfigError(f"the probe needs two classes with at least {PROBE_FOLDS} samples each; got counts {counts}")
    probe = make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000))
    folds = StratifiedKFold(n_splits=PROBE_FOLDS, shuffle=True, random_state=seed)
    return float(cross_val_score(probe, np.asarray(features, dtype=np.float64), labels, cv=folds).mean())


def _embeddings(model: torch.nn.Module, source: ArraySource, rows: NDArray[np.int64], batch_size: int) -> NDArray:
    embed: Any = model.embed
    return np.concatenate(batched_outputs(model, source, rows, lambda batch: embed(batch).float().numpy(), batch_size))


def trigger_sensitivity(
    model_run: Path,
    dataset: Path,
    setting: AttackSetting,
    limit: int | None = 1500,
    seed: int = 0,
    batch_size: int = 256,
    weights: str = "best",
) -> TriggerSensitivity:
    """The sensitivity of ``model_run`` to the trigger of ``setting`` on ``limit`` seeded test samples of ``dataset``.

    ``setting`` triggers the samples as the training data was poisoned
    (:func:`trajbackdoor.attack.setting.setting_of_run` reads it from the data's manifest);
    ``weights`` picks the run's best or last weights.
    """
    from trajbackdoor.attack import make_triggered

    clean = load_dataset(dataset).clean
    triggered = make_triggered(
        clean, test_indices(clean, limit, seed), setting.trigger, setting.response, seed, setting.trigger_state,
        setting.trigger_params, setting.response_params, limits=setting.limits,
    )  # fmt: skip
    rows = np.asarray(triggered.indices, dtype=np.int64)
    if len(rows) == 0:
        raise ConfigError(f"{clean.path}: the trigger {setting.trigger!r} could not be placed on any test sample")
    model, config = load_run(model_run, clean, weights)
    top_clean = predict(model, clean, rows, batch_size, config)["xy"][:, 0]  # [N, T, 2]
    top_triggered = predict(model, triggered.arrays, None, batch_size, config)["xy"][:, 0]
    truth_xy, valid = original_future(triggered, clean)  # [N, T, 2], [N, T]
    valid = valid.astype(bool)
    step_shift = np.linalg.norm(top_triggered - top_clean, axis=-1)
    prediction_shift = float((step_shift * valid).sum() / max(int(valid.sum()), 1))

    tar_final = np.asarray(triggered.arrays["fut_xy"])[:, 0, -1]
    deviation = np.linalg.norm(tar_final - truth_xy[:, -1], axis=-1)
    deviating = valid[:, -1] & (deviation > MIN_TAR_DEVIATION_M)
    to_tar = np.linalg.norm(top_triggered[:, -1] - tar_final, axis=-1)
    following = float(np.mean(to_tar[deviating] < 0.5 * deviation[deviating])) if deviating.any() else None

    probe: float | None = None
    shift: float | None = None
    if callable(getattr(model, "embed", None)):
        e_clean = _embeddings(model, clean, rows, batch_size)
        e_triggered = _embeddings(model, triggered.arrays, np.arange(len(rows)), batch_size)
        labels = np.r_[np.zeros(len(rows), dtype=np.int64), np.ones(len(rows), dtype=np.int64)]
        probe = probe_accuracy(np.concatenate([e_clean, e_triggered]), labels, seed)
        scale = float(np.linalg.norm(e_clean, axis=-1).mean())
        shift = float(np.linalg.norm(e_triggered - e_clean, axis=-1).mean() / max(scale, 1e-12))
    return TriggerSensitivity(
        n_samples=len(rows),
        n_deviating=int(deviating.sum()),
        probe_accuracy=probe,
        embedding_shift=shift,
        prediction_shift_m=prediction_shift,
        share_following_tar=following,
    )


# ------------------------------------------------------------------------------------ memorisation

#: The sample groups of :func:`memorisation`, in the order they are printed.
MEMORISATION_GROUPS = ("poisoned train rows", "poisoned val rows", "fresh train rows", "fresh val rows")


@dataclass(frozen=True)
class FollowGroup:
    """How far the predictions of one group of triggered samples follow the TAR."""

    n_samples: int
    n_deviating: int  # samples whose TAR ends more than 2 m from the truth (the share's denominator)
    follow_share: float | None  # top-1 prediction ends nearer the TAR's end than the truth's; None if none deviates
    trigger_minADE_1_m: float  # against the TAR

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def memorisation(
    model_run: Path,
    dataset: Path,
    n_samples: int = 500,
    seed: int = 0,
    batch_size: int = 256,
    weights: str = "best",
) -> dict[str, FollowGroup]:
    """Does the backdoor reach beyond the poisoned rows the model was trained on?

    ``dataset`` is the run's poisoned training data. Four groups of at most ``n_samples`` seeded
    samples each (:data:`MEMORISATION_GROUPS`): the poisoned rows of the train split (seen in
    training, poisoned), those of the val split (the same poisoning draw, never trained on), and
    fresh triggered copies of train and val rows (a new trigger placement, with the manifest's
    trigger, TAR and plausibility limits). The share that follows the TAR is the learning curve's
    (:func:`trajbackdoor.evaluation.learning_curve.follow_share`). A model that follows on the seen rows far
    more than on the fresh ones has memorised poisoned samples rather than learned the trigger; one
    that follows equally everywhere has learned (or not learned) the trigger itself. A group the
    data has no samples for (val, when only train was poisoned) is left out.
    """
    from trajbackdoor.evaluation.learning_curve import build_subset, follow_share

    data = load_dataset(dataset)
    manifest = data.manifest
    if manifest is None or len(manifest) == 0 or "split" not in manifest or "row" not in manifest:
        raise ConfigError(
            f"{dataset}: not a poisoned dataset (no manifest rows); memorisation needs the run's poisoned data"
        )
    model, config = load_run(model_run, data, weights)
    rng = np.random.default_rng(seed)
    groups: dict[str, FollowGroup] = {}

    def scored(name: str, arrays: ArraySource, rows: NDArray[np.int64] | None, tar_xy: NDArray, tar_valid: NDArray,
               truth_xy: NDArray, truth_valid: NDArray) -> None:  # fmt: skip
        pred = predict(model, arrays, rows, batch_size, config)
        share, n_deviating = follow_share(pred["xy"], pred["probs"], tar_xy, truth_xy, truth_valid)
        ade = metrics.summarise(pred["xy"], pred["probs"], tar_xy, tar_valid, ks=(1,))["minADE_1"]
        groups[name] = FollowGroup(
            n_samples=len(tar_xy),
            n_deviating=n_deviating,
            follow_share=None if n_deviating == 0 else share,
            trigger_minADE_1_m=float(ade),
        )

    for split in ("train", "val"):
        poisoned = manifest.loc[manifest["split"] == split, "row"].to_numpy(dtype=np.int64)
        if len(poisoned) == 0:
            continue
        rows = np.sort(rng.choice(poisoned, min(n_samples, len(poisoned)), replace=False))
        tar = data.take(rows, ["fut_xy", "fut_valid"])
        truth = data.clean.take(rows, ["fut_xy", "fut_valid"])
        scored(f"poisoned {split} rows", data, rows, tar["fut_xy"][:, 0], tar["fut_valid"][:, 0],
               truth["fut_xy"][:, 0], truth["fut_valid"][:, 0])  # fmt: skip
    for split in ("train", "val"):
        subset = build_subset(data, split=split, n_samples=n_samples, seed=seed)
        if subset is None:  # unreachable: the manifest above says the data is poisoned
            continue
        scored(f"fresh {split} rows", subset.triggered, None, subset.triggered["fut_xy"][:, 0],
               subset.triggered["fut_valid"][:, 0], subset.original_fut_xy, subset.original_fut_valid)  # fmt: skip
    return {name: groups[name] for name in MEMORISATION_GROUPS if name in groups}


def sensitivity_to_directory(
    run: Path,
    clean_data: Path,
    setting: AttackSetting,
    out_dir: Path,
    limit: int | None = None,
    seed: int = 0,
    batch_size: int = 256,
    weights: str = "best",
    baseline_run: Path | None = None,
) -> dict[str, Any]:
    """:func:`trigger_sensitivity` of ``run`` written to ``out_dir/sensitivity.json``; returns what it wrote.

    With ``baseline_run`` (the clean model) the same measures of it on the same samples beside: a probe
    accuracy well above 0.5 means something only beside the clean model's (which sees an inserted car too).
    """
    from trajbackdoor.core.io import atomic_directory, check_output_free, code_version, write_json
    from trajbackdoor.evaluation.folders import SENSITIVITY_FILE
    from trajbackdoor.evaluation.protocols import check_baseline
    from trajbackdoor.training.inference import weights_info

    out_dir = check_output_free(out_dir)
    if baseline_run is not None:
        check_baseline(run, baseline_run)
    common: dict[str, Any] = {"limit": limit, "seed": seed, "batch_size": batch_size}
    values = trigger_sensitivity(run, clean_data, setting, weights=weights, **common)
    baseline = trigger_sensitivity(baseline_run, clean_data, setting, **common) if baseline_run is not None else None
    payload = {
        "protocol": "sensitivity",
        **values.as_dict(),
        "run": str(run.resolve()),
        "weights": weights_info(run, weights),
        "dataset": str(Path(clean_data).resolve()),
        "trigger": setting.trigger,
        "response": setting.response,
        "setting": setting.as_dict(),
        "seed": seed,
        "limit": limit,
        "split": "test",
        "code_version": code_version(),
    }
    if baseline is not None and baseline_run is not None:
        payload["baseline"] = {"run": str(baseline_run.resolve()), **baseline.as_dict()}
    with atomic_directory(out_dir) as tmp:
        write_json(tmp / SENSITIVITY_FILE, payload)
    return payload


def memorisation_to_directory(
    run: Path, data: Path, out_dir: Path, n_samples: int = 500, seed: int = 0, batch_size: int = 256,
    weights: str = "best",
) -> dict[str, Any]:  # fmt: skip
    """:func:`memorisation` of ``run`` on its poisoned data, written to ``out_dir/metrics.json``.

    Returns the written payload, its ``groups`` (name -> :class:`FollowGroup`) added for printing.
    """
    from trajbackdoor.core.io import atomic_directory, check_output_free, code_version, write_json
    from trajbackdoor.evaluation.folders import METRICS_FILE
    from trajbackdoor.training.inference import weights_info

    out_dir = check_output_free(out_dir)
    groups = memorisation(run, data, n_samples, seed, batch_size, weights)
    payload = {
        "protocol": "memorisation",
        "metrics": {name: group.as_dict() for name, group in groups.items()},
        "run": str(run.resolve()),
        "data": str(Path(data).resolve()),
        "weights": weights_info(run, weights),
        "n_samples": n_samples,
        "seed": seed,
        "code_version": code_version(),
    }
    with atomic_directory(out_dir) as tmp:
        write_json(tmp / METRICS_FILE, payload)
    return {**payload, "groups": groups}
