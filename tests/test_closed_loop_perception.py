"""analyses/closed_loop_perception.py: the per-re-plan error table and its summaries."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
from closed_loop_perception import calls_table, distance_rows, summary_rows, task_slices  # noqa: E402


def test_task_slices_are_the_tasks_own_objects():
    assert list(task_slices("reach")) == ["target"]
    assert list(task_slices("pick_place")) == ["cube", "place"]
    assert list(task_slices("open_door")) == ["handle"]


def test_known_offsets_split_by_outcome_and_distance():
    sl = {"target": slice(0, 3)}
    calls = []
    # episode 0 succeeds: head 1 cm off in x, true distance 20 then 2 cm
    for k, d in enumerate((0.20, 0.02)):
        calls.append({"episode": 0, "call": k, "true": np.array([d, 0, 0]), "perceived": np.array([d + 0.01, 0, 0])})
    # episode 1 fails: 4 cm off at its first re-plan, then right, ending 10 cm away
    for k, (d, e) in enumerate(((0.30, 0.04), (0.05, 0.0), (0.10, 0.0))):
        calls.append({"episode": 1, "call": k, "true": np.array([0, d, 0]), "perceived": np.array([0, d + e, 0])})
    tab = calls_table(calls, sl)
    np.testing.assert_allclose(tab["target_err"], [1, 1, 4, 0, 0], atol=1e-9)
    np.testing.assert_allclose(tab["target_dist"], [20, 2, 30, 5, 10], atol=1e-9)
    ok, bad = summary_rows(tab, {0: True, 1: False}, "target")
    assert ok[1:3] == ["success", "1"] and ok[3] == "1.00" and ok[4] == "1.00"
    assert ok[6:8] == ["2.00", "3.00"] and ok[8:10] == ["2.00", "3.00"]        # nearest = last here
    assert bad[1:3] == ["failure", "1"] and bad[3] == "4.00" and bad[5] == "4.00"
    assert np.isclose(float(bad[4]), np.sqrt(16 / 3), atol=0.005)
    assert bad[6:8] == ["5.00", "5.00"] and bad[8:10] == ["10.00", "10.00"]
    rows = {r[1]: r for r in distance_rows(tab, "target")}
    assert rows["0-3"][2] == "1" and rows["3-6"][2] == "1" and rows["20-inf"][2] == "2"
    assert rows["20-inf"][3] == f"{np.sqrt((1 + 16) / 2):.2f}"


def test_truth_errors_persist_per_episode_or_are_fresh_per_replan():
    from closed_loop_perception import truth_errors

    keys = [(e, c) for e in range(400) for c in range(3)]
    assert not truth_errors(keys, 3, 0.0, 0.0).any()
    b = truth_errors(keys, 3, 0.01, 0.0).reshape(400, 3, 3)
    assert np.allclose(b, b[:, :1])                                   # one offset per episode
    assert abs(b[:, 0].std() - 0.01) < 0.001 and abs(b[:, 0].mean()) < 0.0015
    n = truth_errors(keys, 3, 0.0, 0.01).reshape(400, 3, 3)
    assert not np.allclose(n[:, 0], n[:, 1])                          # afresh at each re-plan
    assert abs(n.std() - 0.01) < 0.001
    np.testing.assert_array_equal(truth_errors(keys[5:7], 3, 0.01, 0.01), truth_errors(keys, 3, 0.01, 0.01)[5:7])
    both = truth_errors(keys, 3, 0.01, 0.01)
    np.testing.assert_allclose(both, b.reshape(-1, 3) + n.reshape(-1, 3))   # the two parts add
    assert not np.allclose(truth_errors(keys, 3, 0.01, 0.0, seed=1), b.reshape(-1, 3))
