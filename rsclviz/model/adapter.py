"""Adapter f_phi (GR00T N1.5's `vlln` + `vl_self_attention`) with a learnable summary token.

    h, w = Adapter(d=128, layers=2, heads=4)(tokens)     # tokens [B, N, d] -> h [B, N, d], w [B, d]

LayerNorm on the backbone tokens, a learnable summarization token u appended to the sequence,
then pre-LN bidirectional self-attention blocks (no mask) and a final LayerNorm. h (the first N
outputs) conditions the action decoder; w (the output at u) feeds the projector.
`summarize(tokens)` computes w alone (cheaper: the last block evaluates only u's position). The adapter
keeps the backbone's width, as GR00T's does (its DiT cross-attends to backbone-width tokens).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class Attention(nn.Module):
    """Multi-head attention: queries from x [B, L, d], keys/values from ctx [B, M, d_ctx] (or x)."""

    def __init__(self, d: int, heads: int, d_ctx: int | None = None):
        super().__init__()
        if d % heads:
            raise ValueError(f"width {d} is not divisible by {heads} heads")
        self.heads = heads
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d if d_ctx is None else d_ctx, 2 * d)
        self.out = nn.Linear(d, d)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None) -> torch.Tensor:
        b, n, d = x.shape
        ctx = x if ctx is None else ctx
        q = self.q(x).view(b, n, self.heads, -1).transpose(1, 2)
        k, v = self.kv(ctx).view(b, ctx.shape[1], 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.out(y.transpose(1, 2).reshape(b, n, d))


class MLP(nn.Module):
    def __init__(self, d: int, ratio: int = 4):
        super().__init__()
        self.fc1 = nn.Linear(d, ratio * d)
        self.fc2 = nn.Linear(ratio * d, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class SelfAttentionBlock(nn.Module):
    """Pre-LN transformer block: x + attn(LN(x)), then x + mlp(LN(x))."""

    def __init__(self, d: int, heads: int, mlp_ratio: int = 4):
        super().__init__()
        self.norm1 = nn.LayerNorm(d)
        self.attn = Attention(d, heads)
        self.norm2 = nn.LayerNorm(d)
        self.mlp = MLP(d, mlp_ratio)

    def forward(self, x: torch.Tensor, last: bool = False) -> torch.Tensor:
        """last=True: only the final position's output ([B, 1, d]); the same values as
        forward(x)[:, -1:], without computing the other positions' queries and MLPs."""
        if last:
            y = x[:, -1:]
            y = y + self.attn(self.norm1(y), self.norm1(x))
            return y + self.mlp(self.norm2(y))
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class Adapter(nn.Module):
    def __init__(self, d: int, layers: int = 2, heads: int = 4, mlp_ratio: int = 4):
        super().__init__()
        self.vlln = nn.LayerNorm(d)
        self.summary = nn.Parameter(torch.randn(1, 1, d) * 0.02)   # u
        self.blocks = nn.ModuleList(SelfAttentionBlock(d, heads, mlp_ratio) for _ in range(layers))
        self.norm_out = nn.LayerNorm(d)

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens [B, N, d] -> (h [B, N, d], w [B, d])."""
        x = self.vlln(tokens)
        x = torch.cat([x, self.summary_token(x.shape[0])], dim=1)
        for blk in self.blocks:
            x = blk(x)
        x = self.norm_out(x)
        return x[:, :-1], x[:, -1]

    def summarize(self, tokens: torch.Tensor) -> torch.Tensor:
        """w only ([B, d]; equal to forward(tokens)[1]): the last block computes just the summary
        token's output. RS-CL uses it for the augmented branch, which needs no h."""
        x = self.vlln(tokens)
        x = torch.cat([x, self.summary_token(x.shape[0])], dim=1)
        for blk in self.blocks[:-1]:
            x = blk(x)
        return self.norm_out(self.blocks[-1](x, last=True))[:, 0]

    def summary_token(self, b: int) -> torch.Tensor:
        return self.summary.expand(b, -1, -1)
