import numpy as np
import pytest

from rsclviz.metrics import cka, cknna, cknna_null, mutual_knn
from reference_impls import cknna_dense, mutual_knn_dense, unbiased_cka_dense


def correlated(rng, n, da, db, noise=0.5):
    z = rng.normal(size=(n, 6))
    a = z @ rng.normal(size=(6, da)) + noise * rng.normal(size=(n, da))
    b = z @ rng.normal(size=(6, db)) + noise * rng.normal(size=(n, db))
    return a, b


@pytest.mark.parametrize("n,da,db,k", [(40, 5, 3, 2), (200, 64, 10, 10), (600, 32, 8, 10),
                                       (450, 128, 128, 25), (333, 3, 7, 5)])
def test_matches_dense_float64_reference(n, da, db, k):
    rng = np.random.default_rng(n + k)
    a, b = correlated(rng, n, da, db)
    ours = cknna(a, b, k).value
    ref = cknna_dense(a, b, k)
    assert ours == pytest.approx(ref, rel=1e-9, abs=1e-12)


def test_matches_reference_with_episode_exclusion():
    rng = np.random.default_rng(1)
    a, b = correlated(rng, 300, 16, 10)
    ep = np.repeat(np.arange(30), 10)
    assert cknna(a, b, 10, exclude=ep).value == pytest.approx(
        cknna_dense(a, b, 10, exclude=ep), rel=1e-9)


def test_identical_inputs_close_to_one_and_eps_keeps_it_below():
    x = np.random.default_rng(2).normal(size=(500, 20))
    v = cknna(x, x, 10).value
    assert 0.99 < v < 1.0


def test_independent_gaussians_near_zero():
    rng = np.random.default_rng(3)
    v = cknna(rng.normal(size=(2000, 32)), rng.normal(size=(2000, 10)), 10).value
    assert abs(v) < 0.03


def test_invariant_to_rotation_and_scaling_of_either_input():
    rng = np.random.default_rng(4)
    a, b = correlated(rng, 400, 12, 8)
    q, _ = np.linalg.qr(rng.normal(size=(12, 12)))
    base = cknna(a, b, 10).value
    assert cknna(a @ q * 7.5, b, 10).value == pytest.approx(base, rel=1e-9)
    assert cknna(a, 0.01 * b, 10).value == pytest.approx(base, rel=1e-9)


def test_nearly_symmetric_and_asymmetric_exactly_like_the_reference():
    # The reference is not exactly symmetric: besides the eps, the sum(A @ B) term pairs column
    # sums of one directed mask with row sums of the other (measured ~1e-6..3e-5 at N=400).
    rng = np.random.default_rng(5)
    a, b = correlated(rng, 400, 12, 8)
    gap = cknna(a, b, 10).value - cknna(b, a, 10).value
    assert abs(gap) < 1e-4
    assert gap == pytest.approx(cknna_dense(a, b, 10) - cknna_dense(b, a, 10), abs=1e-12)


def test_ties_deterministic_for_every_block_size_and_follow_lower_index_rule():
    rng = np.random.default_rng(6)
    # idle robot: many exactly repeated states, plus a few distinct ones
    base = rng.normal(size=(12, 10))
    states = base[rng.integers(0, 12, size=260)]
    emb = rng.normal(size=(260, 32)) + 3 * states @ rng.normal(size=(10, 32))
    values = {blk: cknna(emb, states, 10, block=blk) for blk in (3, 7, 64, 100_000)}
    first = values[3]
    assert first.ties_b > 0  # ties at the k-th place are counted
    assert all(v.value == first.value for v in values.values())
    # the rule itself: snapped similarity descending, then lower index (dense reference)
    assert first.value == pytest.approx(cknna_dense(emb, states, 10, tol=1e-10), rel=1e-9)


