"""Dynamic time warping (squared-Euclidean local cost, no window), numerically tslearn's `dtw` /
`dtw_path`.

Why hand-written: tslearn's DTW is numba-jitted without a compilation cache, so every new
process pays ~6-11 s of JIT before the first alignment -- most of the wall time of a
`rsclviz analyze` run. The phase labels need only plain DTW, which vectorises well over many
pairs at once in numpy (anti-diagonal wavefront), so this module does that and the tests check
it against tslearn (same distances, same paths, same tie-breaking).
"""

from __future__ import annotations

import numpy as np


def _local_costs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances [..., n, m] between a [..., n, s] and b [..., m, s].

    Summed one dimension at a time, in order, as tslearn's loop does (same rounding), and without
    the [..., n, m, s] temporary of a broadcast."""
    out = np.zeros(a.shape[:-1] + (b.shape[-2],))
    for k in range(a.shape[-1]):
        out += (a[..., :, None, k] - b[..., None, :, k]) ** 2
    return out


def accumulated_cost(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Accumulated cost matrix R [n, m] of one pair (R[-1, -1] is the squared DTW distance).

    R[i, j] = c[i, j] + min(R[i-1, j], R[i, j-1], R[i-1, j-1]), R[0, 0] = c[0, 0].
    """
    return _wavefront(_local_costs(np.asarray(a, float)[None], np.asarray(b, float)[None]))[0]


def _wavefront(c: np.ndarray) -> np.ndarray:
    """Accumulated costs [P, n, m] for a batch of local-cost matrices c [P, n, m], computed one
    anti-diagonal at a time (every cell of a diagonal depends only on the two previous ones)."""
    p, n, m = c.shape
    r = np.full((p, n + 1, m + 1), np.inf)
    r[:, 0, 0] = 0.0
    for k in range(n + m - 1):
        i = np.arange(max(0, k - m + 1), min(n, k + 1))
        j = k - i
        best = np.minimum(np.minimum(r[:, i, j + 1], r[:, i + 1, j]), r[:, i, j])
        r[:, i + 1, j + 1] = c[:, i, j] + best
    return r[:, 1:, 1:]


def dtw_path(a: np.ndarray, b: np.ndarray) -> tuple[list[tuple[int, int]], float]:
    """Optimal alignment path [(i, j), ...] from (0, 0) to (n-1, m-1) and the DTW distance
    sqrt(R[-1, -1]); ties while backtracking prefer the diagonal, then (i-1, j), then (i, j-1)."""
    r = accumulated_cost(a, b)
    i, j = r.shape[0] - 1, r.shape[1] - 1
    path = [(i, j)]
    while (i, j) != (0, 0):
        if i == 0:
            j -= 1
        elif j == 0:
            i -= 1
        else:
            step = int(np.argmin([r[i - 1, j - 1], r[i - 1, j], r[i, j - 1]]))
            i, j = (i - 1, j - 1) if step == 0 else (i - 1, j) if step == 1 else (i, j - 1)
        path.append((i, j))
    return path[::-1], float(np.sqrt(r[-1, -1]))


def cdist_dtw(series: list[np.ndarray], chunk: int = 256) -> np.ndarray:
    """Symmetric matrix [E, E] of DTW distances between variable-length series [T_e, s].

    Pairs are padded to the longest series and processed in batches; a pair's distance is read
    at its own end cell, which padding after it cannot influence (the recursion only looks back).
    """
    e = len(series)
    out = np.zeros((e, e))
    if e < 2:
        return out
    lens = np.array([len(s) for s in series])
    t_max = int(lens.max())
    dim = series[0].shape[1]
    padded = np.zeros((e, t_max, dim))
    for k, s in enumerate(series):
        padded[k, :len(s)] = s
    ii, jj = np.triu_indices(e, k=1)
    # bound the batch's [P, T, T] temporaries to ~64 MB
    step = max(1, min(chunk, int(8e6 // max(1, t_max * t_max))))
    for s0 in range(0, len(ii), step):
        a, b = ii[s0:s0 + step], jj[s0:s0 + step]
        r = _wavefront(_local_costs(padded[a], padded[b]))
        d = np.sqrt(r[np.arange(len(a)), lens[a] - 1, lens[b] - 1])
        out[a, b] = d
        out[b, a] = d
    return out
