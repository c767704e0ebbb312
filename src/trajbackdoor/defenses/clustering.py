"""Clustering defense: k-means on the target futures, and how many samples a defender must inspect.

The paper's idea: TAR futures are unusual, so k-means on the futures puts them in clusters of their
own; a defender then inspects a few samples per cluster. For every k in ``k_min..k_max`` this module
fits k-means (scikit-learn, seeded, ``n_init`` fixed, Lloyd) on the flattened target futures
``fut_xy[:, 0]`` (``[N, T*2]``, float32) of one split and reports two inspection budgets:

``paper_budget`` (the paper's rule; needs the manifest, i.e. a defender who knows which clusters hold
    TARs): in a cluster where a share p of the samples are TARs, inspecting n samples at random
    misses every TAR with probability (1 - p)^n; the cluster needs the least n with
    (1 - p)^n <= ``miss_probability`` (0.01: p = 0.5 -> 7, p = 0.9 -> 2, p >= 0.99 -> 1), capped by
    the cluster's size (inspecting a whole cluster finds all its TARs). Summed over the clusters that
    hold TARs.

``honest_budget`` (computed from the cluster sizes only): the defender does not know which clusters
    hold TARs, so it must treat every cluster alike. The premise of the defense is that the TARs
    dominate the clusters they fall in; the defender fixes the smallest TAR share it wants to catch,
    ``honest_min_share`` (default 0.5: "a cluster at least half poisoned"), and inspects in *every*
    cluster the n that the paper's rule gives for that share (7 for 0.5), capped by the cluster's
    size. So it catches, with probability >= 1 - ``miss_probability`` per cluster, every cluster
    poisoned at least that much, and the budget grows about linearly with k. Why this rule: it is the
    paper's own criterion applied without the knowledge the paper assumes, it needs nothing the
    defender lacks, and its guarantee is stated in the same terms (a per-cluster miss probability).
    Alternatives (inspecting clusters smallest first) give no guarantee at any stopping point.
    Where a manifest exists the table also gives ``honest_detection_probability``: the chance that
    the honest inspection sees at least one TAR, and ``paper_budget_majority``: the paper's rule
    summed only over the clusters where TARs make up at least ``honest_min_share``. The paper's sum
    over *every* cluster holding a TAR is dominated by clusters with a few stray TARs (p = 0.02
    needs 228 samples), which is why it can exceed the honest budget: the two answer different
    questions (find the TARs of every contaminated cluster vs. notice the backdoor).

Per-sample score (for the evaluator): cluster rarity, the mean over k = ``k_min..score_k_max`` of
-log(share of the samples in the sample's cluster); samples that keep landing in small clusters score
high. Rarity can only point at TARs while an average cluster (a share 1/k) is larger than the TARs'
cluster (about the poisoning ratio r), i.e. for k < 1/r: at k = 50 a 5 % TAR cluster is larger than
average and would score as *common*. Hence the default ``score_k_max`` = 10 (ratios up to ~10 %).
The defense flags the ``flag_share`` highest-scoring samples.

Invalid future points are filled by holding the last valid position (the present, the origin, before
the first valid point), so every sample has a full vector.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pydantic
from numpy.typing import NDArray
from sklearn.cluster import KMeans

from trajbackdoor.core.console import plain_track
from trajbackdoor.core.errors import ConfigError
from trajbackdoor.defenses.base import Defense, DefenseInputs, DefenseOptions, DefenseReport, register_defense

#: The paper's reference: fewer than 200 inspected samples at 5 % poisoning.
PAPER_REFERENCE_BUDGET = 200


class ClusteringOptions(DefenseOptions):
    k_min: int = pydantic.Field(default=2, ge=2)
    k_max: int = pydantic.Field(default=50, ge=2)
    #: k-means restarts per k (k-means++ seeding); 1 keeps 49 fits over 30k futures well under a minute
    n_init: int = pydantic.Field(default=1, ge=1)
    max_iter: int = pydantic.Field(default=300, ge=1)
    #: k-means convergence tolerance (scikit-learn's default; 1e-3 saves ~40 % time, ~0.3 % inertia)
    tol: float = pydantic.Field(default=1e-4, ge=0.0)
    seed: int = 0
    #: the accepted chance of missing every TAR of a cluster
    miss_probability: float = pydantic.Field(default=0.01, gt=0.0, lt=1.0)
    #: the honest defender's smallest TAR share of a cluster it wants to catch
    honest_min_share: float = pydantic.Field(default=0.5, gt=0.0, le=1.0)
    #: rarity scores average the clusterings with k_min <= k <= score_k_max (see the module docstring)
    score_k_max: int = pydantic.Field(default=10, ge=2)
    #: share of the samples flagged (highest rarity first)
    flag_share: float = pydantic.Field(default=0.1, ge=0.0, le=1.0)


def inspection_budget(tar_share: NDArray[np.floating] | float, miss_probability: float = 0.01) -> NDArray[np.int64]:
    """The least n with (1 - p)^n <= ``miss_probability`` for each TAR share p (0 where p = 0).

    p = 0.5 -> 7 and p >= 0.9 -> 2 at ``miss_probability`` = 0.01 (the paper's examples; p >= 0.99
    needs a single sample).
    """
    p = np.asarray(tar_share, dtype=np.float64)
    if ((p < 0) | (p > 1)).any():
        raise ValueError("TAR shares must lie in [0, 1]")
    with np.errstate(divide="ignore", invalid="ignore"):
        exact = np.log(miss_probability) / np.log1p(-p)
    # the 1e-9 slack keeps exact boundaries (p = 0.9: log(0.01) / log(0.1) = 2) from rounding up
    n = np.ceil(np.where((p > 0) & (p < 1), exact, 1.0) - 1e-9)
    n = np.where(p >= 1, 1.0, np.where(p <= 0, 0.0, np.maximum(n, 1.0)))
    return n.astype(np.int64)


def future_features(fut_xy: NDArray[np.floating], fut_valid: NDArray[np.bool_]) -> NDArray[np.float32]:
    """Targets' futures ``[N, T, 2]`` as k-means vectors ``[N, T*2]``, invalid points filled by holding."""
    fut_xy = np.asarray(fut_xy, dtype=np.float32)
    n, t, _ = fut_xy.shape
    # index of the last valid point at or before each step (-1 = none yet: the present, the origin)
    step = np.where(fut_valid, np.arange(t)[None, :], -1)
    last = np.maximum.accumulate(step, axis=1)
    padded = np.concatenate([np.zeros((n, 1, 2), dtype=np.float32), fut_xy], axis=1)
    filled = np.take_along_axis(padded, (last + 1)[..., None], axis=1)
    return np.ascontiguousarray(filled.reshape(n, t * 2))


