"""Projector g_psi: a 2-layer MLP on the summary token w, giving z for RS-CL.

    z = Projector(d_in=128, hidden=2048, out=128)(w)     # [B, d_in] -> [B, 128]
"""

from __future__ import annotations

import torch
import torch.nn as nn


class Projector(nn.Module):
    def __init__(self, d_in: int, hidden: int = 2048, out: int = 128):
        super().__init__()
        self.fc1 = nn.Linear(d_in, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, out)

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(w)))
