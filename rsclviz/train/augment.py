"""Representation-level cutoff augmentations on backbone tokens [B, N, d] (no second backbone pass).

    aug, kept = cutoff(tokens, "view", view_slices, generator=g)     # kept: bool [B, N, d]

- view (default, the paper's *view cutoff*): per sample, one camera view chosen uniformly; its
  token slice is zeroed;
- token: per sample, round(ratio * N) token positions chosen at random are zeroed;
- span: per sample, one contiguous span of round(ratio * N) tokens is zeroed;
- feature: per sample, round(ratio * d) feature dimensions are zeroed in every token;
- none: the tokens unchanged.

Random choices can be drawn for a larger (global) batch and sliced (`offset`, `total`), so that a
sample gets the same augmentation whichever rank of a distributed run holds it.
"""

from __future__ import annotations

import torch

from rsclviz.errors import RsclvizError


def cutoff(tokens: torch.Tensor, kind: str, view_slices: list[tuple[int, int]],
           ratio: float = 0.25, generator: torch.Generator | None = None,
           offset: int = 0, total: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Return (augmented tokens, keep mask broadcastable to tokens)."""
    b, n, d = tokens.shape
    total = b if total is None else total
    sl = slice(offset, offset + b)
    keep = torch.ones(b, n, d, dtype=torch.bool)
    if kind == "none":
        return tokens, keep
    if kind == "view":
        if not view_slices:
            raise RsclvizError("view cutoff needs at least one camera view")
        v = torch.randint(0, len(view_slices), (total,), generator=generator)[sl]
        for i in range(b):
            s, e = view_slices[int(v[i])]
            keep[i, s:e] = False
    elif kind == "token":
        k = max(1, round(ratio * n))
        order = torch.rand(total, n, generator=generator)[sl].argsort(dim=1)
        drop = torch.zeros(b, n, dtype=torch.bool)
        drop.scatter_(1, order[:, :k], True)
        keep &= ~drop[:, :, None]
    elif kind == "span":
        k = max(1, round(ratio * n))
        start = torch.randint(0, n - k + 1, (total,), generator=generator)[sl]
        pos = torch.arange(n)[None]
        drop = (pos >= start[:, None]) & (pos < start[:, None] + k)
        keep &= ~drop[:, :, None]
    elif kind == "feature":
        k = max(1, round(ratio * d))
        order = torch.rand(total, d, generator=generator)[sl].argsort(dim=1)
        drop = torch.zeros(b, d, dtype=torch.bool)
        drop.scatter_(1, order[:, :k], True)
        keep &= ~drop[:, None, :]
    else:
        raise RsclvizError(f"unknown augmentation {kind!r}")
    return tokens * keep, keep
