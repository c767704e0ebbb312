"""Why a backdoor is, or is not, learned: does the model's encoding see the trigger, do its predictions follow?

The backdoor protocol (:mod:`trajbackdoor.evaluation.backdoor`) says *whether* the predictions follow the TAR.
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

from collections.abc import Mapping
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

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.data.dataset import load_dataset
from trajbackdoor.data.torch_data import ArraySource, BatchedSamples
from trajbackdoor.evaluation import metrics
from trajbackdoor.evaluation.backdoor import original_future, test_indices
from trajbackdoor.training.inference import load_run, predict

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
    samples = BatchedSamples(source)
    parts = []
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            for start in range(0, len(rows), batch_size):
                parts.append(model.embed(samples[rows[start : start + batch_size]]).float().numpy())  # type: ignore[operator]
    finally:
        model.train(was_training)
    return np.concatenate(parts)


def trigger_sensitivity(
    model_run: Path,
    dataset: Path,
    trigger: str,
    response: str,
    limit: int | None = 1500,
    seed: int = 0,
    batch_size: int = 256,
    weights: str = "best",
    trigger_params: Mapping[str, Any] | None = None,
    response_params: Mapping[str, Any] | None = None,
    limits: Any = None,
    dad_profile: Any = None,
) -> TriggerSensitivity:
    """The sensitivity of ``model_run`` to ``trigger`` on ``limit`` seeded test samples of ``dataset``.

    ``trigger_params``, ``response_params`` and ``limits`` trigger the samples as the training data
    was poisoned (:func:`trajbackdoor.attack.setting.setting_of_run` reads them from its manifest);
    ``weights`` picks the run's best or last weights; ``dad_profile`` is the DAD speed profile of
    the poisoned training data (else mined from the clean data).
    """
    from trajbackdoor.attack import make_triggered

    clean = load_dataset(dataset).clean
    triggered = make_triggered(
        clean, test_indices(clean, limit, seed), trigger, response, seed, dad_profile, trigger_params, response_params,
        limits=limits,
    )  # fmt: skip
    rows = np.asarray(triggered.indices, dtype=np.int64)
    if len(rows) == 0:
        raise ConfigError(f"{clean.path}: the trigger {trigger!r} could not be placed on any test sample")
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
