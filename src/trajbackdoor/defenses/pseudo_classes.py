"""Pseudo-classes for the image-domain defenses: k-means clusters of the target futures.

Spectral signatures and activation clustering look for a poisoned sub-population *within one
class*: poisoned samples share a label with clean ones but differ in the representation. Trajectory
regression has no classes, so samples with similar futures stand in for them: k-means (seeded,
deterministic) on the flattened target futures (the clustering defense's :func:`future_features`).
A TAR future then falls into the pseudo-class of the clean futures it resembles (for ``brake``,
the stopping cars), where its sample's embedding (the model's ``embed``: the target's context) is
expected to stand out by the trigger it encodes.

:class:`EmbeddingDefense` is the shared front of both: it loads the run, embeds the examined split
and assigns the pseudo-classes; the subclasses only score within each pseudo-class.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np
import pandas as pd
import pydantic
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from trajbackdoor.core.errors import ConfigError
from trajbackdoor.data.dataset import Dataset
from trajbackdoor.defenses.base import Defense, DefenseInputs, DefenseOptions, DefenseReport
from trajbackdoor.defenses.clustering import fit_kmeans, future_features


def pseudo_classes(
    fut_xy: NDArray[np.floating], fut_valid: NDArray[np.bool_], k: int, seed: int = 0
) -> NDArray[np.int64]:
    """Pseudo-class labels ``[N]`` in ``0..k-1``: seeded k-means (3 restarts) on the targets' futures ``[N, T, 2]``."""
    n = len(fut_xy)
    if k < 1 or k > n:
        raise ConfigError(f"pseudo-classes: k = {k} must lie in 1..{n} (the number of samples)")
    if k == 1:
        return np.zeros(n, dtype=np.int64)
    with threadpool_limits(1):  # small fits: OpenMP threads only contend (far slower on busy cores: bench/README.md)
        labels, _ = fit_kmeans(future_features(fut_xy, fut_valid), k, seed=seed, n_init=3)
    return labels


def dataset_pseudo_classes(dataset: Dataset, rows: NDArray[np.int64], k: int, seed: int = 0) -> NDArray[np.int64]:
    """Pseudo-classes of dataset ``rows`` (the target slot of ``fut_xy``/``fut_valid``)."""
    futures = dataset.take(rows, ["fut_xy", "fut_valid"])
    return pseudo_classes(futures["fut_xy"][:, 0], futures["fut_valid"][:, 0], k, seed)


class EmbeddingOptions(DefenseOptions):
    #: number of pseudo-classes (k-means clusters of the futures)
    pseudo_classes: int = pydantic.Field(default=10, ge=1)
    #: pseudo-classes smaller than this are not examined (scores NaN, never flagged)
    min_class_size: int = pydantic.Field(default=20, ge=2)
    seed: int = 0
    batch_size: int = pydantic.Field(default=512, ge=1)


@dataclass
class ClassScores:
    """Per-sample scores and flags of one pseudo-class, and per-class findings."""

    scores: NDArray[np.float64]
    flagged: NDArray[np.bool_]
    info: dict[str, Any]


#: The options of an embedding defense (its own subclass of :class:`EmbeddingOptions`).
EmbeddingOptionsT = TypeVar("EmbeddingOptionsT", bound=EmbeddingOptions)


class EmbeddingDefense(Defense[EmbeddingOptionsT]):
    """Loads the run, embeds the split, assigns pseudo-classes; subclasses implement :meth:`score_class`."""

    needs_run: ClassVar[bool] = True

    def score_class(self, embeddings: NDArray[np.float64], everything: NDArray[np.float64]) -> ClassScores:
        """Scores of one pseudo-class's ``embeddings``; ``everything``: the embeddings of all examined samples."""
        raise NotImplementedError

    def run(self, inputs: DefenseInputs) -> DefenseReport:
        from trajbackdoor.defenses.model_access import embeddings
        from trajbackdoor.training.inference import load_run

        options = self.options
        run_dir = self.trained_run(inputs)
        dataset = inputs.dataset
        rows = inputs.rows()
        if len(rows) < options.pseudo_classes:
            raise ConfigError(
                f"defense {self.name!r}: split {inputs.split!r} of {dataset.path} has {len(rows)} samples, "
                f"fewer than pseudo_classes = {options.pseudo_classes}"
            )
        model, _ = load_run(run_dir, dataset)
        started = time.perf_counter()
        vectors = embeddings(model, dataset, rows, options.batch_size).astype(np.float64)
        labels = dataset_pseudo_classes(dataset, rows, options.pseudo_classes, options.seed)
        report = self.score_embeddings(vectors, labels)
        classes = report.info.pop("classes_table")
        return DefenseReport(
            defense=self.name,
            split=inputs.split,
            rows=rows,
            sample_ids=dataset.meta["sample_id"].to_numpy(dtype=str)[rows],
            scores=report.scores,
            flagged=report.flagged,
            summary={
                "n_samples": len(rows),
                "n_flagged": int(report.flagged.sum()),
                **report.info,
                "model_calls": len(rows),  # one embedding per sample (no retraining is part of this figure)
                "seconds": round(time.perf_counter() - started, 3),
            },
            options=options.model_dump(),
            tables={"classes": classes},
            columns={"pseudo_class": labels},
        )

    def score_embeddings(self, vectors: NDArray[np.float64], labels: NDArray[np.int64]) -> ClassScores:
        """Scores of every sample from its pseudo-class (the part the tests drive with planted embeddings)."""
        options = self.options
        n = len(labels)
        scores = np.full(n, np.nan)
        flagged = np.zeros(n, dtype=bool)
        records = []
        for label in np.unique(labels):  # a handful of pseudo-classes
            members = np.flatnonzero(labels == label)
            record: dict[str, Any] = {"pseudo_class": int(label), "size": len(members)}
            if len(members) >= options.min_class_size:
                found = self.score_class(vectors[members], vectors)
                scores[members], flagged[members] = found.scores, found.flagged
                record.update(found.info)
            records.append(record)
        examined = sum(record["size"] >= options.min_class_size for record in records)
        return ClassScores(
            scores, flagged, {"n_classes_examined": int(examined), "classes_table": pd.DataFrame(records)}
        )
