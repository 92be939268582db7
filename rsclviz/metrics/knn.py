"""Cross-episode KNN classification accuracy with episode-bootstrap intervals.

Protocol (the RS-CL paper's cross-scene KNN, made explicit): a sample is classified by the
majority label of its k nearest neighbours taken only from OTHER episodes (optionally only from
the same `group`, e.g. the same task); vote ties go to the label of the nearer neighbour.
In rsclviz's analysis datasets every execution is in a different scene, so no sample can be
classified by its own trajectory's neighbours. Never split by frame: a random frame split scores
~100% on data with no signal at all, because consecutive frames are near-duplicates.

Reported: accuracy, balanced accuracy (mean per-class recall), a 95% percentile bootstrap
interval over episodes (episodes resampled with replacement, n_boot times), and two chance levels:
`chance`, the accuracy of always predicting the majority label of the same candidate pool (other
episodes, same group), computed per sample -- with balanced classes this leave-one-episode-out
majority is biased AGAINST the true label and can be 0 -- and `chance_prior` = sum_c p_c^2, the
expected accuracy of guessing labels at their overall frequencies.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rsclviz.metrics.neighbors import knn_graph
from rsclviz.metrics.phase import phase_labels


@dataclass(frozen=True)
class KNNResult:
    accuracy: float
    balanced_accuracy: float
    ci95: tuple[float, float]
    chance: float
    chance_prior: float
    k: int
    metric: str
    n_samples: int
    n_episodes: int
    n_classes: int
    predictions: np.ndarray = field(repr=False)

    def to_dict(self) -> dict:
        return {"value": self.accuracy, "ci95": [self.ci95[0], self.ci95[1]],
                "chance": self.chance, "chance_prior": self.chance_prior,
                "balanced": self.balanced_accuracy, "k": self.k,
                "metric": self.metric, "n_classes": self.n_classes}


def vote(neighbor_labels: np.ndarray) -> np.ndarray:
    """Majority vote per row of neighbour labels [N, k] (best first); ties -> nearer neighbour's label."""
    nl = np.asarray(neighbor_labels)
    k = nl.shape[1]
    counts = (nl[:, :, None] == nl[:, None, :]).sum(axis=2)  # [N, k]: votes for the label at j
    score = counts * (k + 1) + (k - np.arange(k))[None, :]
    return nl[np.arange(len(nl)), np.argmax(score, axis=1)]


def _chance(y: np.ndarray, episode_idx: np.ndarray, group_idx: np.ndarray, n_classes: int) -> np.ndarray:
    """Per-sample correctness [N] of predicting the majority class of the candidate pool."""
    n_ep = episode_idx.max() + 1
    n_g = group_idx.max() + 1
    ep_counts = np.zeros((n_ep, n_classes), dtype=np.int64)
    np.add.at(ep_counts, (episode_idx, y), 1)
    g_counts = np.zeros((n_g, n_classes), dtype=np.int64)
    np.add.at(g_counts, (group_idx, y), 1)
    ep_group = np.zeros(n_ep, dtype=np.int64)
    ep_group[episode_idx] = group_idx
    pool = g_counts[ep_group] - ep_counts  # [n_ep, C]
    majority = np.argmax(pool, axis=1)  # ties -> lowest class index
    return y == majority[episode_idx]


def _bootstrap_ci(correct: np.ndarray, episode_idx: np.ndarray, n_boot: int, seed: int) -> tuple[float, float]:
    n_ep = episode_idx.max() + 1
    c = np.bincount(episode_idx, weights=correct.astype(np.float64), minlength=n_ep)
    m = np.bincount(episode_idx, minlength=n_ep).astype(np.float64)
    rng = np.random.default_rng(seed)
    w = rng.multinomial(n_ep, np.full(n_ep, 1.0 / n_ep), size=n_boot).astype(np.float64)
    acc = (w @ c) / (w @ m)
    lo, hi = np.percentile(acc, [2.5, 97.5])
    return float(lo), float(hi)