def fit_kmeans(
    features: NDArray[np.float32], k: int, seed: int = 0, n_init: int = 1, max_iter: int = 300, tol: float = 1e-4
) -> tuple[NDArray[np.int64], float]:
    """Labels ``[N]`` and inertia of a seeded k-means fit (deterministic for given inputs).

    Runs on one OpenMP/BLAS thread: scikit-learn's Lloyd sums each chunk's centre updates per
    thread, so the float32 sums (hence the inertia, in its 6th digit, and at times the labels)
    depend on the thread count. One thread makes a result the same on every machine, and on these
    sizes it is not slower (seven fits of k = 2..50 on 19.5k futures: 0.96 s on 1 thread, 4.7 s on 2,
    on a busy 2-core machine).
    """
    from threadpoolctl import threadpool_limits

    model = KMeans(n_clusters=k, n_init=n_init, max_iter=max_iter, tol=tol, random_state=seed, algorithm="lloyd")
    with threadpool_limits(1):
        labels = model.fit_predict(features)
    return labels.astype(np.int64), float(model.inertia_)


def cluster_budgets(
    labels: NDArray[np.integer],
    k: int,
    is_tar: NDArray[np.bool_] | None,
    miss_probability: float = 0.01,
    honest_min_share: float = 0.5,
) -> dict[str, Any]:
    """Both inspection budgets of one clustering (see the module docstring); ``is_tar`` None = unknown."""
    sizes = np.bincount(labels, minlength=k)
    nonempty = sizes > 0
    honest_n = int(inspection_budget(honest_min_share, miss_probability))
    honest_per_cluster = np.minimum(honest_n, sizes)
    out: dict[str, Any] = {
        "k": k,
        "n_samples": int(sizes.sum()),
        "n_clusters_nonempty": int(nonempty.sum()),
        "smallest_cluster": int(sizes[nonempty].min()) if nonempty.any() else 0,
        "honest_budget": int(honest_per_cluster.sum()),
        "paper_budget": None,
        "paper_budget_majority": None,
        "n_tar_clusters": None,
        "max_tar_share": None,
        "honest_detection_probability": None,
    }
    if is_tar is None:
        return out
    tars = np.bincount(labels, weights=np.asarray(is_tar, dtype=np.float64), minlength=k)
    holds = tars > 0
    share = np.divide(tars, sizes, out=np.zeros(k), where=nonempty)
    paper_per_cluster = np.minimum(inspection_budget(share, miss_probability), sizes)
    # chance the honest inspection misses every TAR of a cluster: (1 - p)^n, 0 when it inspects it all
    miss = np.where(honest_per_cluster >= sizes, 0.0, (1.0 - share) ** honest_per_cluster)
    any_tar = bool(holds.any())
    out.update(
        paper_budget=int(paper_per_cluster[holds].sum()),
        paper_budget_majority=int(paper_per_cluster[holds & (share >= honest_min_share)].sum()),
        n_tar_clusters=int(holds.sum()),
        max_tar_share=float(share[holds].max()) if any_tar else None,
        honest_detection_probability=float(1.0 - np.prod(miss[holds])) if any_tar else None,
    )
    return out


