"""Schedules, as pure functions of the (1-based) step so that a resumed run needs no state.

    lr_at(step, total, base)           # linear warmup over the first 5% of steps, then cosine to 0
    lambda_at(step, total, 1.0, "cosine")   # RS-CL weight: cosine from lambda_init (step 1) to 0 (last)
"""

from __future__ import annotations

import math


def warmup_steps(total: int, ratio: float = 0.05) -> int:
    return max(1, round(ratio * total)) if ratio > 0 else 0


def lr_at(step: int, total: int, base: float, warmup_ratio: float = 0.05) -> float:
    w = warmup_steps(total, warmup_ratio)
    if step <= w:
        return base * step / w
    rest = max(1, total - w)
    return base * 0.5 * (1 + math.cos(math.pi * min(1.0, (step - w) / rest)))


def lambda_at(step: int, total: int, init: float = 1.0, kind: str = "cosine") -> float:
    if kind == "constant":
        return init
    if kind != "cosine":
        raise ValueError(f"unknown lambda schedule {kind!r}")
    if total <= 1:
        return init
    return init * 0.5 * (1 + math.cos(math.pi * (step - 1) / (total - 1)))
