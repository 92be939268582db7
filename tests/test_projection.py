"""Projections: PCA exactness, determinism, the on-disk cache (keys, atomic writes, corrupt
entries), errors; UMAP and t-SNE on a tiny input."""

from __future__ import annotations

import numpy as np
import pytest

from rsclviz.errors import RsclvizError
from rsclviz.viz import projection
from rsclviz.viz.projection import cache_path, project

pytestmark = pytest.mark.filterwarnings("error::DeprecationWarning")


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RSCLVIZ_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _x(n=60, d=8, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, d)) * np.linspace(3, 0.5, d)).astype(np.float32)


def test_pca_matches_sklearn_up_to_sign():
    from sklearn.decomposition import PCA

    x = _x()
    for dim in (2, 3):
        y = project(x, "pca", dim, cache=False)
        assert y.shape == (60, dim) and y.dtype == np.float32
        ref = PCA(dim).fit_transform(x.astype(np.float64))
        sign = np.sign((y * ref).sum(axis=0))
        np.testing.assert_allclose(y, ref * sign, rtol=1e-4, atol=1e-4)


def test_pca_deterministic_sign_and_padding():
    x = _x()
    np.testing.assert_array_equal(project(x, "pca", 3, cache=False), project(x, "pca", 3, cache=False))
    y = project(x[:, :2], "pca", 3, cache=False)  # 2 features -> third axis is zero
    assert y.shape == (60, 3) and np.all(y[:, 2] == 0)
    one = project(x[:1], "pca", 2, cache=False)
    assert one.shape == (1, 2) and np.all(one == 0)


def test_cache_written_then_read(_cache, monkeypatch):
    x = _x()
    y = project(x, "pca", 3)
    path = cache_path(x, "pca", 3)
    assert path.parent == _cache and path.is_file()
    assert not [p for p in _cache.iterdir() if ".tmp" in p.name]  # atomic: no temporaries left
    monkeypatch.setattr(projection, "_pca", lambda *_: pytest.fail("cache not used"))
    np.testing.assert_array_equal(project(x, "pca", 3), y)


def test_cache_key_depends_on_input_and_parameters():
    x = _x()
    base = cache_path(x, "umap", 2)
    assert cache_path(x, "umap", 2) == base
    x2 = x.copy()
    x2[0, 0] += 1e-3
    others = {cache_path(x2, "umap", 2), cache_path(x, "umap", 3), cache_path(x, "umap", 2, seed=1),
              cache_path(x, "umap", 2, n_neighbors=5), cache_path(x, "tsne", 2)}
    assert base not in others and len(others) == 5
    assert cache_path(x, "pca", 2, seed=0) == cache_path(x, "pca", 2, seed=7)  # PCA ignores seed


def test_corrupt_cache_entry_is_recomputed(_cache):
    x = _x()
    y = project(x, "pca", 2)
    path = cache_path(x, "pca", 2)
    for bad in (b"garbage", None):
        if bad is None:
            np.save(path, np.zeros((3, 2), np.float32))  # wrong shape
        else:
            path.write_bytes(bad)
        np.testing.assert_array_equal(project(x, "pca", 2), y)
        np.testing.assert_array_equal(np.load(path), y)  # replaced


def test_no_cache_writes_nothing(_cache):
    project(_x(), "pca", 2, cache=False)
    assert not _cache.exists() or not any(_cache.iterdir())


def test_errors():
    x = _x()
    with pytest.raises(RsclvizError, match="unknown projection"):
        project(x, "mds")
    with pytest.raises(RsclvizError, match="dim must be 2 or 3"):
        project(x, "pca", 4)
    with pytest.raises(RsclvizError, match="unknown parameter"):
        project(x, "pca", 2, perplexity=5)
    bad = x.copy()
    bad[3, 1] = np.nan
    with pytest.raises(RsclvizError, match="NaN"):
        project(bad)
    with pytest.raises(RsclvizError, match="at least 5"):
        project(x[:3], "tsne")
    with pytest.raises(RsclvizError, match="2-D"):
        project(x[0])


def test_tsne_seeded_2d_and_3d():
    x = _x(n=40)
    for dim in (2, 3):
        a = project(x, "tsne", dim, seed=3, n_iter=100)
        assert a.shape == (40, dim) and a.dtype == np.float32 and np.isfinite(a).all()
        np.testing.assert_array_equal(a, project(x, "tsne", dim, seed=3, n_iter=100, cache=False))


@pytest.mark.slow
def test_umap_seeded_and_cached(_cache, monkeypatch):
    # numba's compiled code in a persistent place (a cold compile takes minutes)
    from pathlib import Path
    import os

    monkeypatch.setenv("NUMBA_CACHE_DIR", os.environ.get("NUMBA_CACHE_DIR") or str(
        Path.home() / ".cache" / "rsclviz" / "projections" / "numba"))
    x = _x(n=40)
    a = project(x, "umap", 2, seed=0, n_neighbors=5)
    assert a.shape == (40, 2) and a.dtype == np.float32 and np.isfinite(a).all()
    assert cache_path(x, "umap", 2, n_neighbors=5).is_file()
    np.testing.assert_array_equal(a, project(x, "umap", 2, seed=0, n_neighbors=5, cache=False))


def test_umap_sets_a_persistent_numba_cache_dir(_cache, monkeypatch):
    import sys
    import types

    seen = {}

    class FakeUMAP:
        def __init__(self, **kw):
            seen.update(kw)

        def fit_transform(self, x):
            return np.zeros((len(x), seen["n_components"]))

    # set, then removed: monkeypatch then restores "unset" after the test (a bare delenv of an
    # unset variable records nothing, and project()'s own setting leaked into later tests)
    monkeypatch.setenv("NUMBA_CACHE_DIR", "unused")
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    monkeypatch.setitem(sys.modules, "umap", types.SimpleNamespace(UMAP=FakeUMAP))
    y = project(_x(n=20), "umap", 3, seed=4)
    assert y.shape == (20, 3)
    import os

    assert os.environ["NUMBA_CACHE_DIR"] == str(_cache / "numba")
    assert seen["random_state"] == 4 and seen["compatibility_layout"] is True
    assert seen["n_neighbors"] == 15