def rarity_scores(all_labels: NDArray[np.int64]) -> NDArray[np.float64]:
    """Mean over clusterings ``[n_k, N]`` of -log(share of the samples in each sample's cluster)."""
    n_k, n = all_labels.shape
    total = np.zeros(n)
    for labels in all_labels:
        sizes = np.bincount(labels)
        total += -np.log(sizes[labels] / n)
    return total / max(n_k, 1)


def flag_top(scores: NDArray[np.float64], share: float) -> NDArray[np.bool_]:
    """The ``ceil(share * N)`` highest scores (ties broken by position, deterministic)."""
    count = math.ceil(share * len(scores) - 1e-9)
    flagged = np.zeros(len(scores), dtype=bool)
    flagged[np.argsort(-scores, kind="stable")[:count]] = True
    return flagged


@register_defense("clustering")
class ClusteringDefense(Defense[ClusteringOptions]):
    """k-means on target futures for k in k_min..k_max: the paper's and an honest inspection budget."""

    def run(self, inputs: DefenseInputs) -> DefenseReport:
        options = self.options
        if options.k_max < options.k_min:
            raise ConfigError(f"defense 'clustering': k_max {options.k_max} < k_min {options.k_min}")
        dataset = inputs.dataset
        rows = inputs.rows()
        n = len(rows)
        if n < options.k_max:
            raise ConfigError(
                f"defense 'clustering': split {inputs.split!r} of {dataset.path} has {n} samples, "
                f"fewer than k_max = {options.k_max}"
            )
        features = future_features(
            np.asarray(dataset.arrays["fut_xy"][rows])[:, 0], np.asarray(dataset.arrays["fut_valid"][rows])[:, 0]
        )
        is_tar = np.isin(rows, inputs.poisoned_rows()) if inputs.manifest is not None else None
        ks = list(range(options.k_min, options.k_max + 1))
        all_labels = np.zeros((len(ks), n), dtype=np.int64)
        entries = []
        for i, k in enumerate(plain_track(ks, "k-means")):
            labels, inertia = fit_kmeans(features, k, options.seed, options.n_init, options.max_iter, options.tol)
            all_labels[i] = labels
            entry = cluster_budgets(labels, k, is_tar, options.miss_probability, options.honest_min_share)
            entry["inertia"] = inertia
            entries.append(entry)
        budgets = pd.DataFrame(entries)
        scores = rarity_scores(all_labels[np.asarray(ks) <= max(options.score_k_max, options.k_min)])
        summary: dict[str, Any] = {
            "n_samples": n,
            "k_min": options.k_min,
            "k_max": options.k_max,
            "honest_samples_per_cluster": int(inspection_budget(options.honest_min_share, options.miss_probability)),
            "honest_budget_min": int(budgets["honest_budget"].min()),
            "honest_budget_max": int(budgets["honest_budget"].max()),
        }
        if is_tar is not None:
            paper = budgets["paper_budget"].to_numpy(dtype=np.float64)
            summary.update(
                n_poisoned=int(is_tar.sum()),
                poisoned_share=float(is_tar.mean()),
                paper_budget_min=int(paper.min()),
                paper_budget_min_k=int(budgets["k"].to_numpy()[int(np.argmin(paper))]),
                paper_budget_max=int(paper.max()),
                paper_budget_below_reference_all_k=bool((paper < PAPER_REFERENCE_BUDGET).all()),
            )
        return DefenseReport(
            defense=self.name,
            split=inputs.split,
            rows=rows,
            sample_ids=dataset.meta["sample_id"].to_numpy(dtype=str)[rows],
            scores=scores,
            flagged=flag_top(scores, options.flag_share),
            summary=summary,
            options=options.model_dump(),
            tables={"budgets": budgets},
            columns={f"cluster_k{k}": all_labels[i].astype(np.int32) for i, k in enumerate(ks)},
        )

    def write_figures(self, report: DefenseReport, directory: Path) -> list[Path]:
        if "budgets" not in report.tables:
            return []
        return plot_budgets(report.tables["budgets"], directory / "budget_vs_k", title=_title(report))


