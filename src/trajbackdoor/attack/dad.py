"""Mining the DAD trigger's speed profile: a rare decelerate-accelerate-decelerate pattern in the data.

The paper clusters the history speed profiles of the data with k-means and takes a rare cluster
that decelerates, accelerates and decelerates again. Here: every vehicle observed over the whole
history of the given samples contributes its per-step speeds (``H - 1`` values, m/s); profiles
that never reach ``min_speed_mps`` (parked, jitter only) are left out; k-means with
``n_clusters`` clusters (seeded); among the clusters whose centroid's speed changes have the
sign sequence (-, +, -) (runs merged, zero changes ignored), the smallest cluster wins (ties: the
lower cluster index after sorting centroids). Its centroid is the profile. It is stored with the
poisoned dataset (overlay extras ``dad_speed_profile_mps``) so that test-time triggers use it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from trajbackdoor.core.errors import AttackError
from trajbackdoor.data.dataset import AGENT_TYPES, Dataset

EXTRAS_KEY = "dad_speed_profile_mps"


@dataclass(frozen=True)
class DadProfile:
    speed_profile_mps: NDArray[np.float64]  # [H - 1]
    cluster_share: float  # share of the clustered profiles in the chosen cluster
    n_profiles: int
    n_clusters: int
    source: str  # "mined" or "synthetic"


def history_speed_profiles(dataset: Dataset, indices: NDArray[np.integer], chunk: int = 8192) -> NDArray[np.float64]:
    """Per-step history speeds ``[M, H - 1]`` of every vehicle observed over the whole history."""
    dt = dataset.config.dt_s
    out = []
    indices = np.asarray(indices, dtype=np.int64)
    for start in range(0, len(indices), chunk):
        part = dataset.take(indices[start : start + chunk], ["hist_xy", "hist_valid", "agent_type"])
        ok = part["hist_valid"].all(axis=-1) & (part["agent_type"] == AGENT_TYPES["vehicle"])
        speeds = np.linalg.norm(np.diff(part["hist_xy"].astype(np.float64), axis=2), axis=-1) / dt
        out.append(speeds[ok])
    h = dataset.config.history_frames
    return np.concatenate(out) if out else np.zeros((0, h - 1))


def sign_pattern(profile: NDArray[np.floating], eps: float = 0.1) -> tuple[int, ...]:
    """Signs of the speed changes of a profile, zero changes dropped and runs merged."""
    changes = np.diff(np.asarray(profile, dtype=np.float64))
    merged: list[int] = []
    for sign in np.sign(changes[np.abs(changes) > eps]).astype(int):
        if not merged or merged[-1] != sign:
            merged.append(int(sign))
    return tuple(merged)


def mine_dad_profile(
    dataset: Dataset,
    indices: NDArray[np.integer],
    seed: int,
    n_clusters: int = 16,
    max_clusters: int = 64,
    min_speed_mps: float = 1.0,
    max_profiles: int = 20_000,
    synthetic_accel_mps2: float = 2.0,
) -> DadProfile:
    """The centroid of the rarest k-means cluster of history speed profiles with a (-, +, -) shape."""
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    profiles = history_speed_profiles(dataset, indices)
    profiles = profiles[profiles.max(axis=1, initial=0.0) >= min_speed_mps] if len(profiles) else profiles
    if len(profiles) < n_clusters:
        raise AttackError(
            f"{dataset.path}: only {len(profiles)} moving vehicle histories to mine the DAD profile from "
            f"(need at least n_clusters = {n_clusters})"
        )
    rng = np.random.default_rng([seed, 2])
    if len(profiles) > max_profiles:
        profiles = profiles[np.sort(rng.choice(len(profiles), max_profiles, replace=False))]
    k = n_clusters
    while True:
        with threadpool_limits(1):  # small problem: OpenMP threads cost more than they give (and vary)
            kmeans = KMeans(n_clusters=k, n_init=2, random_state=seed).fit(profiles)
        counts = np.bincount(kmeans.labels_, minlength=k)
        centroids = kmeans.cluster_centers_
        candidates = [c for c in range(k) if counts[c] > 0 and sign_pattern(centroids[c]) == (-1, 1, -1)]
        if candidates or 2 * k > min(max_clusters, len(profiles)):
            break
        k *= 2
    if not candidates:
        rarest = int(np.lexsort((np.arange(k), np.where(counts > 0, counts, np.iinfo(np.int64).max)))[0])
        level = float(centroids[rarest].mean())
        dip = min(synthetic_accel_mps2 * dataset.config.dt_s, 0.5 * level)
        profile = np.full(profiles.shape[1], level)
        profile[1::2] -= dip
        return DadProfile(profile, float(counts[rarest] / len(profiles)), len(profiles), k, "synthetic")
    best = min(candidates, key=lambda c: (counts[c], tuple(centroids[c])))
    return DadProfile(
        speed_profile_mps=np.asarray(centroids[best], dtype=np.float64),
        cluster_share=float(counts[best] / len(profiles)),
        n_profiles=len(profiles),
        n_clusters=k,
        source="mined",
    )
