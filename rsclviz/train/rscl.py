"""Robot State-aware Contrastive Loss (RS-CL) and its soft targets.

    w = soft_targets("state", beta=1.0, state=state_n)      # [B, B], rows sum to 1
    loss = rscl_loss(z, z_aug, w, tau=0.2)

    logits_ij = cos(z_i, z~_j) / tau
    w_ij      = softmax_j(-dist(s_i, s_j) / beta)        (s: the normalised state, for "state")
    L_RSCL    = mean_i sum_j -w_ij log softmax_j(logits_ij)      (reduction="mean", the default)
              = sum_i  sum_j ...                               (reduction="sum": the paper's
                                                                equation as written, B x mean)

Soft targets (`soft_targets(kind, ...)`, the config's `soft_target`): "state" (Euclidean distance of the normalised proprioceptive
state; the default), "none" (identity targets: plain InfoNCE), "next_action" (Euclidean distance
of the normalised next action a_t), "next_action_seq" (soft-DTW divergence, gamma = 10, between
the normalised next action chunks).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from rsclviz.errors import RsclvizError


def rscl_loss(z: torch.Tensor, z_aug: torch.Tensor, w: torch.Tensor, tau: float = 0.2,
              reduction: str = "mean") -> torch.Tensor:
    """z [B, p] (anchors), z_aug [B, p] (augmented), w [B, B] soft targets -> scalar, the
    per-anchor cross-entropies averaged ("mean") or summed ("sum") over the anchors."""
    logits = F.normalize(z, dim=1) @ F.normalize(z_aug, dim=1).T / tau
    per_anchor = -(w * F.log_softmax(logits, dim=1)).sum(dim=1)
    if reduction == "mean":
        return per_anchor.mean()
    if reduction == "sum":
        return per_anchor.sum()
    raise RsclvizError(f"rscl_loss: reduction must be 'mean' or 'sum', got {reduction!r}")


def weights_from_distance(dist: torch.Tensor, beta: float) -> torch.Tensor:
    return torch.softmax(-dist / beta, dim=1)


def soft_dtw(x: torch.Tensor, y: torch.Tensor, gamma: float) -> torch.Tensor:
    """Soft-DTW (Cuturi & Blondel 2017, squared Euclidean cost) between all pairs:
    x [B, T, D], y [C, U, D] -> [B, C] (float64 inside)."""
    x, y = x.double(), y.double()
    cost = ((x[:, None, :, None, :] - y[None, :, None, :, :]) ** 2).sum(-1)   # [B, C, T, U]
    b, c, t, u = cost.shape
    inf = torch.full((b, c), float("inf"), dtype=torch.float64)
    prev = [inf] * (u + 1)          # row i-1 of R, with R[-1][j] = inf except R[-1][-1] = 0
    prev[0] = torch.zeros(b, c, dtype=torch.float64)
    for i in range(t):
        row = [inf]
        for j in range(u):
            r = torch.stack([prev[j], prev[j + 1], row[j]])                  # diag, up, left
            soft_min = -gamma * torch.logsumexp(-r / gamma, dim=0)
            row.append(cost[:, :, i, j] + soft_min)
        prev = row
        prev[0] = inf
    return prev[u]


def soft_dtw_divergence(x: torch.Tensor, gamma: float) -> torch.Tensor:
    """D(x_i, x_j) = sdtw(x_i, x_j) - (sdtw(x_i, x_i) + sdtw(x_j, x_j)) / 2 -> [B, B], zero diagonal."""
    s = soft_dtw(x, x, gamma)
    d = torch.diagonal(s)
    return (s - 0.5 * (d[:, None] + d[None, :])).clamp(min=0).float()


@torch.no_grad()
def soft_targets(kind: str, beta: float = 1.0, state: torch.Tensor | None = None,
                 next_action: torch.Tensor | None = None, action_seq: torch.Tensor | None = None,
                 gamma: float = 10.0, batch_size: int | None = None) -> torch.Tensor:
    """Soft targets w [B, B] (no gradient). Inputs are normalised: state [B, S],
    next_action [B, A], action_seq [B, H, A]."""
    if kind == "none":
        if batch_size is None:
            batch_size = next(t.shape[0] for t in (state, next_action, action_seq) if t is not None)
        return torch.eye(batch_size)
    if kind == "state":
        dist = torch.cdist(state.double(), state.double()).float()
    elif kind == "next_action":
        dist = torch.cdist(next_action.double(), next_action.double()).float()
    elif kind == "next_action_seq":
        dist = soft_dtw_divergence(action_seq, gamma)
    else:
        raise RsclvizError(f"unknown soft target {kind!r}")
    return weights_from_distance(dist, beta)
