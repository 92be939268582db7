"""analyses/object_probe.py's probe: episode-grouped, nested-CV ridge RMSE vs the mean baseline."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
from object_probe import probe_rmse  # noqa: E402


def episodes(n_eps=30, per=6, seed=0):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-0.2, 0.2, (n_eps, 3))               # one object position per episode
    groups = np.repeat(np.arange(n_eps), per)
    return rng, pos[groups], groups


def test_linear_features_are_decoded_and_noise_is_not():
    rng, y, groups = episodes()
    w = rng.normal(size=(3, 40))
    x = y @ w + 0.01 * rng.normal(size=(len(y), 40))
    err, base = probe_rmse(x, y, groups)
    assert err < 0.05 * base
    spread = np.sqrt(((y - y.mean(0)) ** 2).sum(1).mean())  # the baseline is the training folds' mean
    assert spread < base < 1.3 * spread
    noise = rng.normal(size=(len(y), 40))
    err, base = probe_rmse(noise, y, groups)
    assert err > 0.9 * base  # no information: no better than the mean


def test_episode_identity_alone_does_not_leak_into_held_out_episodes():
    # features that identify the episode (a one-hot per episode) but carry no position: grouped
    # folds never see a held-out episode's code, so the probe cannot beat the mean
    rng, y, groups = episodes()
    x = np.eye(groups.max() + 1)[groups] + 0.01 * rng.normal(size=(len(y), groups.max() + 1))
    err, base = probe_rmse(x, y, groups)
    assert err > 0.9 * base