def _title(report: DefenseReport) -> str:
    share = report.summary.get("poisoned_share")
    poisoned = f", {100 * share:.1f} % poisoned" if share is not None else ""
    return f"Inspection budget vs k ({report.split} split, {len(report)} samples{poisoned})"


def plot_budgets(budgets: pd.DataFrame, stem: Path, title: str = "") -> list[Path]:
    """Budget-versus-k figure (PNG and PDF at ``stem``): paper's and honest budget, the 200 line."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), layout="constrained")
    k = budgets["k"].to_numpy()
    ax.plot(k, budgets["honest_budget"].to_numpy(dtype=float), marker=".", label="honest defender (sizes only)")
    paper = pd.to_numeric(budgets["paper_budget"], errors="coerce").to_numpy(dtype=float)
    if np.isfinite(paper).any():
        ax.plot(k, paper, marker=".", label="paper's rule (knows TAR clusters)")
    ax.axhline(PAPER_REFERENCE_BUDGET, color="grey", linestyle="--", linewidth=1, label="paper: < 200")
    ax.set_xlabel("number of clusters k")
    ax.set_ylabel("samples to inspect (99 % per cluster)")
    ax.set_xlim(k.min(), k.max())
    highest = np.nanmax(np.concatenate([paper, budgets["honest_budget"].to_numpy(dtype=float)]))
    if highest > 10 * PAPER_REFERENCE_BUDGET:  # keep the 200 line readable beside budgets in the thousands
        ax.set_yscale("log")
    else:
        ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title, fontsize=10)
    paths = []
    for suffix in (".png", ".pdf"):
        path = stem.with_suffix(suffix)
        tmp = path.with_name(f".{path.name}.tmp{suffix}")
        fig.savefig(tmp, dpi=150, metadata={"CreationDate": None} if suffix == ".pdf" else {})  # same bytes
        tmp.replace(path)
        paths.append(path)
    plt.close(fig)
    return paths
