"""Exact k-nearest-neighbour graphs in O(N k) memory, with a deterministic tie rule.

Every neighbourhood measure in rsclviz (CKNNA, mutual-kNN, KNN accuracy) stands on this one
search. Why hand-written: scikit-learn's brute-force search builds dense [chunk, N] distance
blocks in float64 and breaks ties arbitrarily; its trees do not take per-row exclusions
(same-episode candidates) or inner-product scores. What we need is (1) the exact float64
ranking that a dense reference would produce, (2) a fixed tie rule, since idle robots produce many
identical proprioceptive states, and (3) no N x N matrix, for N in the 10^5 range.

How it works, for rows X [N, d]:
1. Candidates. Scores are computed in float32 with torch matmuls over square tiles (I, J),
   J >= I only: the score matrix is symmetric, so one tile product serves the rows of block I
   (along its rows) and of block J (along its columns). Each row keeps a running top-P (P = k + m)
   by float32 score. A float32 score differs from the float64 one by at most `delta` (a rigorous
   rounding bound, see `_float32_error_bound`), so every column whose exact score can reach the
   top k has a float32 score >= (k-th float32 score - 2 delta). If the P-th kept score is below
   that threshold, the kept list holds all such columns; rows where it is not (large tie classes)
   are recomputed against all columns.
2. Exact choice. The candidates' scores are recomputed in float64 by a per-pair dot product whose
   result depends only on the two rows (not on tiling, so every block size gives the same
   numbers, and score(i, j) == score(j, i) bit for bit). Scores are snapped to a grid of
   `tol = 1e-10 * max_norm**2`; equal snapped scores are ordered by the lower column index. The
   first k are the neighbours; a row "has a tie at the k-th place" when the (k+1)-th candidate
   has the same snapped score as the k-th.

Metrics: "cosine" (rows L2-normalised, score = inner product: the CKNNA convention),
"euclidean" (rows centred, score = -||x_i - x_j||^2; the float32 stage computes it as
2 x_i.x_j - ||x_i||^2 - ||x_j||^2) and "dot".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

METRICS = ("cosine", "euclidean", "dot")
TIE_TOL = 1e-10  # relative to the largest squared row norm


@dataclass(frozen=True)
class NeighborGraph:
    """Directed k-NN graph.

    indices [N, k] int64: neighbours of each row, best first (self never included).
    scores  [N, k] float64: exact similarity of each neighbour (cosine / dot: inner product of the
        prepared rows; euclidean: minus the squared distance).
    ties    int: number of rows with a tie at the k-th place (after snapping).
    """

    indices: np.ndarray
    scores: np.ndarray
    ties: int

    @property
    def k(self) -> int:
        return int(self.indices.shape[1])

    @property
    def n(self) -> int:
        return int(self.indices.shape[0])


def prepare(x: np.ndarray, metric: str) -> np.ndarray:
    """Return float64 rows [N, d] ready for scoring under `metric` (normalised or centred).

    Zero rows stay zero under "cosine" (as torch.nn.functional.normalize does).
    """
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; expected one of {METRICS}")
    # row-major whatever the input's layout: every later step (tile products, row gathers of
    # `pair_scores`) reads whole rows; a column-major [N, 256] input cost ~20% more time
    x = np.ascontiguousarray(x, dtype=np.float64)
    if metric == "cosine":
        norms = np.sqrt(np.einsum("ij,ij->i", x, x))
        return x / np.maximum(norms, 1e-12)[:, None]
    if metric == "euclidean":
        return x - x.mean(axis=0, keepdims=True)
    return x.copy()


def pair_scores(x: np.ndarray, rows: np.ndarray, cols: np.ndarray, metric: str) -> np.ndarray:
    """Exact float64 scores of the pairs (rows[p], cols[p]) [P] for prepared rows x [N, d].

    The value depends only on the two rows involved (elementwise products summed along a
    contiguous axis), so it is the same whatever batch the pair is evaluated in, and symmetric.
    """
    out = np.empty(len(rows), dtype=np.float64)
    step = max(1, 4_000_000 // max(1, x.shape[1]))  # bound the temporary [step, d]
    for s in range(0, len(rows), step):
        a = x[rows[s:s + step]]
        b = x[cols[s:s + step]]
        if metric == "euclidean":
            diff = a - b
            out[s:s + step] = -np.einsum("ij,ij->i", diff, diff)
        else:
            out[s:s + step] = np.einsum("ij,ij->i", a, b)
    return out


def _float32_error_bound(x: np.ndarray, metric: str) -> float:
    """Upper bound on |float32 score - float64 score| for any pair (a rigorous a-priori bound).

    Rounding the inputs to float32 and a length-d dot product in float32 each cost at most
    gamma = (d + 2) u |x||y| with u = 2**-24 (Higham, Accuracy and Stability, Sec. 3.1);
    the euclidean float32 score 2 x.y - |x|^2 - |y|^2 accumulates three such terms plus two
    subtractions.
    """
    d = x.shape[1]
    u = 2.0 ** -24
    max_sq = float(np.max(np.einsum("ij,ij->i", x, x))) if len(x) else 0.0
    gamma = (d + 2) * u / (1 - (d + 2) * u)
    factor = 4.0 if metric == "euclidean" else 1.0
    return factor * gamma * max_sq * 1.01 + np.finfo(np.float32).tiny


def _num_threads(n: int) -> int:
    """Threads for the torch matmuls: one for small problems (thread start-up dominates)."""
    return 1 if n < 2048 else torch.get_num_threads()


def knn_graph(
    x: np.ndarray,
    k: int,
    metric: str = "cosine",
    exclude: np.ndarray | None = None,
    group: np.ndarray | None = None,
    block: int | None = None,
    prepared: bool = False,
) -> NeighborGraph:
    """Exact k-NN graph of the rows of x [N, d] (self excluded).

    exclude  [N] ids, optional: j is never a neighbour of i when exclude[i] == exclude[j]
             (e.g. episode ids: cross-episode neighbours only).
    group    [N] ids, optional: j is a neighbour of i only when group[i] == group[j]
             (e.g. task groups).
    block    rows per block of the float32 candidate search (default: 512, or 1024 from N = 8192); the result does
             not depend on it.
    prepared x is already prepared for `metric` (see `prepare`).
    """
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; expected one of {METRICS}")
    xp = np.ascontiguousarray(x, dtype=np.float64) if prepared else prepare(x, metric)
    n, d = xp.shape
    if k < 1 or k > n - 1:
        raise ValueError(f"k={k} needs 1 <= k <= N-1 = {n - 1}")
    ex = None if exclude is None else np.asarray(exclude)
    rs = None if group is None else np.asarray(group)
    _check_enough_candidates(n, k, ex, rs)

    block = int(block or _default_block(n))
    if block < 1:
        raise ValueError("block must be >= 1")
    p = min(n - 1, k + max(k, 16))
    delta = _float32_error_bound(xp, metric)
    max_sq = float(np.max(np.einsum("ij,ij->i", xp, xp)))
    tol = TIE_TOL * max(max_sq, np.finfo(np.float64).tiny)

    old_threads = torch.get_num_threads()
    torch.set_num_threads(_num_threads(n))
    try:
        best_v, best_i = _candidate_search(xp, p, metric, ex, rs, block, delta)
        indices, scores, ties = _exact_choice(xp, k, metric, ex, rs, best_v, best_i, delta, tol)
    finally:
        torch.set_num_threads(old_threads)
    return NeighborGraph(indices=indices, scores=scores, ties=ties)


def _check_enough_candidates(n: int, k: int, ex: np.ndarray | None, rs: np.ndarray | None) -> None:
    """Every row needs at least k admissible candidates."""
    if ex is None and rs is None:
        return
    if ex is not None and len(ex) != n or rs is not None and len(rs) != n:
        raise ValueError("exclude/group ids must have one entry per row")
    if rs is None:
        _, ex_counts = np.unique(ex, return_counts=True)
        worst = n - int(ex_counts.max())
    else:
        worst = n
        pairs = np.stack([rs, ex], axis=1) if ex is not None else None
        for g in np.unique(rs):
            in_g = rs == g
            size = int(in_g.sum())
            if ex is not None:
                _, c = np.unique(pairs[in_g, 1], return_counts=True)
                size -= int(c.max())
            else:
                size -= 1
            worst = min(worst, size)
    if worst < k:
        raise ValueError(f"only {worst} admissible neighbours for some rows (need k={k}); "
                         "use a smaller k or more episodes")


def _float32_scores(a: torch.Tensor, b: torch.Tensor, sq: tuple | None) -> torch.Tensor:
    """Tile of float32 scores [len(a), len(b)]: a.b, or for euclidean (sq = (|a|^2, |b|^2))
    2 a.b - |a|^2 - |b|^2 = -|a - b|^2, symmetric like the exact score."""
    s = a @ b.T
    if sq is not None:
        s.mul_(2.0).sub_(sq[0][:, None]).sub_(sq[1][None, :])
    return s


def _mask_tile(s: torch.Tensor, i0: int, j0: int, ex, rs) -> None:
    """Set inadmissible entries of a score tile (rows i0.., columns j0..) to -inf in place:
    self, same `ex` label, other `rs` label."""
    bi, bj = s.shape
    if j0 <= i0 < j0 + bj:
        s[:, i0 - j0:i0 - j0 + bi].fill_diagonal_(float("-inf"))
    for labels, same_is_bad in ((ex, True), (rs, False)):
        if labels is None:
            continue
        li, lj = labels[i0:i0 + bi], labels[j0:j0 + bj]
        if same_is_bad and np.intersect1d(li, lj).size == 0:
            continue  # fast path: the blocks share no episode
        eq = torch.from_numpy(li[:, None] == lj[None, :])
        s.masked_fill_(eq if same_is_bad else ~eq, float("-inf"))


def _default_block(n: int) -> int:
    """Tile side: 512 below N = 8192, else 1024. Every tile is read three to four times after its
    product (mask, two compares, two scans), so it must stay in cache: at N = 100000, d = 256 vs
    10 on 2 cores (2 MB L2 each), tiles of 4096 (64 MB) took 1.39x the similarity products of
    both kernels, 2048 1.08x, 1024 0.92x (more hits per merge call), 512 1.23x (per-tile overhead)."""
    return 512 if n < 8192 else 1024


FLOOR = float(np.finfo(np.float32).min)  # finite: masked (-inf) entries never pass a threshold


def _sample_thresholds(x32, sq, p, ex, rs, block, delta):
    """A lower bound [N] of each row's final p-th best float32 score: its p-th best over a fixed
    sample of columns (admissible ones only; FLOOR when the sample has fewer than p), minus
    2 delta, because the sweep computes the same pairs in other tile shapes and so rounds them
    differently (each within delta of the exact score)."""
    n = x32.shape[0]
    n_sample = int(np.clip(n // 16, 4 * p, 2048))  # ~1/16 of the sweep's work at most
    cols = np.unique(np.linspace(0, n - 1, min(n, n_sample)).astype(np.int64))
    xs = x32[cols]
    thr = torch.full((n,), FLOOR)
    for i0 in range(0, n, block):
        i1 = min(n, i0 + block)
        s = _float32_scores(x32[i0:i1], xs, None if sq is None else (sq[i0:i1], sq[cols]))
        bad = torch.from_numpy(np.arange(i0, i1)[:, None] == cols[None, :])
        if ex is not None:
            bad |= torch.from_numpy(ex[i0:i1, None] == ex[cols][None, :])
        if rs is not None:
            bad |= torch.from_numpy(rs[i0:i1, None] != rs[cols][None, :])
        s.masked_fill_(bad, float("-inf"))
        if s.shape[1] >= p:
            thr[i0:i1] = (torch.topk(s, p, dim=1).values[:, -1] - 2.0 * delta).clamp_min(FLOOR)
    return thr


def _candidate_search(xp, p, metric, ex, rs, block, delta):
    """Running top-p float32 candidates of every row (see module doc, step 1).

    The score matrix is symmetric, so it is computed in square tiles (I, J) with J >= I only;
    each off-diagonal tile serves the rows of block I and, through its columns, those of block J.
    torch.topk over whole tiles costs ~1-12 ns per element on this kind of CPU, so instead every
    row keeps a threshold (a lower bound of its final p-th best score: first from a column
    sample, then its running p-th best among the sweep's own values) and a tile contributes only
    the entries at or above it (a compare and a nonzero per element); those few hits are merged
    into the rows' top-p lists right away, which raises the thresholds for the next tile.
    """
    n = xp.shape[0]
    x32 = torch.from_numpy(xp.astype(np.float32))
    sq = (x32 * x32).sum(dim=1) if metric == "euclidean" else None
    starts = list(range(0, n, block))
    thr = _sample_thresholds(x32, sq, p, ex, rs, block, delta)
    best_v = torch.full((n, p), float("-inf"))
    best_i = torch.zeros((n, p), dtype=torch.int64)

    def merge(b0: int, rows: torch.Tensor, cols: torch.Tensor, vals: torch.Tensor) -> None:
        """Merge hits (rows local to block b0, sorted ascending) into their rows' top-p lists."""
        if len(rows) == 0:
            return
        uniq, counts = torch.unique_consecutive(rows, return_counts=True)
        starts_ = torch.cumsum(counts, 0) - counts
        slot = torch.repeat_interleave(torch.arange(len(uniq)), counts)
        pos = torch.arange(len(rows)) - starts_[slot]
        m = int(counts.max())
        g = uniq + b0  # global rows
        dv = torch.full((len(uniq), m), float("-inf"))
        di = torch.zeros((len(uniq), m), dtype=torch.int64)
        dv[slot, pos] = vals
        di[slot, pos] = cols
        v, pos2 = torch.topk(torch.cat([best_v[g], dv], dim=1), p, dim=1)
        best_v[g] = v
        best_i[g] = torch.gather(torch.cat([best_i[g], di], dim=1), 1, pos2)
        thr[g] = torch.maximum(thr[g], v[:, -1].clamp_min(FLOOR))

    for a, i0 in enumerate(starts):
        i1 = min(n, i0 + block)
        for j0 in starts[a:]:
            j1 = min(n, j0 + block)
            s = _float32_scores(x32[i0:i1], x32[j0:j1], None if sq is None else (sq[i0:i1], sq[j0:j1]))
            _mask_tile(s, i0, j0, ex, rs)
            flat_s = s.view(-1)
            width = s.shape[1]
            # numpy's flatnonzero scans a bool tile ~4x faster than torch.nonzero here
            flat = torch.from_numpy(np.flatnonzero((s >= thr[i0:i1][:, None]).numpy()))
            merge(i0, flat // width, flat % width + j0, flat_s[flat])  # sorted by row
            if j0 != i0:  # the same tile seen from the rows of block J (its columns)
                flat = np.flatnonzero((s >= thr[j0:j1][None, :]).numpy())
                flat = torch.from_numpy(flat[np.argsort(flat % width, kind="stable")])
                merge(j0, flat % width, flat // width + i0, flat_s[flat])  # sorted by column
    return best_v.numpy().astype(np.float64), best_i.numpy()


def _admissible_row(i: int, n: int, ex, rs) -> np.ndarray:
    ok = np.ones(n, dtype=bool)
    ok[i] = False
    if ex is not None:
        ok &= ex != ex[i]
    if rs is not None:
        ok &= rs == rs[i]
    return ok


def _exact_choice(xp, k, metric, ex, rs, best_v, best_i, delta, tol):
    """From float32 candidates to the exact, tie-ruled k neighbours (see module doc)."""
    n = xp.shape[0]
    p = best_v.shape[1]
    kth = best_v[:, k - 1]
    thresh = kth - 2.0 * delta
    complete = best_v[:, p - 1] < thresh
    if p >= n - 1:
        complete[:] = True  # the list already holds every other row
    keep = (best_v >= thresh[:, None]) & np.isfinite(best_v)

    rows_list = [np.repeat(np.arange(n), keep.sum(axis=1))]
    cols_list = [best_i[keep]]
    # incomplete rows: take every admissible column above the threshold
    incomplete = np.flatnonzero(~complete)
    if incomplete.size:
        rows_list[0] = np.repeat(np.arange(n), np.where(complete, keep.sum(axis=1), 0))
        cols_list[0] = best_i[keep & complete[:, None]]
        x32 = xp.astype(np.float32)
        sq = (x32 * x32).sum(axis=1) if metric == "euclidean" else None
        for i in incomplete:
            s = x32 @ x32[i]
            if sq is not None:
                s = 2.0 * s - sq
            s = s.astype(np.float64)
            cand = np.flatnonzero(_admissible_row(i, n, ex, rs) & (s >= thresh[i]))
            rows_list.append(np.full(cand.size, i, dtype=np.int64))
            cols_list.append(cand)
    rows = np.concatenate(rows_list).astype(np.int64)
    cols = np.concatenate(cols_list).astype(np.int64)

    exact = pair_scores(xp, rows, cols, metric)
    snapped = np.floor(exact / tol + 0.5)
    # order: row ascending, snapped score descending, column index ascending
    order = np.lexsort((cols, -snapped, rows))
    rows, cols, exact, snapped = rows[order], cols[order], exact[order], snapped[order]
    starts = np.searchsorted(rows, np.arange(n))
    counts = np.diff(np.append(starts, len(rows)))
    if np.any(counts < k):
        raise RuntimeError("internal error: fewer than k candidates for a row")
    take = starts[:, None] + np.arange(k)[None, :]
    indices = cols[take]
    scores = exact[take]
    has_next = counts > k
    nxt = np.where(has_next, starts + k, starts + k - 1)
    ties = int(np.sum(has_next & (snapped[np.minimum(nxt, len(rows) - 1)] == snapped[starts + k - 1])))
    return indices, scores, ties
