"""analyses/policy_fit.py: R^2 per action dimension, and the held-out-episode k-NN bound."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
from policy_fit import knn_r2, r2_per_dim  # noqa: E402


def test_r2_is_one_for_the_truth_zero_for_the_mean_and_matches_sklearn():
    from sklearn.metrics import r2_score

    rng = np.random.default_rng(0)
    y = rng.normal(size=(50, 8, 3)) * [1.0, 0.1, 5.0]
    assert np.allclose(r2_per_dim(y, y), 1.0)
    assert np.allclose(r2_per_dim(np.broadcast_to(y.reshape(-1, 3).mean(0), y.shape), y), 0.0)
    p = y + rng.normal(size=y.shape)
    assert np.allclose(r2_per_dim(p, y), r2_score(y.reshape(-1, 3), p.reshape(-1, 3), multioutput="raw_values"))
    # a constant dimension has no R^2 (not a division by zero)
    z = y.copy()
    z[..., 1] = 2.0
    assert np.isnan(r2_per_dim(z, z)[1]) and np.isfinite(r2_per_dim(z, z)[[0, 2]]).all()


def test_knn_bound_is_high_for_a_function_of_the_inputs_and_not_for_per_episode_noise():
    rng = np.random.default_rng(1)
    groups = np.repeat(np.arange(20), 30)
    x = rng.uniform(-1, 1, (len(groups), 2))
    markov = np.stack([np.sin(2 * x[:, 0]), x[:, 0] * x[:, 1]], 1)
    assert (knn_r2(x, markov, groups) > 0.9).all()
    # an offset drawn per episode (a via point, a timing) that the inputs do not show
    hidden = rng.normal(size=(20, 2))[groups]
    assert (knn_r2(x, hidden, groups) < 0.1).all()
