"""Flow matching as in GR00T N1.5.

    s = sample_time(B, rng)                         # s = (0.999 - u) / 0.999, u ~ Beta(1.5, 1)
    x_s = (1 - s) * noise + s * A                   # interpolated chunk
    target = A - noise                              # velocity
    bucket = time_bucket(s)                         # int(s * 1000), clamped to 0..999
    A_hat = euler_sample(velocity_fn, noise, 4)     # 4 Euler steps from s = 0 to 1 at inference
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch


def sample_time(b: int, rng: np.random.Generator, alpha: float = 1.5, beta: float = 1.0,
                noise_s: float = 0.999) -> torch.Tensor:
    """Flow-matching times s [B] (float32): (noise_s - u) / noise_s with u ~ Beta(alpha, beta)."""
    u = rng.beta(alpha, beta, size=b)
    return torch.from_numpy((noise_s - u) / noise_s).float()


def time_bucket(s: torch.Tensor, buckets: int = 1000) -> torch.Tensor:
    return (s * buckets).long().clamp(0, buckets - 1)


def interpolate(actions: torch.Tensor, noise: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(x_s, velocity target) for actions, noise [B, H, A] and s [B]."""
    sb = s[:, None, None]
    return (1 - sb) * noise + sb * actions, actions - noise


def fm_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
            denom: torch.Tensor | float | None = None) -> torch.Tensor:
    """Mean squared error over the valid elements; mask [B, H] (True = counts).

    `denom` overrides the element count (distributed training divides the local sum by the
    global count so that averaging gradients over ranks gives the global-batch gradient)."""
    err = (pred - target) ** 2
    if mask is None:
        mask = torch.ones(err.shape[:2], dtype=torch.bool)
    m = mask[..., None].to(err.dtype).expand_as(err)
    total = (err * m).sum()
    return total / (m.sum().clamp(min=1) if denom is None else denom)


@torch.no_grad()
def euler_sample(velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
                 noise: torch.Tensor, steps: int = 4, buckets: int = 1000) -> torch.Tensor:
    """Integrate dx/ds = v(x, bucket(s)) from s = 0 (noise) to 1 with `steps` Euler steps."""
    x = noise
    dt = 1.0 / steps
    for k in range(steps):
        s = torch.full((x.shape[0],), k * dt)
        x = x + dt * velocity(x, time_bucket(s, buckets))
    return x
