"""Distributed training on the CPU: torch.distributed with gloo, DDP for the gradients.

    dist = init_from_env()         # reads RANK / WORLD_SIZE / LOCAL_RANK (torchrun); world 1 otherwise
    z_all = gather_keep_grad(z)    # [world * b, ...]; this rank's slice keeps its autograd graph

RS-CL in a distributed run: every rank gathers z and z~ of the global batch (the local slices
keep their gradients, the remote ones are constants), evaluates the loss over the whole global
batch and back-propagates world * loss. DDP averages gradients over ranks, and the sum over ranks
of the local-slice gradients is the full gradient, so the update equals the single-process
update on the same global batch. (Gathering only z~ and using only local anchors would drop the
gradient terms between an anchor on one rank and a positive on another.) The soft targets need
no communication: every rank reads the whole global batch's states from the dataset.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as tdist


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world > 1


def init_from_env() -> DistInfo:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    if not tdist.is_initialized():
        tdist.init_process_group("gloo", rank=rank, world_size=world)
    return DistInfo(rank, world, local)


def gather_keep_grad(x: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """Concatenate x [b, ...] from all ranks in rank order; only the local slice has a graph."""
    if not info.enabled:
        return x
    parts = [torch.empty_like(x) for _ in range(info.world)]
    tdist.all_gather(parts, x.detach().contiguous())
    parts[info.rank] = x
    return torch.cat(parts)


def all_reduce_sum(x: torch.Tensor, info: DistInfo) -> torch.Tensor:
    if info.enabled:
        x = x.clone()
        tdist.all_reduce(x)
    return x


def barrier(info: DistInfo) -> None:
    if info.enabled:
        tdist.barrier()
