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
"euclidean" (rows centred, score = -||x_i - x_j||^2, ranked exactly in float64; the float32
stage ranks by 2 x_i.x_j - ||x_j||^2, which orders a row's candidates identically) and "dot".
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
    x = np.asarray(x, dtype=np.float64)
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
    the euclidean float32 score 2 x.y - |y|^2 accumulates three such terms.
    """
    d = x.shape[1]
    u = 2.0 ** -24
    max_sq = float(np.max(np.einsum("ij,ij->i", x, x))) if len(x) else 0.0
    gamma = (d + 2) * u / (1 - (d + 2) * u)
    factor = 3.0 if metric == "euclidean" else 1.0
    return factor * gamma * max_sq * 1.01 + np.finfo(np.float32).tiny


def _num_threads(n: int) -> int:
    """Threads for the torch matmuls: one for small problems (thread start-up dominates)."""
    return 1 if n < 2048 else torch.get_num_threads()


def knn_graph(
    x: np.ndarray,
    k: int,
    metric: str = "cosine",
    exclude: np.ndarray | None = None,
    restrict: np.ndarray | None = None,
    block: int | None = None,
    prepared: bool = False,
) -> NeighborGraph:
    """Exact k-NN graph of the rows of x [N, d] (self excluded).

    exclude  [N] labels, optional: j is never a neighbour of i when exclude[i] == exclude[j]
             (e.g. episode ids: cross-episode neighbours only).
    restrict [N] labels, optional: j is a neighbour of i only when restrict[i] == restrict[j]
             (e.g. task groups).
    block    rows per block of the float32 candidate search (default: ~N/8, 512..4096); the result does
             not depend on it.
    prepared x is already prepared for `metric` (see `prepare`).
    """
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; expected one of {METRICS}")
    xp = np.asarray(x, dtype=np.float64) if prepared else prepare(x, metric)
    n, d = xp.shape
    if k < 1 or k > n - 1:
        raise ValueError(f"k={k} needs 1 <= k <= N-1 = {n - 1}")
    ex = None if exclude is None else np.asarray(exclude)
    rs = None if restrict is None else np.asarray(restrict)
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
        best_v, best_i = _candidate_search(xp, p, metric, ex, rs, block)
        indices, scores, ties = _exact_choice(xp, k, metric, ex, rs, best_v, best_i, delta, tol)
    finally:
        torch.set_num_threads(old_threads)
    return NeighborGraph(indices=indices, scores=scores, ties=ties)


def _check_enough_candidates(n: int, k: int, ex: np.ndarray | None, rs: np.ndarray | None) -> None:
    """Every row needs at least k admissible candidates."""
    if ex is None and rs is None:
        return
    if ex is not None and len(ex) != n or rs is not None and len(rs) != n:
        raise ValueError("exclude/restrict labels must have one entry per row")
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


def _float32_scores(a: torch.Tensor, b: torch.Tensor, b_sq: torch.Tensor | None) -> torch.Tensor:
    """Tile of float32 scores [len(a), len(b)]; euclidean ranks by 2 a.b - |b|^2 (same order)."""
    s = a @ b.T
    if b_sq is not None:
        s.mul_(2.0).sub_(b_sq[None, :])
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


GROUP = 32  # group size of the max-filter in _top_p


def _top_p(s: torch.Tensor, p: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-p values and column indices of each row of s [R, L] (a true top-p multiset, any order).

    torch.topk costs ~1-12 ns per element on this kind of CPU (worse for short rows), while a
    max over contiguous groups of 32 costs ~0.2 ns: the top p elements lie in the p groups with
    the largest maxima (also with ties), so only those p * 32 entries go through topk.
    """
    r, length = s.shape
    p = min(p, length)
    n_groups = length // GROUP
    if n_groups < 2 * p:
        return torch.topk(s, p, dim=1)
    full = n_groups * GROUP
    gmax = s[:, :full].reshape(r, n_groups, GROUP).amax(dim=2)
    top_groups = torch.topk(gmax, p, dim=1).indices  # [R, p]
    cols = (top_groups[:, :, None] * GROUP + torch.arange(GROUP)).reshape(r, p * GROUP)
    if full < length:  # the ragged tail is always a candidate
        cols = torch.cat([cols, torch.arange(full, length).expand(r, -1)], dim=1)
    v, pos = torch.topk(torch.gather(s, 1, cols), p, dim=1)
    return v, torch.gather(cols, 1, pos)


def _top_p_columns(s: torch.Tensor, p: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-p values and ROW indices of each column of s [R, L], as [L, p] tensors.

    Same group-max filter as `_top_p`, taken along dim 0 (a vectorised reduction over rows), so
    only a 1/32-size array and the surviving p * 32 entries per column are ever transposed.
    """
    r, length = s.shape
    p = min(p, r)
    n_groups = r // GROUP
    if n_groups < 2 * p:
        return _top_p(s.T.contiguous(), p)
    full = n_groups * GROUP
    gmax = s[:full].reshape(n_groups, GROUP, length).amax(dim=1)  # [G, L]
    top_groups = torch.topk(gmax.T.contiguous(), p, dim=1).indices  # [L, p]
    rows = (top_groups[:, :, None] * GROUP + torch.arange(GROUP)).reshape(length, p * GROUP)
    if full < r:
        rows = torch.cat([rows, torch.arange(full, r).expand(length, -1)], dim=1)
    vals = torch.gather(s, 0, rows.T.contiguous()).T  # [L, p * GROUP]
    v, pos = torch.topk(vals, p, dim=1)
    return v, torch.gather(rows, 1, pos)


def _default_block(n: int) -> int:
    """Tile side: ~N/8 (diagonal tiles, computed whole, then waste ~1/16 of the work), 512..4096."""
    return int(min(4096, max(512, 1 << int(np.log2(max(1, n // 8))))))


def _candidate_search(xp, p, metric, ex, rs, block):
    """Running top-p float32 candidates of every row (see module doc, step 1).

    The score matrix is symmetric, so it is computed in square tiles (I, J) with J >= I only:
    each off-diagonal tile serves the rows of block I (top-p along its rows) and the rows of
    block J (top-p along its columns). Partial lists are kept per block and merged lazily.
    """
    n = xp.shape[0]
    x32 = torch.from_numpy(xp.astype(np.float32))
    sq = (x32 * x32).sum(dim=1) if metric == "euclidean" else None
    starts = list(range(0, n, block))
    pending: dict[int, list] = {i0: [] for i0 in starts}  # block start -> [(values, indices)]
    max_chunks = 8

    def reduce(chunks):
        v = torch.cat([c[0] for c in chunks], dim=1)
        i = torch.cat([c[1] for c in chunks], dim=1)
        if v.shape[1] < p:  # pad so every row has p entries
            pad = p - v.shape[1]
            v = torch.cat([v, torch.full((v.shape[0], pad), float("-inf"))], dim=1)
            i = torch.cat([i, torch.zeros((i.shape[0], pad), dtype=torch.int64)], dim=1)
        top_v, pos = torch.topk(v, p, dim=1)
        return top_v, torch.gather(i, 1, pos)

    def add(j0, v, idx):
        chunks = pending[j0]
        chunks.append((v, idx))
        if len(chunks) >= max_chunks:
            pending[j0] = [reduce(chunks)]

    for a, i0 in enumerate(starts):
        xi = x32[i0:i0 + block]
        for j0 in starts[a:]:
            s = _float32_scores(xi, x32[j0:j0 + block], None if sq is None else sq[j0:j0 + block])
            _mask_tile(s, i0, j0, ex, rs)
            v, idx = _top_p(s, p)
            add(i0, v, idx + j0)
            if j0 != i0:
                if sq is not None:  # euclidean float32 score 2 a.b - |b|^2 is not symmetric
                    s.add_(sq[j0:j0 + block][None, :]).sub_(sq[i0:i0 + block][:, None])
                v, idx = _top_p_columns(s, p)
                add(j0, v, idx + i0)
    best_v = torch.empty((n, p))
    best_i = torch.empty((n, p), dtype=torch.int64)
    for i0 in starts:
        best_v[i0:i0 + block], best_i[i0:i0 + block] = reduce(pending.pop(i0))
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
