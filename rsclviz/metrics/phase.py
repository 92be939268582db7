"""Task-phase labels from DTW alignment (the RS-CL paper's Appendix B.3 protocol, made exact).

For each group (episodes performing the same task):
1. states are min-max normalised per dimension over the whole bundle (constant dims -> 0);
2. the reference is the group's medoid episode: the one with the smallest summed DTW distance
   (squared-Euclidean local cost, as tslearn's `cdist_dtw`) to the group's other episodes (ties:
   lower episode id);
3. every episode is aligned to the reference with DTW (as tslearn's `dtw_path`; computed by
   `rsclviz.metrics.dtw`, tested against tslearn, without its per-process JIT); timestep t
   gets progress(t) = mean of the reference indices aligned to it, divided by (T_ref - 1)
   (so progress is in [0, 1]; 0 when T_ref = 1);
4. phase(t) = min(floor(progress(t) * n_phases), n_phases - 1): the reference's time axis cut
   into n_phases equal bins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rsclviz.metrics.dtw import cdist_dtw, dtw_path


@dataclass(frozen=True)
class PhaseLabels:
    """labels [N] int64 in [0, n_phases); progress [N] float64 in [0, 1];
    reference: {group id: reference episode id}."""

    labels: np.ndarray
    progress: np.ndarray
    reference: dict
    n_phases: int


def minmax_normalise(x: np.ndarray) -> np.ndarray:
    """Per-dimension min-max scaling of x [N, s] to [0, 1]; constant dimensions become 0."""
    x = np.asarray(x, dtype=np.float64)
    lo, hi = x.min(axis=0), x.max(axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    return (x - lo) / span


def _episode_rows(episode: np.ndarray) -> dict:
    """{episode id: row indices in order of appearance}."""
    order = np.argsort(episode, kind="stable")
    ids, starts = np.unique(episode[order], return_index=True)
    bounds = np.append(starts, len(order))
    return {e: order[bounds[i]:bounds[i + 1]] for i, e in enumerate(ids)}


def medoid(series: list[np.ndarray]) -> int:
    """Index of the series with the smallest summed DTW distance to the others (first on ties)."""
    if len(series) == 1:
        return 0
    return int(np.argmin(cdist_dtw(series).sum(axis=1)))


def align_progress(series: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Progress [T] in [0, 1] of each timestep of `series` [T, s] along `reference` [T_ref, s]."""
    t_ref = len(reference)
    if t_ref == 1:
        return np.zeros(len(series))
    path, _ = dtw_path(series, reference)
    path = np.asarray(path)
    sums = np.bincount(path[:, 0], weights=path[:, 1], minlength=len(series))
    counts = np.bincount(path[:, 0], minlength=len(series))
    return sums / counts / (t_ref - 1)


def phase_labels(states: np.ndarray, episode: np.ndarray, group: np.ndarray | None = None,
                 n_phases: int = 32) -> PhaseLabels:
    """DTW task-phase labels for states [N, s] (see module doc).

    episode [N] ids; rows of one episode must be in time order. group [N] ids (default: all
    one group); every episode must lie in a single group.
    """
    states = np.asarray(states)
    episode = np.asarray(episode)
    n = len(states)
    if n_phases < 1:
        raise ValueError("n_phases must be >= 1")
    group = np.zeros(n, dtype=np.int64) if group is None else np.asarray(group)
    if len(episode) != n or len(group) != n:
        raise ValueError("states, episode and group must have the same length")
    x = minmax_normalise(states)
    rows = _episode_rows(episode)
    by_group: dict = {}
    for e, r in rows.items():
        g = np.unique(group[r])
        if len(g) != 1:
            raise ValueError(f"episode {e} spans several groups {g.tolist()}")
        by_group.setdefault(g[0].item(), []).append(e)

    progress = np.zeros(n)
    reference = {}
    for g, eps in sorted(by_group.items()):
        eps = sorted(eps)
        series = [x[rows[e]] for e in eps]
        ref = eps[medoid(series)]
        reference[g] = ref.item() if hasattr(ref, "item") else ref
        for e, s in zip(eps, series):
            progress[rows[e]] = align_progress(s, x[rows[ref]])
    labels = np.minimum(np.floor(progress * n_phases), n_phases - 1).astype(np.int64)
    return PhaseLabels(labels=labels, progress=progress, reference=reference, n_phases=n_phases)

