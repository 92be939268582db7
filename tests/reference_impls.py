"""Independent dense float64 implementations written from the definitions, for the tests only.

They build full N x N matrices on purpose (the thing rsclviz never does) and follow Huh et al.'s
public `cknna`/`hsic_unbiased` line by line, with one addition: an explicit tie rule (snapped
similarity descending, then lower index) so tie handling can be checked too.
"""

import numpy as np


def normalise(x):
    x = np.asarray(x, dtype=np.float64)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def topk_mask(sim, k, exclude=None, tol=None):
    """Directed 0/1 mask of each row's k largest off-diagonal entries (ties: lower index)."""
    n = len(sim)
    s = sim.copy()
    np.fill_diagonal(s, -np.inf)
    if exclude is not None:
        s[exclude[:, None] == exclude[None, :]] = -np.inf
    if tol is not None:
        s = np.where(np.isfinite(s), np.floor(s / tol + 0.5), s)
    idx = np.argsort(-s, axis=1, kind="stable")[:, :k]  # stable: equal values keep index order
    m = np.zeros((n, n))
    np.put_along_axis(m, idx, 1.0, axis=1)
    return m


def hsic_unbiased(K, L):
    m = K.shape[0]
    Kt, Lt = K.copy(), L.copy()
    np.fill_diagonal(Kt, 0)
    np.fill_diagonal(Lt, 0)
    value = (np.sum(Kt * Lt.T) + Kt.sum() * Lt.sum() / ((m - 1) * (m - 2))
             - 2 * np.sum(Kt @ Lt) / (m - 2))
    return value / (m * (m - 3))


def cknna_dense(a, b, k, eps=1e-6, exclude=None, tol=None):
    a, b = normalise(a), normalise(b)
    K, L = a @ a.T, b @ b.T

    def sim(K1, L1):
        m = topk_mask(K1, k, exclude, tol) * topk_mask(L1, k, exclude, tol)
        return hsic_unbiased(m * K1, m * L1)

    return sim(K, L) / (np.sqrt(sim(K, K) * sim(L, L)) + eps)


def mutual_knn_dense(a, b, k):
    a, b = normalise(a), normalise(b)
    ma, mb = topk_mask(a @ a.T, k), topk_mask(b @ b.T, k)
    return float(np.mean((ma * mb).sum(axis=1) / k))


def unbiased_cka_dense(a, b, eps=1e-6):
    a, b = normalise(a), normalise(b)
    K, L = a @ a.T, b @ b.T
    return hsic_unbiased(K, L) / (np.sqrt(hsic_unbiased(K, K) * hsic_unbiased(L, L)) + eps)
