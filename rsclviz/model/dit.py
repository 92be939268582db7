"""Action decoder D_theta: a DiT over [state token, future tokens, action tokens] (GR00T N1.5).

    v = ActionDecoder(cfg, d_cond=128, state_dim=10, action_dim=7)(h, state, x_s, t_bucket)
    # h [B, N, d_cond], state [B, S] (normalised), x_s [B, H, A] (noisy chunk), t_bucket int [B]
    # -> velocity prediction [B, H, A]

- state encoder: MLP S -> hidden -> d (one token);
- future tokens: `n_future_tokens` learnable embeddings;
- action encoder: W1 a, concatenated with a sinusoidal encoding of the timestep bucket, W2 ->
  swish -> W3 (GR00T's MultiEmbodimentActionEncoder), plus a learnable position embedding;
- blocks: AdaLN(timestep) -> attention -> x + ..., LN -> MLP -> x + ...; even blocks
  cross-attend to h, odd blocks self-attend over the whole sequence (no masks);
- output: AdaLN-modulated LayerNorm, a linear layer, then an MLP decoder on the H action tokens.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from rsclviz.model.adapter import MLP, Attention


def timestep_encoding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal encoding of (integer or float) timesteps t [...] -> [..., dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
    ang = t.float()[..., None] * freqs
    emb = torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)
    return F.pad(emb, (0, dim % 2))


class TimestepEmbedding(nn.Module):
    def __init__(self, d: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, d), nn.SiLU(), nn.Linear(d, d))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(timestep_encoding(t, self.freq_dim))


class AdaLayerNorm(nn.Module):
    """LayerNorm whose scale and shift come from the timestep embedding."""

    def __init__(self, d: int):
        super().__init__()
        self.norm = nn.LayerNorm(d, elementwise_affine=False)
        self.linear = nn.Linear(d, 2 * d)

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        scale, shift = self.linear(F.silu(temb)).chunk(2, dim=-1)
        return self.norm(x) * (1 + scale[:, None]) + shift[:, None]


class DiTBlock(nn.Module):
    def __init__(self, d: int, heads: int, mlp_ratio: int, d_cond: int | None):
        super().__init__()
        self.cross = d_cond is not None
        self.norm1 = AdaLayerNorm(d)
        self.attn = Attention(d, heads, d_ctx=d_cond)
        self.norm3 = nn.LayerNorm(d)
        self.ff = MLP(d, mlp_ratio)

    def forward(self, x: torch.Tensor, temb: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x, temb), cond if self.cross else None)
        return x + self.ff(self.norm3(x))


class ActionEncoder(nn.Module):
    def __init__(self, action_dim: int, d: int):
        super().__init__()
        self.d = d
        self.W1 = nn.Linear(action_dim, d)
        self.W2 = nn.Linear(2 * d, d)
        self.W3 = nn.Linear(d, d)

    def forward(self, actions: torch.Tensor, t_bucket: torch.Tensor) -> torch.Tensor:
        """actions [B, H, A], t_bucket int [B] -> [B, H, d]."""
        a = self.W1(actions)
        tau = timestep_encoding(t_bucket, self.d)[:, None].expand(-1, actions.shape[1], -1)
        return self.W3(F.silu(self.W2(torch.cat([a, tau], dim=-1))))


class ActionDecoder(nn.Module):
    def __init__(self, cfg, d_cond: int, state_dim: int, action_dim: int):
        super().__init__()
        d = cfg.d_model
        self.horizon = cfg.horizon
        self.state_encoder = nn.Sequential(nn.Linear(state_dim, cfg.state_hidden), nn.ReLU(),
                                           nn.Linear(cfg.state_hidden, d))
        self.action_encoder = ActionEncoder(action_dim, d)
        self.future_tokens = nn.Embedding(cfg.n_future_tokens, d)
        self.position = nn.Embedding(cfg.horizon, d)
        self.timestep = TimestepEmbedding(d)
        self.blocks = nn.ModuleList(
            DiTBlock(d, cfg.dit_heads, cfg.mlp_ratio, d_cond if i % 2 == 0 else None)
            for i in range(cfg.dit_layers))
        self.norm_out = nn.LayerNorm(d, elementwise_affine=False)
        self.proj_out_1 = nn.Linear(d, 2 * d)
        self.proj_out_2 = nn.Linear(d, d)
        self.action_decoder = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, action_dim))
        nn.init.normal_(self.future_tokens.weight, std=0.02)
        nn.init.normal_(self.position.weight, std=0.02)

    def forward(self, h: torch.Tensor, state: torch.Tensor, x_s: torch.Tensor,
                t_bucket: torch.Tensor) -> torch.Tensor:
        b = h.shape[0]
        s = self.state_encoder(state)[:, None]
        fut = self.future_tokens.weight[None].expand(b, -1, -1)
        a = self.action_encoder(x_s, t_bucket) + self.position.weight[None, : x_s.shape[1]]
        x = torch.cat([s, fut, a], dim=1)
        temb = self.timestep(t_bucket)
        for blk in self.blocks:
            x = blk(x, temb, h)
        scale, shift = self.proj_out_1(F.silu(temb)).chunk(2, dim=-1)
        x = self.norm_out(x) * (1 + scale[:, None]) + shift[:, None]
        x = self.proj_out_2(x)
        return self.action_decoder(x[:, -x_s.shape[1]:])
