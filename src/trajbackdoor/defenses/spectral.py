"""Spectral signatures (Tran, Li and Madry, NeurIPS 2018) on the training data, per pseudo-class.

A backdoor leaves a trace in the learned representation: within the class the poisoned samples
share, their embeddings are shifted along one direction, which then dominates the class's centred
covariance. Score of a sample = its squared projection on the top right singular vector of the
class's centred embeddings; the defense removes (flags) the ``removal_factor`` x
``expected_poison_share`` highest-scoring samples of every pseudo-class (the paper's 1.5 x epsilon).

Pseudo-classes are k-means clusters of the futures (:mod:`~trajbackdoor.defenses.pseudo_classes`).
For one ranking over all classes, scores are divided by the class's noise level, its mean squared
spread along the *second* singular direction (sigma_2^2 / n): without a signature both directions
are alike and scores are ~1 on average; with one, the signature's samples stand far above their
class's noise (dividing by sigma_1^2 / n instead would shrink exactly the classes the poison inflates).

Limit (by construction, as in the paper): the signature works while the poison is a minority of its
class. TAR futures are alike (every brake TAR stops), so the TARs can make up most of the pseudo-class
they fall in, even at a modest overall ratio; then the class mean lies among them and the clean
samples project further (the ranking turns upside down). ``centre="global-median"`` keeps the
class's direction but measures from the median projection of *all* examined samples, which lies
among clean samples as long as the poison is a minority of the whole split (the assumption behind
``expected_poison_share`` anyway).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import pydantic
from numpy.typing import NDArray

from trajbackdoor.defenses.base import register_defense
from trajbackdoor.defenses.pseudo_classes import ClassScores, EmbeddingDefense, EmbeddingOptions


class SpectralOptions(EmbeddingOptions):
    #: the defender's guess of the poisoned share of a class (epsilon)
    expected_poison_share: float = pydantic.Field(default=0.1, gt=0.0, lt=1.0)
    #: flag removal_factor x expected_poison_share of every pseudo-class
    removal_factor: float = pydantic.Field(default=1.5, gt=0.0)
    #: where projections are measured from: the class mean (the paper) or the median projection of
    #: all examined samples (for poison that is a majority of its pseudo-class; see the module doc)
    centre: Literal["class", "global-median"] = "class"


def spectral_scores(
    embeddings: NDArray[np.floating], everything: NDArray[np.floating] | None = None
) -> tuple[NDArray[np.float64], float]:
    """Squared projections ``[n]`` on the top singular vector of the centred embeddings, over the noise level.

    The direction always comes from the class's own centred embeddings; projections are measured
    from the class mean, or, given ``everything`` (all examined samples' embeddings), from the median
    of their projections on that direction. Returns the normalised scores and the share of the
    centred variance the top direction holds.
    """
    x = np.asarray(embeddings, dtype=np.float64)
    mean = x.mean(axis=0)
    centred = x - mean
    _, singular, vt = np.linalg.svd(centred, full_matrices=False)
    direction = vt[0]
    origin = 0.0 if everything is None else float(np.median((np.asarray(everything, np.float64) - mean) @ direction))
    projection = (centred @ direction - origin) ** 2
    # the class's noise level: its mean squared spread along the second direction (the first if alone)
    noise = float(singular[1 if len(singular) > 1 else 0] ** 2) / len(x)
    total = float((singular**2).sum())
    scores = projection / noise if noise > 0 else np.zeros(len(x))
    return scores, (float(singular[0] ** 2) / total if total else 0.0)


@register_defense("spectral")
class SpectralSignatures(EmbeddingDefense[SpectralOptions]):
    """Data-side (needs a run): squared projection of embeddings on the top singular vector, per pseudo-class."""

    def score_class(self, embeddings: NDArray[np.float64], everything: NDArray[np.float64]) -> ClassScores:
        options = self.options
        scores, top_share = spectral_scores(embeddings, everything if options.centre == "global-median" else None)
        count = min(len(scores), math.ceil(options.removal_factor * options.expected_poison_share * len(scores) - 1e-9))
        flagged = np.zeros(len(scores), dtype=bool)
        flagged[np.argsort(-scores, kind="stable")[:count]] = True
        info = {"top_direction_variance_share": top_share, "max_score": float(scores.max()), "n_flagged": count}
        return ClassScores(scores, flagged, info)
