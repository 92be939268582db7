"""Min-max normalisation of states and actions to [-1, 1] per dimension (GR00T N1.5).

    norm = MinMax.from_stats(ds.stats["observation.state"])   # LeRobot meta/stats.json entry
    norm = MinMax.from_mean_std(ds.stats["action"])           # the z-score, as the same map
    x_n = norm(x)            # 2 (x - min) / (max - min) - 1; constant dimensions map to 0
    x = norm.inverse(x_n)
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn as nn

from rsclviz.errors import RsclvizError

EPS = 1e-8


class MinMax(nn.Module):
    """Per-dimension min-max map to [-1, 1]; the statistics are buffers (saved with the model)."""

    def __init__(self, lo: torch.Tensor, hi: torch.Tensor):
        super().__init__()
        lo = torch.as_tensor(lo, dtype=torch.float32).flatten().clone()
        hi = torch.as_tensor(hi, dtype=torch.float32).flatten().clone()
        if lo.shape != hi.shape or bool((hi < lo).any()):
            raise RsclvizError(f"min-max statistics disagree: min {lo.tolist()} max {hi.tolist()}")
        self.register_buffer("lo", lo)
        self.register_buffer("hi", hi)

    @classmethod
    def from_stats(cls, stats: dict[str, Any], key: str = "feature") -> "MinMax":
        if not isinstance(stats, dict) or "min" not in stats or "max" not in stats:
            raise RsclvizError(f"dataset stats for {key!r} have no min/max (meta/stats.json)")
        return cls(torch.tensor(stats["min"]), torch.tensor(stats["max"]))

    @classmethod
    def from_mean_std(cls, stats: dict[str, Any], key: str = "feature") -> "MinMax":
        """The z-score (x - mean) / std as this affine map: mean - std -> -1, mean + std -> +1
        (LeRobot's MEAN_STD mode); a dimension with std 0 maps to 0."""
        if not isinstance(stats, dict) or "mean" not in stats or "std" not in stats:
            raise RsclvizError(f"dataset stats for {key!r} have no mean/std (meta/stats.json)")
        mean = torch.tensor(stats["mean"], dtype=torch.float64).flatten()
        std = torch.tensor(stats["std"], dtype=torch.float64).flatten().clamp(min=0)
        if mean.shape != std.shape:
            raise RsclvizError(f"dataset stats for {key!r}: mean and std differ in length")
        return cls((mean - std).float(), (mean + std).float())

    @property
    def dim(self) -> int:
        return int(self.lo.numel())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rng = self.hi - self.lo
        ok = rng > EPS
        y = 2 * (x - self.lo) / torch.where(ok, rng, torch.ones_like(rng)) - 1
        return torch.where(ok, y, torch.zeros_like(y))

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        rng = self.hi - self.lo
        return torch.where(rng > EPS, (y + 1) / 2 * rng + self.lo, self.lo.expand_as(y))
