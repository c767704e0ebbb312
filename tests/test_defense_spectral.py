"""Spectral signatures and activation clustering: planted embeddings with a known answer, clean data, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from defense_data import defense_setup, single_thread
from trajbackdoor.defenses.activation_clustering import ActivationClustering
from trajbackdoor.defenses.evaluator import auroc
from trajbackdoor.defenses.pseudo_classes import pseudo_classes
from trajbackdoor.defenses.spectral import SpectralSignatures, spectral_scores

__all__ = ["defense_setup", "single_thread"]  # fixtures


def planted(n_per_class: int, poison_share: float, shift: float, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Three pseudo-classes of 32-d Gaussian embeddings; in class 0 a share is moved along one direction."""
    rng = np.random.default_rng(seed)
    labels = np.repeat(np.arange(3), n_per_class)
    centres = rng.normal(0.0, 5.0, (3, 32))
    x = centres[labels] + rng.normal(0.0, 1.0, (len(labels), 32))
    poisoned = np.zeros(len(labels), bool)
    poisoned[: int(poison_share * n_per_class)] = True
    direction = rng.normal(size=32)
    x[poisoned] += shift * direction / np.linalg.norm(direction)
    return x, labels, poisoned


def test_spectral_signatures_find_a_planted_direction() -> None:
    x, labels, poisoned = planted(300, 0.1, shift=6.0)
    found = SpectralSignatures(expected_poison_share=0.1).score_embeddings(x, labels)
    assert auroc(found.scores, poisoned) >= 0.99
    assert found.flagged[poisoned].mean() >= 0.95  # removes 1.5 x 10 % of each class: every planted sample
    # each class loses exactly ceil(1.5 * 0.1 * n): the stated removal
    assert np.bincount(labels[found.flagged]).tolist() == [45, 45, 45]


def test_spectral_scores_are_flat_without_a_signature_and_reproducible() -> None:
    x, labels, _ = planted(300, 0.0, shift=0.0)
    scores, top_share = spectral_scores(x[labels == 0])
    assert 1.0 <= scores.mean() < 1.5  # sigma_1^2 / sigma_2^2 of isotropic noise
    assert top_share < 0.1  # no direction dominates isotropic noise (32 dims: 1/32 each, plus sampling spread)
    again = SpectralSignatures().score_embeddings(x, labels)
    np.testing.assert_array_equal(SpectralSignatures().score_embeddings(x, labels).scores, again.scores)


def test_activation_clustering_flags_a_small_separate_cluster_only() -> None:
    x, labels, poisoned = planted(300, 0.2, shift=12.0)
    found = ActivationClustering().score_embeddings(x, labels)
    assert (found.flagged == poisoned).all()
    assert auroc(found.scores, poisoned) >= 0.99
    clean_x, clean_labels, _ = planted(300, 0.0, shift=0.0)
    assert not ActivationClustering().score_embeddings(clean_x, clean_labels).flagged.any()  # no false alarm


def test_activation_clustering_leaves_a_poisoned_majority_alone() -> None:
    """The rule flags a cluster below a third of its class; a 40 % poisoned class is a split it does not call."""
    x, labels, poisoned = planted(300, 0.4, shift=12.0)
    found = ActivationClustering().score_embeddings(x, labels)
    assert not found.flagged.any()
    # it did find the split: the poisoned 40 % score as the smaller cluster (1 - 0.4 + margin)
    assert (found.scores[poisoned] > 0.55).all() and (found.scores[labels == 0][~poisoned[labels == 0]] < 0.45).all()


def test_pseudo_classes_group_similar_futures_deterministically() -> None:
    t = np.arange(1, 13) * 0.5
    rng = np.random.default_rng(0)
    speeds = np.r_[np.full(50, 2.0), np.full(50, 12.0)] + rng.normal(0, 0.1, 100)
    fut = np.stack([speeds[:, None] * t, np.zeros((100, 12))], axis=-1)
    valid = np.ones((100, 12), bool)
    labels = pseudo_classes(fut, valid, 2, seed=0)
    assert len(set(labels[:50])) == 1 and len(set(labels[50:])) == 1 and labels[0] != labels[-1]
    np.testing.assert_array_equal(labels, pseudo_classes(fut, valid, 2, seed=0))


@pytest.mark.parametrize("name", ["spectral", "activation-clustering"])
def test_cli_runs_on_a_trained_run(name: str, defense_setup: dict[str, Path], tmp_path: Path) -> None:
    from trajbackdoor.cli.app import main

    out = tmp_path / name
    args = ["defend", name, "--data", str(defense_setup["poisoned"]), "--run", str(defense_setup["autobot_run"])]
    assert main([*args, "--out", str(out), "-o", "pseudo_classes=4"]) in (0, None)
    report = json.loads((out / "report.json").read_text())
    assert report["kind"] == "data-side" and report["evaluation"]["n_poisoned"] > 0
    assert 0.0 <= report["evaluation"]["auroc"] <= 1.0
    assert (out / "classes.csv").exists()


def test_a_poisoned_majority_turns_the_class_centred_ranking_upside_down_and_the_global_median_rights_it() -> None:
    """60 % of one pseudo-class carries a trigger feature (a direction the classes do not differ along).

    Measured from the class mean, the clean 40 % project further; measured from the median of all
    samples (80 % clean overall), the poisoned ones do.
    """
    rng = np.random.default_rng(1)
    labels = np.repeat(np.arange(3), 300)
    centres = np.zeros((3, 32))
    centres[:, 1:] = rng.normal(0.0, 5.0, (3, 31))  # the classes differ off the trigger axis (dim 0)
    x = centres[labels] + rng.normal(0.0, 1.0, (900, 32))
    poisoned = np.zeros(900, bool)
    poisoned[:180] = True
    x[poisoned, 0] += 6.0
    paper = SpectralSignatures(expected_poison_share=0.2).score_embeddings(x, labels)
    robust = SpectralSignatures(expected_poison_share=0.2, centre="global-median").score_embeddings(x, labels)
    in_class = labels == 0
    assert auroc(paper.scores[in_class], poisoned[in_class]) < 0.3
    assert auroc(robust.scores[in_class], poisoned[in_class]) > 0.99
    assert auroc(robust.scores, poisoned) >= 0.95 > auroc(paper.scores, poisoned)
