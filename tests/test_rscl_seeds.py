"""analyses/rscl_seeds.py: the loss-gap bookkeeping, pooled success with Wilson intervals, and
mean +- sd over seeds."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
from rscl_seeds import loss_gaps, mean_sd, representation_rows, success_cells  # noqa: E402


def test_loss_gap_ratio_from_the_first_and_last_window():
    # L_RS-CL falls linearly 4.0 -> 3.0 over 30 steps, floor constant 2.5, L_FM 1.0 -> 0.1
    log = [{"step": i + 1, "fm": 1.0 - 0.9 * i / 29, "rscl": 4.0 - i / 29, "rscl_floor": 2.5} for i in range(30)]
    g = loss_gaps(log, window=10)
    head = sum(4.0 - i / 29 for i in range(10)) / 10
    tail = sum(4.0 - i / 29 for i in range(20, 30)) / 10
    assert g["rscl_start"] == pytest.approx(head) and g["rscl_end"] == pytest.approx(tail)
    assert g["gap_ratio"] == pytest.approx((tail - 2.5) / (head - 2.5))
    assert g["fm_final"] == pytest.approx(sum(1.0 - 0.9 * i / 29 for i in range(20, 30)) / 10)
    # an action-only run logs rscl = None: only the flow-matching loss
    assert set(loss_gaps([{"fm": 0.5, "rscl": None, "rscl_floor": None}] * 3)) == {"fm_final"}


def test_success_is_pooled_over_seeds_with_a_wilson_interval():
    from rsclviz.evaluate import wilson

    ev = lambda k: {"successes": k, "episodes": 20}  # noqa: E731
    cells = success_cells({0: {"reach": ev(3), "open_door": ev(0)}, 1: {"reach": ev(5), "open_door": ev(1)}},
                          ["open_door", "reach"])
    lo, hi = wilson(8, 40)
    assert cells[1] == f"8/40 = 20.0% [{100 * lo:.1f}, {100 * hi:.1f}] (seeds: 3, 5)"
    assert cells[0].startswith("1/40 = 2.5% [") and cells[0].endswith("(seeds: 0, 1)")
    assert success_cells({0: {}}, ["reach"]) == ["n/a"]


def test_mean_sd_and_rows_of_one_and_several_seeds():
    assert mean_sd([0.1, 0.2, 0.3], 100) == "20.0 ± 10.0" and mean_sd([0.5], 100) == "50.0"
    assert mean_sd([]) == "n/a"
    row = {"name": "RS-CL", "scene_accuracy": {"value": 0.9, "value_seeds": [0.8, 1.0]},
           "phase_accuracy": {"value": 0.1, "value_seeds": [0.1, 0.1]},
           "cknna": {"value": 0.4, "value_seeds": [0.3, 0.5], "cross_episode": {"value": 0.02, "value_std": 0.01}}}
    assert representation_rows({"representations": [row]}, 2) == [
        ["RS-CL", "90.0 ± 14.1", "10.0 ± 0.0", "0.400 ± 0.141", "0.020 ± 0.010"]]
    one = {"name": "x", "scene_accuracy": {"value": 0.5}, "phase_accuracy": None,
           "cknna": {"value": 0.25, "cross_episode": {"value": 0.125}}}
    assert representation_rows({"representations": [one]}, 1) == [["x", "50.0", "n/a", "0.250", "0.125"]]
