"""rsclviz.report: the caches shared across bundles, and the status of the DTW alignment."""

from __future__ import annotations

import numpy as np

from rsclviz import report
from rsclviz.bundle import Bundle
from rsclviz.report import Protocol, bundle_phases, measure_bundle


def _bundle(seed: int, name: str, n_ep: int = 6, t: int = 8) -> Bundle:
    rng = np.random.default_rng(seed)
    tt = np.tile(np.linspace(0, 1, t), n_ep)
    states = np.stack([tt, np.sin(3 * tt), tt ** 2], 1) + 0.01 * rng.normal(size=(n_ep * t, 3))
    return Bundle(rng.normal(size=(n_ep * t, 5)).astype(np.float32), states.astype(np.float32),
                  np.repeat(np.arange(n_ep), t), np.tile(np.arange(t), n_ep), meta={"name": name})


def test_cache_keys_tell_arrays_of_equal_bytes_apart():
    """Regression: the key was the arrays' bytes only, so states [N, 6] float32 and the same
    bytes as [N, 3] float64 (or [N/2, 12]) shared one cache entry."""
    a = np.arange(24, dtype=np.float32).reshape(4, 6)
    assert report._key(a) != report._key(a.reshape(2, 12))
    assert report._key(a) != report._key(a.view(np.float64))
    assert report._key(a, "graph", 3) == report._key(a.copy(), "graph", 3)
    assert report._key(np.asfortranarray(a)) == report._key(a)


def test_a_shared_cache_does_not_mix_up_states_of_equal_bytes():
    rng = np.random.default_rng(0)
    n = 40
    episode = np.repeat(np.arange(8), 5)
    emb = rng.normal(size=(n, 4))
    s32 = rng.normal(size=(n, 6)).astype(np.float32)
    s64 = s32.view(np.float64)  # [n, 3]: the same bytes, other states
    assert s64.shape == (n, 3) and np.isfinite(s64).all()
    p = Protocol(k_cknna=3, n_perm=5)
    cache: dict = {}
    report._cknna_block(emb, s32, episode, p, cache)
    shared = report._cknna_block(emb, s64, episode, p, cache)
    alone = report._cknna_block(emb, s64, episode, p, None)
    assert shared == alone


def test_bundle_phases_reports_each_alignment_before_it_runs(monkeypatch):
    """Regression: the progress bar said nothing while the DTW alignment ran (it came before any
    status), and the report's later "task phases (DTW)" stage did no work."""
    a, b, c = _bundle(0, "a"), _bundle(0, "b"), _bundle(1, "c")  # a and b: the same states
    events: list[str] = []
    real = report.phase_labels

    def labels(*args, **kw):
        events.append("align")
        return real(*args, **kw)

    monkeypatch.setattr(report, "phase_labels", labels)
    phases = bundle_phases([a, b, c], 4, status=events.append)
    assert events == ["a: task phases (DTW)", "align", "c: task phases (DTW)", "align"]
    assert phases[0] is phases[1] and phases[2] is not phases[0]
    said: list[str] = []
    measure_bundle(a, Protocol(k_cknna=3, n_phases=4, n_boot=10, n_perm=5), status=said.append,
                   phases=phases[0])
    assert "task phases (DTW)" not in said and said[0] == "CKNNA"
    assert events.count("align") == 2  # no alignment when the phases are given
    said.clear()
    measure_bundle(c, Protocol(k_cknna=3, n_phases=4, n_boot=10, n_perm=5), status=said.append)
    assert said[:2] == ["CKNNA", "task phases (DTW)"] and events.count("align") == 3
