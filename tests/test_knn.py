import numpy as np
import pytest
from sklearn.neighbors import NearestNeighbors

from rsclviz.bundle import Bundle
from rsclviz.metrics.knn import knn_accuracy, phase_accuracy, scene_accuracy, vote


def sklearn_cross_episode_predictions(x, y, episode, k, within=None):
    """Independent implementation: one NearestNeighbors fit per held-out episode."""
    pred = np.empty_like(y)
    for e in np.unique(episode):
        test = episode == e
        for g in (np.unique(within[test]) if within is not None else [None]):
            q = test if g is None else test & (within == g)
            train = ~test if g is None else ~test & (within == g)
            nn = NearestNeighbors(n_neighbors=k, algorithm="brute").fit(x[train])
            _, idx = nn.kneighbors(x[q])
            labs = y[train][idx]
            out = []
            for row in labs:  # majority, ties -> label of the nearer neighbour
                vals, counts = np.unique(row, return_counts=True)
                best = vals[counts == counts.max()]
                out.append(next(l for l in row if l in best))
            pred[q] = out
    return pred


def make_data(rng, n_ep=12, t=15, signal=1.0):
    episode = np.repeat(np.arange(n_ep), t)
    phase = np.tile(np.arange(t) * 4 // t, n_ep)  # 4 classes along time
    x = signal * phase[:, None] * np.ones((1, 5)) + rng.normal(size=(n_ep * t, 5))
    return x, phase, episode


def test_matches_independent_sklearn_implementation():
    rng = np.random.default_rng(0)
    x, y, episode = make_data(rng)
    r = knn_accuracy(x, y, episode, k=5)
    ref = sklearn_cross_episode_predictions(x, y, episode, 5)
    assert np.array_equal(r.predictions, ref)
    assert r.accuracy == pytest.approx(np.mean(ref == y))
    assert r.ci95[0] <= r.accuracy <= r.ci95[1]
    assert r.chance == pytest.approx(np.mean(y == 0))  # classes 0..3: class 0 is tied-most, lowest wins


def test_within_groups_matches_independent_implementation():
    rng = np.random.default_rng(1)
    x, y, episode = make_data(rng, n_ep=16)
    within = (episode % 2).astype(int)
    r = knn_accuracy(x, y, episode, k=3, group=within)
    assert np.array_equal(r.predictions, sklearn_cross_episode_predictions(x, y, episode, 3, within))


def test_no_signal_scores_chance_cross_episode_but_a_frame_split_would_not():
    rng = np.random.default_rng(2)
    n_ep, t = 30, 40
    episode = np.repeat(np.arange(n_ep), t)
    y = np.repeat(rng.integers(0, 3, n_ep), t)  # a per-episode label unrelated to the features
    x = np.cumsum(rng.normal(size=(n_ep, t, 4)), axis=1).reshape(-1, 4)
    r = knn_accuracy(x, y, episode, k=5)
    assert abs(r.accuracy - r.chance) < 0.2
    # the pitfall the protocol avoids: a random frame split finds the episode's own frames
    nn = NearestNeighbors(n_neighbors=2).fit(x)
    _, idx = nn.kneighbors(x)
    assert np.mean(y[idx[:, 1]] == y) > r.chance + 0.3


def test_vote_tie_goes_to_nearer_neighbour():
    assert vote(np.array([[2, 1, 1, 2, 3]]))[0] == 2
    assert vote(np.array([[3, 1, 1, 2, 2]]))[0] == 1
    assert vote(np.array([[0, 1, 2, 3, 4]]))[0] == 0


def test_single_episode_is_an_error():
    with pytest.raises(ValueError, match="at least 2 episodes"):
        knn_accuracy(np.zeros((10, 2)), np.zeros(10), np.zeros(10), k=3)


def test_bundle_level_phase_and_scene_accuracy():
    rng = np.random.default_rng(3)
    n_ep, t = 10, 20
    episode = np.repeat(np.arange(n_ep), t)
    tt = np.tile(np.linspace(0, 1, t), n_ep)
    states = np.stack([tt, tt ** 2, np.sin(tt)], 1) + 0.01 * rng.normal(size=(n_ep * t, 3))
    scene = np.repeat(np.arange(n_ep) % 2, t)
    emb = np.concatenate([states, 3 * scene[:, None]], 1) + 0.01 * rng.normal(size=(n_ep * t, 4))
    b = Bundle(emb, states, episode, np.tile(np.arange(t), n_ep), scene=scene)
    assert scene_accuracy(b).accuracy == 1.0
    pa = phase_accuracy(b, n_phases=4)
    assert pa.accuracy > 0.8 and pa.chance < 0.5


def test_chance_levels_leave_one_episode_out_majority_and_prior():
    # balanced labels, one label per episode: the pool of other episodes always has a majority
    # of the OTHER label, so the majority baseline is 0 while the prior guess is 0.5
    episode = np.repeat(np.arange(8), 5)
    y = np.repeat(np.arange(8) % 2, 5)
    x = np.random.default_rng(4).normal(size=(40, 3))
    r = knn_accuracy(x, y, episode, k=3)
    assert r.chance == 0.0 and r.chance_prior == pytest.approx(0.5)
