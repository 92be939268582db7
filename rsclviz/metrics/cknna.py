"""CKNNA (Huh et al., 2024, "The Platonic Representation Hypothesis"), mutual-kNN and unbiased
linear CKA, computed exactly but without any N x N matrix.

By default `cknna` is numerically the definition in Huh et al.'s public code, which the RS-CL
paper follows (Appendix B.3, k = 10):

- rows of a and b are L2-normalised; kernels K = A A^T, L = B B^T;
- for each row its k most similar other rows in K and in L (self excluded) give two directed 0/1
  masks (not symmetrised); mask = their elementwise product;
- HSIC is the unbiased estimator of Song et al. (2012) evaluated on (mask * K, mask * L) exactly as
  that code does: with A, B the masked kernels (zero diagonal),
  HSIC = [sum_ij A_ij B_ji + sum(A) sum(B) / ((m-1)(m-2)) - 2 sum(A @ B) / (m-2)] / (m (m-3));
  note that the "trace" term sum_ij A_ij B_ji only counts pairs that are neighbours in both
  directions (i in the list of j and j in the list of i) - kept as is;
- CKNNA = HSIC(K, L) / (sqrt(HSIC(K, K) HSIC(L, L)) + eps), eps = 1e-6, which makes
  CKNNA(X, X) slightly below 1 and the value symmetric in (a, b) only up to ~eps.

Every term is a sum over the O(N k) edges: sum(A @ B) = sum_l colsum(A)_l rowsum(B)_l, and the
trace term needs only a reverse-edge lookup. Neighbours come from `neighbors.knn_graph` (exact,
deterministic ties: lower index first after snapping).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rsclviz.metrics.neighbors import NeighborGraph, knn_graph, prepare

EPS = 1e-6


@dataclass(frozen=True)
class Edges:
    """Sparse masked kernel pair: edges (rows[e], cols[e]) with values a[e], b[e] (float64)."""

    rows: np.ndarray
    cols: np.ndarray
    a: np.ndarray
    b: np.ndarray
    n: int


@dataclass(frozen=True)
class CKNNAResult:
    """value: CKNNA; k; ties_a / ties_b: rows with a tie at the k-th place in each graph;
    hsic_ab, hsic_aa, hsic_bb: the three HSIC terms; cross_episode: whether same-episode (same
    `exclude` id) neighbours were excluded."""

    value: float
    k: int
    ties_a: int
    ties_b: int
    hsic_ab: float
    hsic_aa: float
    hsic_bb: float
    cross_episode: bool = False

    def __float__(self) -> float:
        return float(self.value)


@dataclass(frozen=True)
class NullResult:
    """Permutation null of CKNNA: observed value, null mean/std, one-sided p-value
    (1 + #{null >= observed}) / (1 + n_perm), and how pairs were permuted."""

    value: float
    null_mean: float
    null_std: float
    p_value: float
    n_perm: int
    mode: str
    null: np.ndarray = field(repr=False)


def hsic_unbiased_edges(e: Edges) -> float:
    """Unbiased HSIC of two sparse masked kernels, as Huh et al.'s `hsic_unbiased` evaluates it.

    e.rows/e.cols [E] int64 must list distinct off-diagonal positions; a/b [E] the values of the
    two masked kernels there (both kernels are zero off the edge set).
    """
    m = e.n
    if m < 4:
        raise ValueError("HSIC needs N >= 4")
    n = m
    keys = e.rows * n + e.cols
    order = np.argsort(keys, kind="stable")
    skeys = keys[order]
    rev = e.cols * n + e.rows
    pos = np.searchsorted(skeys, rev)
    pos_c = np.minimum(pos, len(skeys) - 1)
    present = (pos < len(skeys)) & (skeys[pos_c] == rev)
    # sum_ij A_ij B_ji: the value of b on the reverse edge (j, i)
    trace = float(np.sum(e.a[present] * e.b[order[pos_c[present]]]))
    sum_a = float(np.sum(e.a))
    sum_b = float(np.sum(e.b))
    colsum_a = np.bincount(e.cols, weights=e.a, minlength=n)
    rowsum_b = np.bincount(e.rows, weights=e.b, minlength=n)
    sum_ab = float(np.dot(colsum_a, rowsum_b))
    value = trace + sum_a * sum_b / ((m - 1) * (m - 2)) - 2.0 * sum_ab / (m - 2)
    return value / (m * (m - 3))


def _edges_self(g: NeighborGraph) -> Edges:
    rows = np.repeat(np.arange(g.n, dtype=np.int64), g.k)
    vals = g.scores.reshape(-1)
    return Edges(rows=rows, cols=g.indices.reshape(-1).astype(np.int64), a=vals, b=vals, n=g.n)


def _edges_cross(ga: NeighborGraph, gb: NeighborGraph, b_prepared: np.ndarray | None = None,
                 perm: np.ndarray | None = None) -> Edges:
    """Edges of mask_A * mask_B with the kernel values of A and B.

    With `perm` (a permutation of the rows of b), b is taken as b[perm]: its graph is gb relabelled
    (row i of b[perm] is row perm[i] of b), so no new products are needed.
    """
    n = ga.n
    rows_a = np.repeat(np.arange(n, dtype=np.int64), ga.k)
    cols_a = ga.indices.reshape(-1).astype(np.int64)
    if perm is None:
        rows_b = np.repeat(np.arange(n, dtype=np.int64), gb.k)
        cols_b = gb.indices.reshape(-1).astype(np.int64)
        vals_b = gb.scores.reshape(-1)
    else:
        inv = np.empty_like(perm)
        inv[perm] = np.arange(n)
        # neighbours of new row i = inv[neighbours of old row perm[i]]
        rows_b = np.repeat(np.arange(n, dtype=np.int64), gb.k)
        cols_b = inv[gb.indices[perm]].reshape(-1).astype(np.int64)
        vals_b = gb.scores[perm].reshape(-1)
    keys_a = rows_a * n + cols_a
    keys_b = rows_b * n + cols_b
    common, ia, ib = np.intersect1d(keys_a, keys_b, assume_unique=True, return_indices=True)
    return Edges(rows=common // n, cols=common % n, a=ga.scores.reshape(-1)[ia], b=vals_b[ib], n=n)


def _check_pair(a: np.ndarray, b: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a)
    b = np.asarray(b)
    if a.ndim != 2 or b.ndim != 2:
        raise ValueError(f"a and b must be 2-D [N, d], got shapes {a.shape} and {b.shape}")
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"a and b must have the same number of rows, got {a.shape[0]} and {b.shape[0]}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("a and b must be finite (found NaN or inf)")
    if k < 2:
        raise ValueError("CKNNA requires k >= 2")
    if a.shape[0] <= k + 3:
        raise ValueError(f"CKNNA needs N > k + 3 (N={a.shape[0]}, k={k})")
    return a, b


def _ratio(hab: float, haa: float, hbb: float, eps: float) -> float:
    prod = haa * hbb
    if prod < 0:  # the reference would take sqrt of a negative number
        return float("nan")
    return hab / (np.sqrt(prod) + eps)


def cknna(a: np.ndarray, b: np.ndarray, k: int = 10, eps: float = EPS,
          exclude: np.ndarray | None = None, block: int | None = None) -> CKNNAResult:
    """CKNNA between representations a [N, d_a] and b [N, d_b] (rows are paired samples).

    exclude [N], optional group ids (e.g. episode): same-group rows are never neighbours, so the
    score is not carried by temporal neighbours within one trajectory. Returns a `CKNNAResult`
    (`float(result)` is the value).
    """
    a, b = _check_pair(a, b, k)
    ga = knn_graph(a, k, "cosine", exclude=exclude, block=block)
    gb = knn_graph(b, k, "cosine", exclude=exclude, block=block)
    return cknna_from_graphs(ga, gb, eps=eps, cross_episode=exclude is not None)


def cknna_from_graphs(ga: NeighborGraph, gb: NeighborGraph, eps: float = EPS,
                      cross_episode: bool = False) -> CKNNAResult:
    """CKNNA from two precomputed cosine k-NN graphs (same N and k)."""
    if ga.n != gb.n or ga.k != gb.k:
        raise ValueError("graphs must have the same N and k")
    hab = hsic_unbiased_edges(_edges_cross(ga, gb))
    haa = hsic_unbiased_edges(_edges_self(ga))
    hbb = hsic_unbiased_edges(_edges_self(gb))
    return CKNNAResult(value=_ratio(hab, haa, hbb, eps), k=ga.k, ties_a=ga.ties, ties_b=gb.ties,
                       hsic_ab=hab, hsic_aa=haa, hsic_bb=hbb, cross_episode=cross_episode)


def _episode_permutation(episode: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Row permutation that maps whole episodes onto other episodes of the same length.

    Samples keep their position inside the episode (frame order is preserved), so temporal
    autocorrelation survives and only the pairing between trajectories is broken.
    """
    n = len(episode)
    ids, first, counts = np.unique(episode, return_index=True, return_counts=True)
    rows_of = {e: np.flatnonzero(episode == e) for e in ids}
    perm = np.arange(n)
    for length in np.unique(counts):
        same = ids[counts == length]
        if len(same) < 2:
            continue
        shuffled = same[rng.permutation(len(same))]
        for src, dst in zip(same, shuffled):
            perm[rows_of[src]] = rows_of[dst]
    return perm


def _check_null_mode(mode: str, episode: np.ndarray | None) -> None:
    if mode not in ("episode", "sample"):
        raise ValueError("mode must be 'episode' or 'sample'")
    if mode == "episode":
        if episode is None:
            raise ValueError("episode ids are needed for mode='episode'")
        _, counts = np.unique(episode, return_counts=True)
        _, reps = np.unique(counts, return_counts=True)
        if not np.any(reps >= 2):
            raise ValueError("no two episodes have the same length; use mode='sample'")


def null_from_graphs(ga: NeighborGraph, gb: NeighborGraph, episode: np.ndarray | None = None,
                     n_perm: int = 200, mode: str = "episode", seed: int = 0,
                     eps: float = EPS) -> NullResult:
    """Permutation null of CKNNA from two precomputed graphs (see `cknna_null`)."""
    ep = None if episode is None else np.asarray(episode)
    _check_null_mode(mode, ep)
    observed = cknna_from_graphs(ga, gb, eps=eps)
    haa, hbb = observed.hsic_aa, observed.hsic_bb
    rng = np.random.default_rng(seed)
    null = np.empty(n_perm)
    for t in range(n_perm):
        perm = _episode_permutation(ep, rng) if mode == "episode" else rng.permutation(ga.n)
        null[t] = _ratio(hsic_unbiased_edges(_edges_cross(ga, gb, perm=perm)), haa, hbb, eps)
    p = (1 + int(np.sum(null >= observed.value))) / (1 + n_perm)
    return NullResult(value=observed.value, null_mean=float(np.mean(null)),
                      null_std=float(np.std(null)), p_value=p, n_perm=n_perm, mode=mode, null=null)


def cknna_null(a: np.ndarray, b: np.ndarray, k: int = 10, episode: np.ndarray | None = None,
               n_perm: int = 200, mode: str = "episode", cross_episode: bool = False,
               seed: int = 0, eps: float = EPS, block: int | None = None) -> NullResult:
    """Permutation null for CKNNA(a, b): shuffle the pairing between a and b.

    mode "episode" (default): whole episodes of b are mapped onto other episodes of equal length
    (frame order kept), the honest null for trajectory data; "sample": rows of b are shuffled
    freely. The neighbour graphs are computed once and only relabelled, and HSIC(K, K), HSIC(L, L)
    are permutation invariant, so each permutation costs O(N k). With `cross_episode`, same-episode
    neighbours are excluded (`exclude=episode`; needs mode "episode", which keeps the episode
    partition intact).
    """
    a, b = _check_pair(a, b, k)
    ep = None if episode is None else np.asarray(episode)
    _check_null_mode(mode, ep)
    if cross_episode and mode != "episode":
        raise ValueError("cross_episode=True needs mode='episode' (a free shuffle mixes episodes)")
    excl = ep if cross_episode else None
    ga = knn_graph(a, k, "cosine", exclude=excl, block=block)
    gb = knn_graph(b, k, "cosine", exclude=excl, block=block)
    return null_from_graphs(ga, gb, ep, n_perm=n_perm, mode=mode, seed=seed, eps=eps)


def mutual_knn(a: np.ndarray, b: np.ndarray, k: int = 10, exclude: np.ndarray | None = None,
               block: int | None = None) -> float:
    """Mean over rows of |kNN_a(i) & kNN_b(i)| / k (Huh et al.'s mutual_knn; cosine neighbours)."""
    a, b = _check_pair(a, b, k)
    ga = knn_graph(a, k, "cosine", exclude=exclude, block=block)
    gb = knn_graph(b, k, "cosine", exclude=exclude, block=block)
    return mutual_knn_from_graphs(ga, gb)


def mutual_knn_from_graphs(ga: NeighborGraph, gb: NeighborGraph) -> float:
    """Mutual-kNN from two precomputed graphs (same N and k)."""
    return float(len(_edges_cross(ga, gb).rows) / (ga.n * ga.k))


def cka(a: np.ndarray, b: np.ndarray, eps: float = EPS) -> float:
    """Unbiased linear CKA of a [N, d_a] and b [N, d_b] with the same conventions as CKNNA
    (rows L2-normalised, Song et al.'s unbiased HSIC, + eps), in O(N d_a d_b) without N x N:
    for linear kernels every HSIC term is a function of A^T B, column sums and row norms."""
    a, b = _check_pair(a, b, 2)
    x = prepare(a, "cosine")
    y = prepare(b, "cosine")

    def hsic(p: np.ndarray, q: np.ndarray) -> float:
        m = p.shape[0]
        p_sq = np.einsum("ij,ij->i", p, p)  # diagonal of K
        q_sq = np.einsum("ij,ij->i", q, q)
        # sum_ij~ K_ij L_ij = ||P^T Q||_F^2 - sum_i K_ii L_ii
        trace = float(np.sum((p.T @ q) ** 2) - np.dot(p_sq, q_sq))
        sp, sq = p.sum(axis=0), q.sum(axis=0)
        sum_k = float(sp @ sp - p_sq.sum())
        sum_l = float(sq @ sq - q_sq.sum())
        row_k = p @ sp - p_sq  # row sums of K with zero diagonal
        row_l = q @ sq - q_sq
        sum_kl = float(row_k @ row_l)
        value = trace + sum_k * sum_l / ((m - 1) * (m - 2)) - 2.0 * sum_kl / (m - 2)
        return value / (m * (m - 3))

    return _ratio(hsic(x, y), hsic(x, x), hsic(y, y), eps)
