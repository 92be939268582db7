"""analyses/object_probe.py's read-out: ridge fit on one set of rollouts, RMSE on another, vs the mean."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
from object_probe import readout_rmse  # noqa: E402


def sets(n=40, per=6, seed=0):
    rng = np.random.default_rng(seed)
    y = rng.uniform(-0.2, 0.2, (2 * n, 3))                  # one object position per rollout
    groups = np.repeat(np.arange(2 * n), per)
    return rng, y[groups], groups


def test_linear_features_are_read_out_on_other_rollouts_and_noise_is_not():
    rng, y, g = sets()
    fit, ev = g < 40, g >= 40
    w = rng.normal(size=(3, 40))
    x = y @ w + 0.01 * rng.normal(size=(len(y), 40))
    err, base = readout_rmse(x[fit], y[fit], g[fit], x[ev], y[ev])
    assert err < 0.05 * base
    spread = np.sqrt(((y[ev] - y[ev].mean(0)) ** 2).sum(1).mean())
    assert spread < base < 1.3 * spread          # the baseline is the fit set's mean
    noise = rng.normal(size=(len(y), 40))
    err, base = readout_rmse(noise[fit], y[fit], g[fit], noise[ev], y[ev])
    assert err > 0.9 * base                      # no information: no better than the mean


def test_rollout_identity_alone_does_not_transfer():
    # features that identify the rollout (one-hot) but carry no position: the evaluation rollouts'
    # codes never occur in the fit set, so the read-out cannot beat the mean
    rng, y, g = sets()
    fit, ev = g < 40, g >= 40
    x = np.eye(g.max() + 1)[g] + 0.01 * rng.normal(size=(len(y), g.max() + 1))
    err, base = readout_rmse(x[fit], y[fit], g[fit], x[ev], y[ev])
    assert err > 0.9 * base
