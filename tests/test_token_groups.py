"""analyses/token_groups.py: the token groups of a backbone layout, and per-group KNN accuracy
that finds the group carrying the phase."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
from token_groups import group_accuracies, token_groups  # noqa: E402


def test_groups_follow_the_layout():
    g = token_groups((0, 2), [(2, 5), (5, 8), (8, 11)], ["left", "right", "wrist"], keypoint_token=True)
    assert g["all tokens (the report's row)"] == list(range(11))
    assert g["text tokens"] == [0, 1]
    assert g["right: all its tokens"] == [5, 6, 7]
    assert g["right: cell tokens"] == [5, 6] and g["right: keypoint token"] == [7]
    assert g["the views without the wrist camera"] == [2, 3, 4, 5, 6, 7]
    plain = token_groups((0, 1), [(1, 3)], ["wrist"], keypoint_token=False)
    assert set(plain) == {"all tokens (the report's row)", "text tokens", "wrist: all its tokens"}


def test_the_group_that_holds_the_phase_is_found():
    # 12 episodes of 16 frames, one task; token 1 carries the phase, token 0 the scene, token 2 noise
    rng = np.random.default_rng(0)
    n_ep, T = 12, 16
    episode = np.repeat(np.arange(n_ep), T)
    phase = np.tile(np.arange(T) // 2, n_ep)                # 8 phases
    scene = np.repeat(np.arange(n_ep) % 3, T)
    tokens = rng.normal(size=(n_ep * T, 3, 8))
    tokens[:, 1] += 10 * np.eye(8)[phase]
    tokens[:, 0] += 10 * np.eye(8)[scene]
    groups = {"scene": [0], "phase": [1], "noise": [2]}
    r = {x["group"]: x for x in group_accuracies(tokens, groups, phase, scene, episode, np.zeros(len(phase)))}
    assert r["phase"]["progress"] > 0.9 and r["scene"]["scene"] > 0.9
    prior = r["noise"]["progress_prior"]
    assert abs(prior - 1 / 8) < 1e-9
    assert r["noise"]["progress"] < 3 * prior and r["scene"]["progress"] < 3 * prior
    assert r["noise"]["scene"] < 0.6 and r["phase"]["scene"] < 0.6
