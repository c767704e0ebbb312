"""Activation clustering (Chen et al., 2018) on the training data, per pseudo-class.

Within a class, clean and poisoned samples are activated differently (the poisoned by the trigger),
so 2-means on the class's embeddings splits them; a class whose smaller cluster holds less than
``small_share`` (a third) of its samples is called poisoned and that cluster flagged. Embeddings are
first reduced to ``components`` (10) principal components of the class (as in the paper, which
reduces with ICA/PCA to 10). k-means is seeded (``seed``, 10 restarts), so the result is reproducible.

Score (for the inspection curve and AUROC): 1 - the share of the class in the sample's own cluster
(0.5 for an even split; near 1 for a small, separate cluster), plus, to order within a cluster,
a small term for how much closer the sample lies to its own centre than to the other (its
silhouette-like margin in [0, 1], weighted 0.01). Pseudo-classes: :mod:`~trajbackdoor.defenses.pseudo_classes`.
"""

from __future__ import annotations

import numpy as np
import pydantic
from numpy.typing import NDArray
from sklearn.cluster import KMeans
from threadpoolctl import threadpool_limits

from trajbackdoor.defenses.base import register_defense
from trajbackdoor.defenses.pseudo_classes import ClassScores, EmbeddingDefense, EmbeddingOptions


class ActivationClusteringOptions(EmbeddingOptions):
    components: int = pydantic.Field(default=10, ge=1)
    #: a smaller cluster below this share of its class is flagged
    small_share: float = pydantic.Field(default=1.0 / 3.0, gt=0.0, le=0.5)


def two_means(embeddings: NDArray[np.floating], components: int, seed: int) -> tuple[NDArray[np.int64], NDArray]:
    """Labels ``[n]`` of seeded 2-means on the top ``components`` principal components, and the distances ``[n, 2]``."""
    x = np.asarray(embeddings, dtype=np.float64)
    centred = x - x.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    reduced = centred @ vt[: min(components, vt.shape[0])].T
    model = KMeans(n_clusters=2, n_init=10, random_state=seed, algorithm="lloyd")
    with threadpool_limits(1):  # a small fit: OpenMP threads only contend
        labels = model.fit_predict(reduced).astype(np.int64)
    return labels, model.transform(reduced)


@register_defense("activation-clustering")
class ActivationClustering(EmbeddingDefense[ActivationClusteringOptions]):
    """Data-side (needs a run): 2-means on the PCA of embeddings per pseudo-class; flags a small cluster."""

    def score_class(self, embeddings: NDArray[np.float64], everything: NDArray[np.float64]) -> ClassScores:
        options = self.options
        labels, distance = two_means(embeddings, options.components, options.seed)
        sizes = np.bincount(labels, minlength=2)
        share = sizes / len(labels)
        small = int(np.argmin(sizes))
        own = distance[np.arange(len(labels)), labels]
        other = distance[np.arange(len(labels)), 1 - labels]
        margin = (other - own) / np.maximum(np.maximum(other, own), 1e-12)
        scores = 1.0 - share[labels] + 0.01 * margin
        poisoned = bool(share[small] < options.small_share)
        flagged = (labels == small) & poisoned
        info = {"smaller_share": float(share[small]), "called_poisoned": poisoned}
        return ClassScores(scores, flagged, info)
