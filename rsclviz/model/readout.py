"""The frozen backbone's own object estimates, relative to the TCP: what the decoder of a
`perceived_objects` model reads beside the proprioceptive state.

    ro = ObjectReadout.from_head(weight, bias, mean, scale, n_tokens=59, image_slice=(8, 59), d=128,
                                 tcp_dim=...)
    rel = ro(tokens, state)      # tokens [B, N, d] (Backbone.encode, position code included),
                                 # state [B, S] raw (TCP position first) -> [B, O] object - TCP

A grounding backbone (`pretrain-backbone --objective grounding`) is saved with a linear head on
its flattened image tokens that regresses each task object's world position
(`rsclviz.train.pretrain`, `grounding_head.safetensors`). This module is that head, frozen (its
tensors are buffers, saved in the run's model.safetensors, so a run needs nothing else), applied
to the image tokens the VLA is conditioned on (the fixed position code subtracted, as the head
was trained without it), minus the TCP position along each label coordinate: the coding the
perception oracle showed the decoder can use (`TrainConfig.oracle_objects`). The policy still
sees only the frames and the state: every input of this module is computed from them.

With a `wrist` part (`TrainConfig.perceived_wrist`; `rsclviz.model.wrist`), each object's estimate
moves toward the wrist view's where the wrist camera sees the object near the TCP:
out = head + trust * (wrist - head) per object (`wrist.trust`: P(in view) times a step at 6 cm).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from rsclviz.model.backbone import sinusoid
from rsclviz.model.wrist import WristReadout, trust


class ObjectReadout(nn.Module):
    def __init__(self, n_tokens: int, image_slice: tuple[int, int], d: int, n_out: int,
                 wrist: WristReadout | None = None):
        """Zero buffers of the right shapes (filled by `from_head` or a state dict): the backbone's
        `n_tokens` tokens of width `d`, image tokens at `image_slice`, `n_out` label coordinates;
        `wrist`: the wrist view's estimates, blended in near the objects (its buffers are saved
        with this module's)."""
        super().__init__()
        self.wrist = wrist
        a, b = (int(x) for x in image_slice)
        self.n_tokens, self.image_slice = int(n_tokens), (a, b)
        self.register_buffer("weight", torch.zeros(n_out, (b - a) * d))
        self.register_buffer("bias", torch.zeros(n_out))
        self.register_buffer("mean", torch.zeros(n_out))
        self.register_buffer("scale", torch.ones(()))
        self.register_buffer("tcp_dim", torch.zeros(n_out, dtype=torch.long))
        self.register_buffer("code", sinusoid(n_tokens, d)[a:b].clone(), persistent=False)

    @classmethod
    def from_head(cls, weight: torch.Tensor, bias: torch.Tensor, mean: torch.Tensor, scale: float,
                  n_tokens: int, image_slice: tuple[int, int], d: int,
                  tcp_dim: torch.Tensor, wrist: WristReadout | None = None) -> "ObjectReadout":
        """From a grounding head (`rsclviz.train.pretrain.load_head`): positions =
        (weight @ image tokens + bias) * scale + mean; tcp_dim [O]: the state dimension (x, y or
        z of the TCP) each label coordinate is taken relative to."""
        ro = cls(n_tokens, image_slice, d, int(weight.shape[0]), wrist)
        if tuple(weight.shape) != tuple(ro.weight.shape):
            raise ValueError(f"grounding head of shape {tuple(weight.shape)}, expected {tuple(ro.weight.shape)} "
                             f"for {image_slice[1] - image_slice[0]} image tokens of width {d}")
        for name, t in (("bias", bias), ("mean", mean), ("tcp_dim", tcp_dim)):
            if tuple(torch.as_tensor(t).shape) != (ro.dim,):
                raise ValueError(f"grounding head: {name} of shape {tuple(torch.as_tensor(t).shape)}, expected ({ro.dim},)")
        with torch.no_grad():
            ro.weight.copy_(weight)
            ro.bias.copy_(bias)
            ro.mean.copy_(mean)
            ro.scale.fill_(float(scale))
            ro.tcp_dim.copy_(torch.as_tensor(tcp_dim, dtype=torch.long))
        if wrist is not None and int(ro.objects().max()) >= wrist.n_objects:
            raise ValueError(f"the wrist part locates {wrist.n_objects} objects, the head has {int(ro.objects().max()) + 1}")
        return ro

    @property
    def dim(self) -> int:
        return int(self.bias.numel())

    def positions(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens [B, N, d] -> the head's world positions [B, O] (m)."""
        a, b = self.image_slice
        img = (tokens[:, a:b] - self.code).flatten(1)
        return (img @ self.weight.T + self.bias) * self.scale + self.mean

    def objects(self) -> torch.Tensor:
        """[O]: the object each label coordinate belongs to (a new object starts at each x)."""
        return torch.cumsum((self.tcp_dim == 0).long(), 0) - 1

    def forward(self, tokens: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """tokens [B, N, d], raw states [B, S] -> object - TCP [B, O] (m, world axes)."""
        rel = self.positions(tokens) - state[:, self.tcp_dim]
        if self.wrist is None:
            return rel
        near, seen = self.wrist(tokens, state)                   # [B, K, 3], [B, K]
        obj = self.objects()
        w = trust(near, seen)[:, obj]                            # [B, O]
        return rel + w * (near[:, obj, self.tcp_dim] - rel)