def knn_accuracy(features: np.ndarray, labels: np.ndarray, episode: np.ndarray, k: int = 5,
                 metric: str = "euclidean", group: np.ndarray | None = None,
                 n_boot: int = 1000, seed: int = 0, block: int | None = None) -> KNNResult:
    """Cross-episode KNN accuracy of `labels` [N] (int or str) from `features` [N, d].

    episode [N]: neighbours never come from the sample's own episode. group [N], optional:
    neighbours only come from the same group (e.g. task). metric: "euclidean" (default) or
    "cosine".
    """
    x = np.asarray(features)
    labels = np.asarray(labels)
    episode = np.asarray(episode)
    n = len(x)
    if x.ndim != 2:
        raise ValueError(f"features must be 2-D [N, d], got shape {x.shape}")
    if len(labels) != n or len(episode) != n or group is not None and len(group) != n:
        raise ValueError("features, labels, episode (and group) must have the same length")
    if not np.all(np.isfinite(x)):
        raise ValueError("features must be finite (found NaN or inf)")
    if metric not in ("euclidean", "cosine"):
        raise ValueError("metric must be 'euclidean' or 'cosine'")
    _, episode_idx = np.unique(episode, return_inverse=True)
    n_episodes = int(episode_idx.max()) + 1 if n else 0
    if n_episodes < 2:
        raise ValueError(f"cross-episode KNN needs at least 2 episodes (got {n_episodes})")
    group_idx = np.zeros(n, dtype=np.int64) if group is None else np.unique(group, return_inverse=True)[1]
    classes, y = np.unique(labels, return_inverse=True)

    graph = knn_graph(x, k, metric, exclude=episode_idx, group=None if group is None else group_idx,
                      block=block)
    pred = vote(y[graph.indices])
    correct = pred == y
    recalls = [np.mean(correct[y == c]) for c in range(len(classes))]
    chance = _chance(y, episode_idx, group_idx, len(classes))
    return KNNResult(
        accuracy=float(np.mean(correct)), balanced_accuracy=float(np.mean(recalls)),
        ci95=_bootstrap_ci(correct, episode_idx, n_boot, seed), chance=float(np.mean(chance)),
        chance_prior=float(np.sum((np.bincount(y) / n) ** 2)),
        k=k, metric=metric, n_samples=n, n_episodes=n_episodes, n_classes=len(classes),
        predictions=classes[pred])


def phase_accuracy(bundle, k: int = 5, n_phases: int = 32, metric: str = "euclidean",
                   n_boot: int = 1000, seed: int = 0, phases=None) -> KNNResult:
    """Task-phase KNN accuracy of a `Bundle`: DTW phase labels from its states, neighbours from
    other episodes of the same group. phases: the bundle's `PhaseLabels` when already computed
    (`rsclviz.report.bundle_phases`), else they are computed here."""
    groups = bundle.groups
    if phases is None:
        phases = phase_labels(bundle.states, bundle.episode, groups, n_phases)
    elif phases.n_phases != n_phases or len(phases.labels) != bundle.n:
        raise ValueError(f"phases were computed with n_phases={phases.n_phases} for "
                         f"{len(phases.labels)} samples, not n_phases={n_phases} for {bundle.n}")
    return knn_accuracy(bundle.embeddings, phases.labels, bundle.episode, k=k, metric=metric,
                        group=groups, n_boot=n_boot, seed=seed)


def scene_accuracy(bundle, k: int = 5, metric: str = "euclidean", n_boot: int = 1000,
                   seed: int = 0) -> KNNResult:
    """Scene-family KNN accuracy of a `Bundle` (neighbours from other episodes)."""
    if bundle.scene is None:
        raise ValueError(f"{bundle.source or 'bundle'}: no 'scene' labels for scene accuracy")
    return knn_accuracy(bundle.embeddings, bundle.scene, bundle.episode, k=k, metric=metric,
                        n_boot=n_boot, seed=seed)
