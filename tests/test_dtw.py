"""rsclviz's numpy DTW against tslearn (the independent reference): distances, paths, ties."""

import numpy as np
import pytest
from tslearn.metrics import cdist_dtw as tl_cdist
from tslearn.metrics import dtw as tl_dtw
from tslearn.metrics import dtw_path as tl_path
from tslearn.utils import to_time_series_dataset

from rsclviz.metrics.dtw import cdist_dtw, dtw_path


def test_distances_and_paths_match_tslearn():
    rng = np.random.default_rng(0)
    series = [rng.normal(size=(int(rng.integers(3, 25)), 4)) for _ in range(12)]
    ours = cdist_dtw(series, chunk=7)  # several batches with different padding
    ref = tl_cdist(to_time_series_dataset(series))
    assert np.allclose(ours, ref, rtol=1e-12, atol=1e-12)
    for a, b in [(series[0], series[1]), (series[2], series[3]), (series[4], series[4][::2])]:
        p, d = dtw_path(a, b)
        rp, rd = tl_path(a, b)
        assert p == [tuple(x) for x in rp] and d == pytest.approx(rd, rel=1e-12)
        assert d == pytest.approx(tl_dtw(a, b), rel=1e-12)


def test_ties_break_like_tslearn():
    # constant and repeated values create many equal accumulated costs
    a = np.array([[0.0], [0.0], [1.0], [1.0], [1.0]])
    b = np.array([[0.0], [1.0], [1.0]])
    assert dtw_path(a, b)[0] == [tuple(x) for x in tl_path(a, b)[0]]
    c = np.zeros((4, 2))
    assert dtw_path(c, c[:2])[0] == [tuple(x) for x in tl_path(c, c[:2])[0]]


def test_single_frame_and_identical_series():
    x = np.random.default_rng(1).normal(size=(6, 3))
    assert dtw_path(x, x) == ([(i, i) for i in range(6)], 0.0)
    p, d = dtw_path(x[:1], x)
    assert p == [(0, j) for j in range(6)] and d == pytest.approx(tl_dtw(x[:1], x))