def test_same_episode_exclusion_on_random_walks():
    rng = np.random.default_rng(7)
    e, t = 60, 30
    ep = np.repeat(np.arange(e), t)
    a = np.cumsum(rng.normal(size=(e, t, 16)), axis=1).reshape(-1, 16)
    b = np.cumsum(rng.normal(size=(e, t, 16)), axis=1).reshape(-1, 16)
    with_temporal = cknna(a, b, 10).value
    without = cknna(a, b, 10, exclude=ep).value
    assert with_temporal > 0.6  # temporal neighbours inside each trajectory inflate it
    assert abs(without) < 0.05


def test_permutation_null():
    rng = np.random.default_rng(8)
    e, t = 40, 20
    ep = np.repeat(np.arange(e), t)
    a = np.cumsum(rng.normal(size=(e, t, 8)), axis=1).reshape(-1, 8)
    b_indep = np.cumsum(rng.normal(size=(e, t, 8)), axis=1).reshape(-1, 8)
    b_aligned = a + 0.3 * rng.normal(size=a.shape)
    # independent walks: the episode-permutation null reproduces the temporal inflation
    r = cknna_null(a, b_indep, 10, episode=ep, n_perm=60)
    assert r.p_value > 0.05 and abs(r.null_mean - r.value) < 0.05
    # truly aligned data is far above the null, also with same-episode neighbours excluded
    r = cknna_null(a, b_aligned, 10, episode=ep, n_perm=60, cross_episode=True)
    assert r.p_value == pytest.approx(1 / 61) and r.value > r.null_mean + 0.3
    assert r.value == pytest.approx(cknna(a, b_aligned, 10, exclude=ep).value, rel=1e-12)
    # sample mode
    r = cknna_null(a, b_aligned, 10, n_perm=20, mode="sample")
    assert abs(r.null_mean) < 0.05


def test_null_needs_equal_length_episodes_for_episode_mode():
    rng = np.random.default_rng(9)
    ep = np.concatenate([np.full(l, i) for i, l in enumerate(range(10, 25))])
    a = rng.normal(size=(len(ep), 4))
    with pytest.raises(ValueError, match="same length"):
        cknna_null(a, a, 5, episode=ep, n_perm=5)


def test_mutual_knn_and_cka_match_dense_references():
    rng = np.random.default_rng(10)
    a, b = correlated(rng, 300, 20, 9)
    assert mutual_knn(a, b, 10) == pytest.approx(mutual_knn_dense(a, b, 10), rel=1e-12)
    assert cka(a, b) == pytest.approx(unbiased_cka_dense(a, b), rel=1e-9)
    assert cka(a, a) == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("make,msg", [
    (lambda a: (np.where(np.arange(a.size).reshape(a.shape) == 3, np.nan, a), a), "finite"),
    (lambda a: (a[:12], a[:12]), "N > k"),
    (lambda a: (a, a[:-1]), "same number of rows"),
])
def test_bad_inputs(make, msg):
    a = np.random.default_rng(11).normal(size=(50, 4))
    x, y = make(a)
    with pytest.raises(ValueError, match=msg):
        cknna(x, y, 10)


@pytest.mark.parametrize("n_states,exclude", [(5, False), (5, True), (30, True)])
def test_tie_classes_larger_than_the_candidate_list(n_states, exclude):
    # ~60 copies of each of 5 states: more exact duplicates than the float32 candidate list holds,
    # so rows go through the full-row fallback; the sample-threshold path must not lose any
    rng = np.random.default_rng(12)
    states = rng.normal(size=(n_states, 10))[rng.integers(0, n_states, size=300)]
    emb = rng.normal(size=(300, 16))
    ep = np.repeat(np.arange(30), 10) if exclude else None
    ref = cknna_dense(emb, states, 10, exclude=ep, tol=1e-10)
    for blk in (13, 64, 4096):
        assert cknna(emb, states, 10, exclude=ep, block=blk).value == pytest.approx(ref, rel=1e-9)
