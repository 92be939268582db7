import numpy as np
import pytest
from sklearn.neighbors import NearestNeighbors

from rsclviz.metrics.neighbors import knn_graph


def test_euclidean_matches_sklearn_brute_force():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(700, 9)) + 50.0  # an offset: exercises the centring
    g = knn_graph(x, 7, "euclidean", block=128)
    nn = NearestNeighbors(n_neighbors=8, algorithm="brute").fit(x)
    dist, idx = nn.kneighbors(x)
    assert np.array_equal(g.indices, idx[:, 1:])  # sklearn includes self first
    assert np.allclose(-g.scores, dist[:, 1:] ** 2, rtol=1e-9, atol=1e-9)


def test_cosine_high_dimension_matches_float64_ranking():
    # d = 2048: the float32 candidate stage must not change the exact float64 choice
    rng = np.random.default_rng(1)
    x = rng.normal(size=(400, 2048))
    xn = x / np.linalg.norm(x, axis=1, keepdims=True)
    s = xn @ xn.T
    np.fill_diagonal(s, -np.inf)
    ref = np.argsort(-s, axis=1, kind="stable")[:, :10]
    assert np.array_equal(knn_graph(x, 10, "cosine", block=64).indices, ref)


def test_exclude_and_group():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(300, 4))
    ep = np.repeat(np.arange(30), 10)
    grp = np.repeat(np.arange(3), 100)
    g = knn_graph(x, 5, "euclidean", exclude=ep, group=grp, block=50)
    rows = np.repeat(np.arange(300), 5)
    cols = g.indices.ravel()
    assert np.all(ep[rows] != ep[cols]) and np.all(grp[rows] == grp[cols])
    # same as brute force over the admissible set
    for i in (0, 155, 299):
        ok = (ep != ep[i]) & (grp == grp[i])
        d = ((x - x[i]) ** 2).sum(axis=1)
        d[~ok] = np.inf
        assert np.array_equal(g.indices[i], np.argsort(d, kind="stable")[:5])


def test_too_few_admissible_candidates_is_an_error():
    x = np.random.default_rng(3).normal(size=(20, 3))
    with pytest.raises(ValueError, match="admissible"):
        knn_graph(x, 5, "cosine", exclude=np.repeat([0, 1], 10) * 0)


def test_layout_and_row_order_do_not_change_the_graph():
    # column-major input (it was ~20% slower) gives the same graph bit for bit, and a row
    # permutation gives the permuted graph (the exact choice is independent of the sweep order)
    rng = np.random.default_rng(5)
    z = rng.normal(size=(600, 10))
    x = np.tanh(z @ rng.normal(size=(10, 64))) + 0.5 * rng.normal(size=(600, 64))
    g = knn_graph(x, 10, "cosine", block=128)
    gf = knn_graph(np.asfortranarray(x), 10, "cosine", block=128)
    assert np.array_equal(g.indices, gf.indices) and np.array_equal(g.scores, gf.scores)
    perm = rng.permutation(600)
    gp = knn_graph(x[perm], 10, "cosine", block=128)  # row i of x[perm] is row perm[i] of x
    assert np.array_equal(perm[gp.indices], g.indices[perm])
    assert np.array_equal(gp.scores, g.scores[perm])


def test_default_tiles_of_large_n_give_the_same_graph():
    """From N = 8192 the sweep uses 1024-row tiles (cache-sized, issue 13's speed fix); the graph
    must not depend on it: saturated tanh features (the data of benchmarks/bench_cknna.py)."""
    from rsclviz.metrics.neighbors import _default_block

    rng = np.random.default_rng(3)
    z = rng.normal(size=(9000, 10))
    x = np.tanh(z @ rng.normal(size=(10, 24))) + 0.5 * rng.normal(size=(9000, 24))
    assert _default_block(len(x)) == 1024 and _default_block(4415) == 512
    g, g_one = knn_graph(x, 10, "cosine"), knn_graph(x, 10, "cosine", block=9000)
    assert np.array_equal(g.indices, g_one.indices) and np.array_equal(g.scores, g_one.scores)
