import numpy as np
import pytest
from tslearn.metrics import dtw

from rsclviz.metrics.phase import medoid, minmax_normalise, phase_labels


def base_path(t):
    """A smooth 3-D curve, t in [0, 1]; monotone in its first coordinate (no self-crossing)."""
    return np.stack([t, np.sin(3 * t), np.cos(2 * t) * t], axis=1)


def test_duplication_warps_give_identical_labels_at_corresponding_points():
    rng = np.random.default_rng(0)
    base = base_path(np.linspace(0, 1, 40))
    idx_maps, states, episode = [], [], []
    for e in range(6):
        reps = rng.integers(1, 4, size=40)  # each base frame repeated 1-3 times: a pure warp
        idx = np.repeat(np.arange(40), reps)
        idx_maps.append(idx)
        states.append(base[idx])
        episode.append(np.full(len(idx), e))
    lab = phase_labels(np.concatenate(states), np.concatenate(episode), n_phases=8)
    per_ep = np.split(lab.labels, np.cumsum([len(i) for i in idx_maps])[:-1])
    for j in range(40):
        seen = {int(l[idx == j][0]) for l, idx in zip(per_ep, idx_maps)}
        assert len(seen) == 1, f"base frame {j} got labels {seen}"
    assert per_ep[0][0] == 0 and per_ep[0][-1] == 7


def test_continuous_time_warps_recover_progress():
    rng = np.random.default_rng(1)
    states, episode, truth = [], [], []
    for e in range(8):
        n = int(rng.integers(60, 120))
        u = np.linspace(0, 1, n)
        gamma = rng.uniform(0.6, 1.6)  # monotone warp u -> u**gamma
        t = u ** gamma
        states.append(base_path(t))
        episode.append(np.full(n, e))
        truth.append(t)
    states, episode, truth = map(np.concatenate, (states, episode, truth))
    lab = phase_labels(states, episode, n_phases=32)
    # the reference is itself warped, so progress is measured in reference time; map the truth
    ref = lab.reference[0]
    t_ref = truth[episode == ref]
    expected = np.interp(truth, t_ref, np.linspace(0, 1, len(t_ref)))
    assert np.max(np.abs(lab.progress - expected)) < 0.03
    assert np.mean(np.abs(lab.labels - np.floor(np.minimum(expected * 32, 31)))) < 0.5


def test_medoid_matches_brute_force_tslearn_sums():
    rng = np.random.default_rng(2)
    series = [rng.normal(size=(int(rng.integers(5, 15)), 3)) for _ in range(7)]
    sums = [sum(dtw(a, b) for b in series) for a in series]
    assert medoid(series) == int(np.argmin(sums))


def test_groups_are_aligned_separately_and_states_minmax_normalised():
    t = np.linspace(0, 1, 20)
    s1 = base_path(t)
    s2 = base_path(t)[::-1] * 100.0  # another task, other scale, reversed
    states = np.concatenate([s1, s1, s2, s2])
    episode = np.repeat([0, 1, 2, 3], 20)
    group = np.repeat([0, 0, 1, 1], 20)
    lab = phase_labels(states, episode, group, n_phases=4)
    assert set(lab.reference) == {0, 1}
    assert np.array_equal(lab.labels[:20], lab.labels[40:60])  # each group its own time axis
    x = minmax_normalise(states)
    assert x.min() == 0 and x.max() == 1


def test_episode_spanning_two_groups_is_an_error():
    with pytest.raises(ValueError, match="spans several groups"):
        phase_labels(np.zeros((4, 2)), np.array([0, 0, 1, 1]), np.array([0, 1, 1, 1]))
