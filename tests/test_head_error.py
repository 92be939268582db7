"""analyses/head_error.py: per-object error statistics and the fifth-of-episode binning."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "analyses"))
from head_error import BANDS, band_rows, error_rows  # noqa: E402


def test_known_offsets_give_their_norm_per_fifth_and_masked_rows_are_left_out():
    slices = {"a": slice(0, 3), "b": slice(3, 5)}
    n = 10
    progress = np.arange(n) / n                       # two frames per fifth
    labels = np.zeros((n, 5))
    pred = np.zeros((n, 5))
    pred[:, 0] = 0.03                                 # object a: 3 cm off on every frame...
    pred[8:, :3] = [0.0, 0.06, 0.08]                  # ...and 10 cm off in the last fifth
    pred[:, 3:] = 5.0                                 # object b: huge, but no frame has it
    mask = np.zeros((n, 5))
    mask[:, :3] = 1
    rows = error_rows(pred, labels, mask, progress, slices)
    assert list(rows) == ["a"]
    a = rows["a"]
    assert a["n"] == n and np.isclose(a["median"], 3.0)
    assert np.allclose([a[f"fifth_{k}"] for k in range(1, 5)], 3.0) and np.isclose(a["fifth_5"], 10.0)
    assert np.isclose(a["rmse"], np.sqrt((8 * 9 + 2 * 100) / 10))
    assert np.isclose(a["p90"], np.percentile([3.0] * 8 + [10.0] * 2, 90))


def test_a_fifth_without_frames_is_nan_and_progress_one_falls_in_the_last():
    slices = {"a": slice(0, 1)}
    rows = error_rows(np.array([[0.01], [0.02]]), np.zeros((2, 1)), np.ones((2, 1)), np.array([0.0, 1.0]), slices)
    r = rows["a"]
    assert np.isclose(r["fifth_1"], 1.0) and np.isclose(r["fifth_5"], 2.0)
    assert all(np.isnan(r[f"fifth_{k}"]) for k in (2, 3, 4))


def test_distance_bands_split_by_the_tcps_true_distance_in_the_objects_own_coordinates():
    slices = {"a": slice(0, 3), "p": slice(3, 5)}      # p: an x-y object (the place target)
    labels = np.zeros((4, 5))
    tcp = np.array([[0.01, 0, 0], [0.04, 0, 0], [0.0, 0.0, 0.5], [0.3, 0, 0]])   # 1, 4, 50, 30 cm from a
    pred = np.zeros((4, 5))
    pred[:, 0] = [0.01, 0.02, 0.03, 0.04]
    mask = np.ones((4, 5))
    out = band_rows(pred, labels, mask, tcp, slices)
    assert len(out["a"]) == len(BANDS) - 1
    assert out["a"][0] == (1, 1.0) and out["a"][1] == (1, 2.0) and out["a"][2][0] == 0
    assert out["a"][4][0] == 2 and np.isclose(out["a"][4][1], np.sqrt((9 + 16) / 2))
    # the place target ignores z: the frame 50 cm above it is 0 cm away in x-y
    assert [n for n, _ in out["p"]] == [2, 1, 0, 0, 1]
