"""Feature statistics in LeRobot's `stats.json` form, computed exactly while streaming episodes.

Per feature: min, max, mean, std (population), count and the quantiles q01/q10/q50/q90/q99.
- numeric [N] or [N, D] -> each stat of shape [1] or [D]; count [N];
- camera frames uint8 [N, H, W, 3] -> per channel, scaled to [0, 1], shape [3, 1, 1]; count is
  the number of frames (as LeRobot does).

LeRobot estimates quantiles from running histograms over sampled, downscaled images; here
numeric quantiles are exact (numeric features are small, so their values are kept) and image
statistics come from exact 256-bin histograms per channel, which stream in constant memory.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rsclviz.datasets.layout import QUANTILES


def numeric_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of values [N] or [N, D] over frames."""
    x = np.asarray(values, dtype=np.float64)
    x = x.reshape(len(x), -1)
    out = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([len(x)], dtype=np.int64),
    }
    for name, q in QUANTILES.items():
        out[name] = np.quantile(x, q, axis=0)
    return out


def channel_histogram(frames: np.ndarray) -> np.ndarray:
    """uint8 [N, H, W, 3] -> pixel counts per channel and value, int64 [3, 256]."""
    return np.stack([np.bincount(frames[..., c].ravel(), minlength=256) for c in range(3)])


def _hist_quantile(hist: np.ndarray, q: float) -> float:
    """np.quantile(values, q) (linear interpolation) for the values counted in `hist` [256]."""
    cum = np.cumsum(hist)
    pos = q * (cum[-1] - 1)
    lo, frac = int(np.floor(pos)), pos - np.floor(pos)
    v_lo = int(np.searchsorted(cum, lo, side="right"))  # value of the lo-th smallest pixel
    v_hi = int(np.searchsorted(cum, lo + 1, side="right")) if frac > 0 else v_lo
    return v_lo + frac * (v_hi - v_lo)


def histogram_stats(hist: np.ndarray, n_frames: int) -> dict[str, np.ndarray]:
    """Per-channel stats, in [0, 1] and shaped [3, 1, 1], from `channel_histogram` counts."""
    values = np.arange(256, dtype=np.float64)
    n = hist.sum(axis=1).astype(np.float64)  # pixels per channel
    mean = (hist * values).sum(axis=1) / n
    var = (hist * (values[None, :] - mean[:, None]) ** 2).sum(axis=1) / n
    nonzero = [np.flatnonzero(h) for h in hist]
    out = {
        "min": np.array([nz[0] for nz in nonzero], dtype=np.float64),
        "max": np.array([nz[-1] for nz in nonzero], dtype=np.float64),
        "mean": mean,
        "std": np.sqrt(var),
    }
    for name, q in QUANTILES.items():
        out[name] = np.array([_hist_quantile(h, q) for h in hist])
    out = {k: (v / 255.0).reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([n_frames], dtype=np.int64)
    return out


class NumericAccumulator:
    """Dataset-level stats of one numeric feature, fed one episode [T] / [T, D] at a time."""

    def __init__(self) -> None:
        self._parts: list[np.ndarray] = []

    def add(self, values: np.ndarray) -> dict[str, np.ndarray]:
        """Record an episode; return that episode's own stats."""
        self._parts.append(np.asarray(values))
        return numeric_stats(values)

    def result(self) -> dict[str, np.ndarray]:
        return numeric_stats(np.concatenate(self._parts))


class ImageAccumulator:
    """Dataset-level stats of one camera, fed uint8 [T, H, W, 3] episodes; constant memory."""

    def __init__(self) -> None:
        self._hist = np.zeros((3, 256), dtype=np.int64)
        self._frames = 0

    def add(self, frames: np.ndarray) -> dict[str, np.ndarray]:
        hist = channel_histogram(frames)
        self._hist += hist
        self._frames += len(frames)
        return histogram_stats(hist, len(frames))

    def result(self) -> dict[str, np.ndarray]:
        return histogram_stats(self._hist, self._frames)


def to_json(stats: dict[str, np.ndarray]) -> dict[str, Any]:
    """Arrays -> nested lists (count as ints), for stats.json and the episodes parquet."""
    return {k: v.tolist() for k, v in stats.items()}
